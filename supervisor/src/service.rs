//! Deployment: the systemd unit `showguard.service` that runs the supervisor
//! (`showguard service install|uninstall`).
//!
//! The unit runs `<absolute showguard> [--config <absolute file>] up --foreground` (the
//! supervisor in the service's main process, so systemd sees it exit and restarts it on
//! failure) and stops it with `<absolute showguard> down`, which stops the stages in
//! reverse order and waits for the daemon. `ExecStop` names no `--config`: `down` needs only
//! the runtime directory, and a config file broken since the start must not keep the
//! service from stopping. `KillMode=mixed`: if `down` fails, systemd's SIGTERM goes to the
//! supervisor alone, which then stops its stages in order itself; what is left after
//! `TimeoutStopSec` is killed.
//!
//! * user unit (default, no root): `$XDG_CONFIG_HOME/systemd/user/showguard.service`
//!   (`~/.config/systemd/user/` without it), `WantedBy=default.target`; it starts at boot
//!   only with lingering (`loginctl enable-linger $USER`).
//! * system unit (`--system`): `/etc/systemd/system/showguard.service`,
//!   `WantedBy=multi-user.target`, after `network-online.target` (the MAVLink links).
//!
//! **Invariant:** nothing is written unless the configuration file (when given) exists and
//! parses, and an existing unit with other content is never replaced without `force`.

use crate::daemon::config::{self, SupervisorConfigError};
use crate::daemon::runtime::RUNTIME_DIR_ENV;
use std::io::Write;
use std::path::{Path, PathBuf};

/// File name of the unit.
pub const UNIT_NAME: &str = "showguard.service";

/// Directory of the system unit.
pub const SYSTEM_UNIT_DIR: &str = "/etc/systemd/system";

/// First line of every unit this module writes.
const HEADER: &str = "# showguard.service: the ShowGuard supervisor and its stage processes.\n\
                      # Written by `showguard service install`; `showguard service uninstall` removes it.\n";

/// Errors of `showguard service`.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The configuration file does not exist.
    #[error("config file {path} does not exist")]
    ConfigMissing {
        /// The file.
        path: PathBuf,
    },
    /// The configuration file does not parse or has invalid values (the message names it).
    #[error(transparent)]
    Config(#[from] SupervisorConfigError),
    /// A path the unit would name cannot be written in a unit file.
    #[error("{what} {path:?} cannot be named in a systemd unit (it contains a newline or is not UTF-8)")]
    UnitPath {
        /// Which path.
        what: &'static str,
        /// The path.
        path: PathBuf,
    },
    /// Neither `$XDG_CONFIG_HOME` nor `$HOME` locates the user's unit directory.
    #[error("cannot locate the user unit directory: neither XDG_CONFIG_HOME nor HOME is set")]
    NoUserDir,
    /// A different unit is installed already.
    #[error(
        "{path} exists and differs from the unit to be written; pass --force to replace it \
         (`showguard service install --print` shows the new one)"
    )]
    Exists {
        /// The unit file.
        path: PathBuf,
    },
    /// Not permitted to write or remove the unit (a system unit without root).
    #[error(
        "{path}: permission denied; a system unit needs root (`sudo showguard service {verb} --system`), \
         or leave out --system for a user unit"
    )]
    PermissionDenied {
        /// The unit file.
        path: PathBuf,
        /// `install` or `uninstall`.
        verb: &'static str,
    },
    /// Another I/O error.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Where the unit goes and which target wants it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// The user's service manager (`systemctl --user`).
    User,
    /// The system's service manager (root).
    System,
}

impl Scope {
    /// `System` when `--system` is given, else `User`.
    pub fn from_system_flag(system: bool) -> Self {
        if system { Scope::System } else { Scope::User }
    }

    /// `systemctl` or `systemctl --user`.
    fn systemctl(self) -> &'static str {
        match self {
            Scope::User => "systemctl --user",
            Scope::System => "systemctl",
        }
    }

    /// The target whose `.wants/` enables the unit.
    fn wanted_by(self) -> &'static str {
        match self {
            Scope::User => "default.target",
            Scope::System => "multi-user.target",
        }
    }
}

