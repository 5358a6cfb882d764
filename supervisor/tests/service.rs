//! `showguard service install|uninstall`, run as a user would, into a temporary
//! `$XDG_CONFIG_HOME` (nothing is written outside the test's directory).

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `showguard ARGS` with `$XDG_CONFIG_HOME` and `$HOME` in `home` and no inherited config
/// or runtime directory.
fn showguard(home: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_showguard"))
        .args(args)
        .env("XDG_CONFIG_HOME", home.join("xdg"))
        .env("HOME", home)
        .env_remove("SHOWGUARD_CONFIG")
        .env_remove("SHOWGUARD_RUNTIME_DIR")
        .output()
        .expect("run showguard")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn unit_path(home: &Path) -> PathBuf {
    home.join("xdg/systemd/user/showguard.service")
}

fn exe() -> String {
    std::fs::canonicalize(env!("CARGO_BIN_EXE_showguard"))
        .unwrap()
        .display()
        .to_string()
}

fn config(home: &Path, name: &str, text: &str) -> String {
    let p = home.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

#[test]
fn install_writes_a_user_unit_running_this_binary_with_the_config() {
    let home = tempfile::tempdir().unwrap();
    let home = home.path();
    let cfg = config(home, "show.toml", "[drone]\nradius = 0.4\n");
    let rt = home.join("run");
    let o = showguard(
        home,
        &[
            "service",
            "install",
            "--config",
            &cfg,
            "--runtime-dir",
            rt.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let unit = std::fs::read_to_string(unit_path(home)).unwrap();
    let exe = exe();
    assert!(
        unit.contains(&format!("\nExecStart={exe} --config {cfg} up --foreground\n")),
        "{unit}"
    );
    assert!(unit.contains(&format!("\nExecStop={exe} down\n")), "{unit}");
    assert!(
        unit.contains(&format!("\nEnvironment=SHOWGUARD_RUNTIME_DIR={}\n", rt.display())),
        "{unit}"
    );
    assert!(
        unit.contains("\nRestart=on-failure\n") && unit.contains("\nRestartSec="),
        "{unit}"
    );
    assert!(unit.contains("\nWantedBy=default.target\n"), "{unit}");
    let out = stdout(&o);
    assert!(out.contains(&unit_path(home).display().to_string()), "{out}");
    assert!(
        out.contains("systemctl --user daemon-reload && systemctl --user enable --now showguard"),
        "{out}"
    );
    assert!(out.contains("loginctl enable-linger $USER"), "{out}");

    // The same unit again: nothing to do.
    let again = [
        "service",
        "install",
        "--config",
        &cfg,
        "--runtime-dir",
        rt.to_str().unwrap(),
    ];
    let o = showguard(home, &again);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("up to date"), "{}", stdout(&o));

    // Uninstall removes it; a second uninstall finds nothing and still succeeds.
    let o = showguard(home, &["service", "uninstall"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!unit_path(home).exists());
    let o = showguard(home, &["service", "uninstall"]);
    assert!(
        o.status.success() && stdout(&o).contains("no unit"),
        "{}",
        stdout(&o)
    );
}

#[test]
fn a_different_unit_is_replaced_only_with_force() {
    let home = tempfile::tempdir().unwrap();
    let home = home.path();
    let a = config(home, "a.toml", "[drone]\nradius = 0.4\n");
    let b = config(home, "b.toml", "[drone]\nradius = 0.5\n");
    let o = showguard(home, &["service", "install", "--config", &a]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = showguard(home, &["service", "install", "--config", &b]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("showguard.service") && err.contains("--force"),
        "{err}"
    );
    let unit = std::fs::read_to_string(unit_path(home)).unwrap();
    assert!(
        unit.contains(&format!("--config {a} up")),
        "left as it was: {unit}"
    );
    let o = showguard(home, &["service", "install", "--config", &b, "--force"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let unit = std::fs::read_to_string(unit_path(home)).unwrap();
    assert!(unit.contains(&format!("--config {b} up")), "{unit}");
}

#[test]
fn print_writes_nothing() {
    let home = tempfile::tempdir().unwrap();
    let home = home.path();
    let o = showguard(home, &["service", "install", "--print"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains(&format!("\nExecStart={} up --foreground\n", exe())),
        "{}",
        stdout(&o)
    );
    assert!(!home.join("xdg").exists(), "--print must not write");

    let o = showguard(home, &["service", "install", "--system", "--print"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("\nWantedBy=multi-user.target\n"),
        "{}",
        stdout(&o)
    );
}

#[test]
fn a_broken_or_missing_config_is_named_and_nothing_is_written() {
    let home = tempfile::tempdir().unwrap();
    let home = home.path();
    let bad = config(home, "bad.toml", "[grid]\ncell = \"big\"\n");
    let o = showguard(home, &["service", "install", "--config", &bad]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("bad.toml"), "{}", stderr(&o));
    assert!(!unit_path(home).exists());

    let missing = home.join("missing.toml");
    let o = showguard(
        home,
        &["service", "install", "--config", missing.to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("missing.toml"), "{}", stderr(&o));
    assert!(!unit_path(home).exists());
}
