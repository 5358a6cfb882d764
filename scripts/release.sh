#!/usr/bin/env bash
# Builds the release binary and packs dist/showguard-<version>-<target>.tar.gz with
#   showguard          the CLI and supervisor (debug info stripped; KEEP_DEBUG=1 keeps it)
#   README.md
#   showguard.toml     the default configuration (`showguard config print`)
#   showguard.service  the systemd user unit template (binary in /usr/local/bin); on the
#                      target machine `showguard service install` writes one for the
#                      actual paths instead
# Honours CARGO_TARGET_DIR. Usage: scripts/release.sh
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --locked -p showguard-supervisor

bin="${CARGO_TARGET_DIR:-target}/release/showguard"
version="$("$bin" --version | awk '{print $2}')"
target="$(rustc -vV | sed -n 's/^host: //p')"
name="showguard-${version}-${target}"

stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT
mkdir "$stage/$name"
install -m 0755 "$bin" "$stage/$name/showguard"
if [[ "${KEEP_DEBUG:-0}" != 1 ]] && command -v strip >/dev/null; then
    strip --strip-debug "$stage/$name/showguard"
fi
cp README.md "$stage/$name/"
cp supervisor/systemd/showguard.service "$stage/$name/"
# The embedded defaults, not whatever SHOWGUARD_CONFIG points at; checked before packing.
env -u SHOWGUARD_CONFIG "$bin" config print >"$stage/$name/showguard.toml"
env -u SHOWGUARD_CONFIG "$bin" config validate "$stage/$name/showguard.toml" >/dev/null

mkdir -p dist
tar -C "$stage" -czf "dist/$name.tar.gz" "$name"
echo "dist/$name.tar.gz ($(du -h "dist/$name.tar.gz" | cut -f1))"
tar -tzvf "dist/$name.tar.gz"