/// The unit's content: executable, configuration and runtime directory, all absolute.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unit {
    scope: Scope,
    exe: PathBuf,
    config: Option<PathBuf>,
    runtime_dir: Option<PathBuf>,
}

impl Unit {
    /// The unit for `scope` running `exe` (the current `showguard`) with `config` and
    /// `runtime_dir`, made absolute; the configuration is loaded and checked first.
    pub fn new(
        scope: Scope,
        exe: &Path,
        config: Option<&Path>,
        runtime_dir: Option<&Path>,
    ) -> Result<Self, ServiceError> {
        let absolute = |what: &'static str, p: &Path| -> Result<PathBuf, ServiceError> {
            let abs = std::path::absolute(p).map_err(|source| ServiceError::Io {
                what: "resolving",
                path: p.to_path_buf(),
                source,
            })?;
            match abs.to_str() {
                Some(s) if !s.contains('\n') => Ok(abs),
                _ => Err(ServiceError::UnitPath { what, path: abs }),
            }
        };
        // The running binary, symlinks resolved (what systemd must start).
        let exe = std::fs::canonicalize(exe).map_err(|source| ServiceError::Io {
            what: "locating the showguard executable",
            path: exe.to_path_buf(),
            source,
        })?;
        let exe = absolute("executable", &exe)?;
        let config = match config {
            Some(c) => {
                let c = absolute("config file", c)?;
                if !c.is_file() {
                    return Err(ServiceError::ConfigMissing { path: c });
                }
                config::load_file(&c)?;
                Some(c)
            }
            None => None,
        };
        let runtime_dir = runtime_dir
            .map(|d| absolute("runtime directory", d))
            .transpose()?;
        Ok(Self {
            scope,
            exe,
            config,
            runtime_dir,
        })
    }

    /// The unit file's text.
    pub fn text(&self) -> String {
        let exe = exec_arg(&self.exe);
        let config = self
            .config
            .as_deref()
            .map(|c| format!(" --config {}", exec_arg(c)))
            .unwrap_or_default();
        let mut s = String::from(HEADER);
        s.push_str("\n[Unit]\nDescription=ShowGuard supervisor (drone light-show safety pipeline)\n");
        if self.scope == Scope::System {
            s.push_str("Wants=network-online.target\nAfter=network-online.target\n");
        }
        // Give up after 5 failed starts within 2 minutes (`systemctl reset-failed` clears it).
        s.push_str("StartLimitIntervalSec=120\nStartLimitBurst=5\n");
        s.push_str("\n[Service]\nType=simple\n");
        if let Some(d) = &self.runtime_dir {
            s.push_str(&format!(
                "Environment={}\n",
                env_assignment(&format!("{RUNTIME_DIR_ENV}={}", path_str(d)))
            ));
        }
        s.push_str(&format!("ExecStart={exe}{config} up --foreground\n"));
        s.push_str(&format!("ExecStop={exe} down\n"));
        s.push_str("Restart=on-failure\nRestartSec=2\nKillMode=mixed\nTimeoutStopSec=30\n");
        s.push_str(&format!("\n[Install]\nWantedBy={}\n", self.scope.wanted_by()));
        s
    }

    /// The scope the unit was made for.
    pub fn scope(&self) -> Scope {
        self.scope
    }
}

/// Where the unit of `scope` lives: `$XDG_CONFIG_HOME/systemd/user` (or
/// `~/.config/systemd/user`) for the user, [`SYSTEM_UNIT_DIR`] for the system.
pub fn unit_path(scope: Scope) -> Result<PathBuf, ServiceError> {
    let dir = match scope {
        Scope::System => PathBuf::from(SYSTEM_UNIT_DIR),
        Scope::User => {
            let non_empty = |v: std::ffi::OsString| (!v.is_empty()).then(|| PathBuf::from(v));
            std::env::var_os("XDG_CONFIG_HOME")
                .and_then(non_empty)
                .or_else(|| {
                    std::env::var_os("HOME")
                        .and_then(non_empty)
                        .map(|h| h.join(".config"))
                })
                .ok_or(ServiceError::NoUserDir)?
                .join("systemd/user")
        }
    };
    Ok(dir.join(UNIT_NAME))
}

/// What [`install`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Installed {
    /// The unit was written (new, or replaced with `force`).
    Written,
    /// The same unit was there already.
    Unchanged,
}

/// Writes `unit` to `path` (atomically, through a temporary file in the same directory),
/// creating the directory. An existing file with other content is replaced only with
/// `force`.
pub fn install(unit: &Unit, path: &Path, force: bool) -> Result<Installed, ServiceError> {
    let text = unit.text();
    match std::fs::read_to_string(path) {
        Ok(old) if old == text => return Ok(Installed::Unchanged),
        Ok(_) if !force => {
            return Err(ServiceError::Exists {
                path: path.to_path_buf(),
            });
        }
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(source) => return Err(io_error("reading", path, source, "install")),
    }
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| io_error("creating", dir, e, "install"))?;
    let tmp = dir.join(format!(".{UNIT_NAME}.{}.tmp", std::process::id()));
    let written = std::fs::File::create(&tmp)
        .and_then(|mut f| {
            f.write_all(text.as_bytes())?;
            f.sync_all()
        })
        .and_then(|()| std::fs::rename(&tmp, path));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_error("writing", path, e, "install"));
    }
    Ok(Installed::Written)
}

/// Removes the unit at `path` and its enablement link in `<target>.wants/` (what
/// `systemctl disable` removes). Returns whether there was a unit.
pub fn uninstall(scope: Scope, path: &Path) -> Result<bool, ServiceError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let link = dir.join(format!("{}.wants", scope.wanted_by())).join(UNIT_NAME);
    if link.symlink_metadata().is_ok_and(|m| m.file_type().is_symlink()) {
        std::fs::remove_file(&link).map_err(|e| io_error("removing", &link, e, "uninstall"))?;
    }
    match std::fs::remove_file(path) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(io_error("removing", path, e, "uninstall")),
    }
}

/// The commands to run after [`install`]: reload, enable and start, and (user units)
/// lingering so that the service starts at boot without a login.
pub fn next_steps(scope: Scope) -> String {
    let sc = scope.systemctl();
    let mut s = format!(
        "next:\n  {sc} daemon-reload && {sc} enable --now showguard\n  {sc} status showguard   # and `showguard status`\n"
    );
    match scope {
        Scope::User => {
            s.push_str("to start it at boot, without a login session:\n  loginctl enable-linger $USER\n")
        }
        Scope::System => s.insert_str(0, "(as root)\n"),
    }
    s
}

/// The commands to run after [`uninstall`].
pub fn after_uninstall(scope: Scope) -> String {
    let sc = scope.systemctl();
    format!("if it still runs: {sc} stop showguard\nthen: {sc} daemon-reload\n")
}

fn io_error(what: &'static str, path: &Path, source: std::io::Error, verb: &'static str) -> ServiceError {
    if source.kind() == std::io::ErrorKind::PermissionDenied {
        ServiceError::PermissionDenied {
            path: path.to_path_buf(),
            verb,
        }
    } else {
        ServiceError::Io {
            what,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// A path as UTF-8 (checked by [`Unit::new`]).
fn path_str(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// One argument of `ExecStart=`/`ExecStop=`: `%` (specifiers) and `$` (variables) escaped,
/// quoted when it holds a space, a quote or a backslash.
fn exec_arg(p: &Path) -> String {
    let s = path_str(p).replace('%', "%%").replace('$', "$$");
    if s.chars()
        .any(|c| c.is_whitespace() || c == '"' || c == '\'' || c == '\\' || c == ';')
    {
        format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
    } else {
        s
    }
}

/// An `Environment=` assignment: `%` escaped, quoted when it holds a space, a quote or a
/// backslash.
fn env_assignment(kv: &str) -> String {
    let s = kv.replace('%', "%%");
    if s.chars()
        .any(|c| c.is_whitespace() || c == '"' || c == '\'' || c == '\\')
    {
        format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(scope: Scope, config: Option<&str>, rt: Option<&str>) -> Unit {
        Unit {
            scope,
            exe: PathBuf::from("/usr/local/bin/showguard"),
            config: config.map(PathBuf::from),
            runtime_dir: rt.map(PathBuf::from),
        }
    }

    #[test]
    fn user_unit_runs_the_supervisor_in_the_foreground() {
        let t = unit(Scope::User, Some("/etc/showguard/show.toml"), Some("/run/sg")).text();
        assert!(
            t.contains(
                "\nExecStart=/usr/local/bin/showguard --config /etc/showguard/show.toml up --foreground\n"
            ),
            "{t}"
        );
        assert!(t.contains("\nExecStop=/usr/local/bin/showguard down\n"), "{t}");
        assert!(t.contains("\nEnvironment=SHOWGUARD_RUNTIME_DIR=/run/sg\n"), "{t}");
        assert!(
            t.contains("\nRestart=on-failure\n") && t.contains("\nRestartSec=2\n"),
            "{t}"
        );
        assert!(t.contains("\nWantedBy=default.target\n"), "{t}");
        assert!(!t.contains("network-online"), "{t}");
    }

    #[test]
    fn system_unit_waits_for_the_network_and_is_wanted_by_multi_user() {
        let t = unit(Scope::System, None, None).text();
        assert!(
            t.contains("\nExecStart=/usr/local/bin/showguard up --foreground\n"),
            "{t}"
        );
        assert!(t.contains("\nAfter=network-online.target\n"), "{t}");
        assert!(t.contains("\nWantedBy=multi-user.target\n"), "{t}");
        assert!(!t.contains("Environment="), "{t}");
    }

    #[test]
    fn odd_paths_are_quoted_and_escaped() {
        let t = unit(Scope::User, Some("/home/a b/100%.toml"), Some("/tmp/x y")).text();
        assert!(t.contains(" --config \"/home/a b/100%%.toml\" up"), "{t}");
        assert!(
            t.contains("\nEnvironment=\"SHOWGUARD_RUNTIME_DIR=/tmp/x y\"\n"),
            "{t}"
        );
        assert_eq!(exec_arg(Path::new("/a/$HOME")), "/a/$$HOME");
    }

    #[test]
    fn the_shipped_template_is_the_default_user_unit() {
        // supervisor/systemd/showguard.service (packed by scripts/release.sh).
        let shipped = include_str!("../systemd/showguard.service");
        assert_eq!(shipped, unit(Scope::User, None, None).text());
    }

    #[test]
    fn permission_denied_says_that_a_system_unit_needs_root() {
        let e = io_error(
            "writing",
            Path::new("/etc/systemd/system/showguard.service"),
            std::io::Error::from(std::io::ErrorKind::PermissionDenied),
            "install",
        );
        let msg = e.to_string();
        assert!(
            msg.contains("/etc/systemd/system/showguard.service: permission denied")
                && msg.contains("sudo showguard service install --system"),
            "{msg}"
        );
    }

    #[test]
    fn install_refuses_to_replace_another_unit_without_force() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("systemd/user").join(UNIT_NAME);
        let a = unit(Scope::User, Some("/a.toml"), None);
        let b = unit(Scope::User, Some("/b.toml"), None);
        assert_eq!(install(&a, &path, false).unwrap(), Installed::Written);
        assert_eq!(install(&a, &path, false).unwrap(), Installed::Unchanged);
        let e = install(&b, &path, false).unwrap_err();
        assert!(matches!(e, ServiceError::Exists { .. }), "{e}");
        assert!(e.to_string().contains("--force"), "{e}");
        assert_eq!(install(&b, &path, true).unwrap(), Installed::Written);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), b.text());
        let wants = path.parent().unwrap().join("default.target.wants");
        std::fs::create_dir_all(&wants).unwrap();
        std::os::unix::fs::symlink(&path, wants.join(UNIT_NAME)).unwrap();
        assert!(uninstall(Scope::User, &path).unwrap());
        assert!(!path.exists() && wants.join(UNIT_NAME).symlink_metadata().is_err());
        assert!(!uninstall(Scope::User, &path).unwrap());
    }
}
