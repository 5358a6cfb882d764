//! The runtime directory of one supervisor: `control.sock`, `supervisor.pid`, `logs/`.
//!
//! **Invariant: at most one live supervisor owns a runtime directory.** Ownership is an
//! exclusive `flock` on `supervisor.pid`, held for the daemon's whole life and released by
//! the kernel when it dies, however it dies. A supervisor that finds the lock free knows
//! that any socket or pid file left behind is stale and removes it; one that finds it taken
//! reports "already running (pid N)" and starts nothing.

use nix::errno::Errno;
use nix::fcntl::{Flock, FlockArg};
use std::fs::{DirBuilder, File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Environment variable naming the runtime directory (below `--runtime-dir`).
pub const RUNTIME_DIR_ENV: &str = "SHOWGUARD_RUNTIME_DIR";

/// Errors around the runtime directory.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// An I/O operation on a file of the directory failed.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The directory exists but belongs to another user.
    #[error("runtime directory {path} belongs to uid {owner}, not to us (uid {uid})")]
    NotOurs {
        /// The directory.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// Our uid.
        uid: u32,
    },
    /// A live supervisor owns the directory.
    #[error("supervisor already running (pid {pid}) in {dir}")]
    AlreadyRunning {
        /// Its pid (0 when the pid file could not be read).
        pid: u32,
        /// The runtime directory.
        dir: PathBuf,
    },
}

/// The resolved runtime directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RuntimeDir {
    path: PathBuf,
}

impl RuntimeDir {
    /// `explicit` (`--runtime-dir`) > `$SHOWGUARD_RUNTIME_DIR` > `$XDG_RUNTIME_DIR/showguard`
    /// > `/tmp/showguard-<uid>`. Does not create it (see [`RuntimeDir::create`]).
    pub fn resolve(explicit: Option<&Path>) -> Self {
        let non_empty = |v: std::ffi::OsString| (!v.is_empty()).then(|| PathBuf::from(v));
        let path = explicit
            .map(Path::to_path_buf)
            .or_else(|| std::env::var_os(RUNTIME_DIR_ENV).and_then(non_empty))
            .or_else(|| {
                std::env::var_os("XDG_RUNTIME_DIR")
                    .and_then(non_empty)
                    .map(|d| d.join("showguard"))
            })
            .unwrap_or_else(|| PathBuf::from(format!("/tmp/showguard-{}", nix::unistd::getuid().as_raw())));
        Self::at(path)
    }

    /// The runtime directory at `path` (made absolute against the current directory, so
    /// that children and a detached daemon agree on it).
    pub fn at(path: PathBuf) -> Self {
        let path = std::path::absolute(&path).unwrap_or(path);
        Self { path }
    }

    /// Creates the directory (mode 0700) and `logs/` if missing; refuses a directory owned
    /// by another user.
    pub fn create(&self) -> Result<(), RuntimeError> {
        let io = |what, path: &Path| {
            let path = path.to_path_buf();
            move |source| RuntimeError::Io { what, path, source }
        };
        DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&self.path)
            .map_err(io("creating", &self.path))?;
        let meta = std::fs::metadata(&self.path).map_err(io("inspecting", &self.path))?;
        let uid = nix::unistd::getuid().as_raw();
        if meta.uid() != uid {
            return Err(RuntimeError::NotOurs {
                path: self.path.clone(),
                owner: meta.uid(),
                uid,
            });
        }
        if meta.permissions().mode() & 0o077 != 0 {
            std::fs::set_permissions(&self.path, std::fs::Permissions::from_mode(0o700))
                .map_err(io("restricting", &self.path))?;
        }
        let logs = self.logs_dir();
        DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&logs)
            .map_err(io("creating", &logs))?;
        Ok(())
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `control.sock`.
    pub fn socket_path(&self) -> PathBuf {
        self.path.join("control.sock")
    }

    /// `supervisor.pid`.
    pub fn pid_path(&self) -> PathBuf {
        self.path.join("supervisor.pid")
    }

    /// `logs/`.
    pub fn logs_dir(&self) -> PathBuf {
        self.path.join("logs")
    }

    /// `logs/<stage>.log`.
    pub fn stage_log(&self, stage: &str) -> PathBuf {
        self.logs_dir().join(format!("{stage}.log"))
    }

    /// `logs/supervisor.log` (stdout and stderr of a detached daemon).
    pub fn supervisor_log(&self) -> PathBuf {
        self.logs_dir().join("supervisor.log")
    }

    /// The pid written in `supervisor.pid`, if the file exists and holds one.
    pub fn recorded_pid(&self) -> Option<u32> {
        std::fs::read_to_string(self.pid_path())
            .ok()
            .and_then(|s| s.trim().parse().ok())
    }
}

/// How long [`PidLock::acquire`] waits for the lock of a supervisor whose process is
/// already dead (a killed one, its files not closed yet) before it reports it running.
const STALE_LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// Ownership of a runtime directory: the locked pid file. Dropping it (or dying) releases
/// the lock; [`PidLock::release`] also removes the file.
#[derive(Debug)]
pub struct PidLock {
    file: Flock<File>,
    path: PathBuf,
}

impl PidLock {
    /// Takes the directory for this process: locks `supervisor.pid` and writes our pid.
    pub fn acquire(rt: &RuntimeDir) -> Result<Self, RuntimeError> {
        let path = rt.pid_path();
        let io = |what| {
            let path = path.clone();
            move |source| RuntimeError::Io { what, path, source }
        };
        // A loser of a race with a supervisor that is just removing its pid file may lock
        // the unlinked inode; check the path still names the locked file, retry if not.
        for _ in 0..5 {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .mode(0o600)
                .open(&path)
                .map_err(io("opening"))?;
            // A supervisor that was just killed holds the lock until the kernel has
            // closed its files, after its last thread is gone — which can come after its
            // stages, killed by its death, are gone: while the recorded pid is dead or a
            // zombie, the lock is about to be free.
            let deadline = std::time::Instant::now() + STALE_LOCK_WAIT;
            let mut file = loop {
                match Flock::lock(file, FlockArg::LockExclusiveNonblock) {
                    Ok(f) => break f,
                    Err((mut f, Errno::EWOULDBLOCK)) => {
                        let mut text = String::new();
                        let _ = f.rewind();
                        let _ = f.read_to_string(&mut text);
                        let pid: u32 = text.trim().parse().unwrap_or(0);
                        let dead = i32::try_from(pid).is_ok_and(|p| p > 0 && !process_lives(p));
                        if dead && std::time::Instant::now() < deadline {
                            std::thread::sleep(std::time::Duration::from_millis(5));
                            file = f;
                            continue;
                        }
                        return Err(RuntimeError::AlreadyRunning {
                            pid,
                            dir: rt.path().to_path_buf(),
                        });
                    }
                    Err((_, errno)) => return Err(io("locking")(std::io::Error::from(errno))),
                }
            };
            let same = match (file.metadata(), std::fs::metadata(&path)) {
                (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                _ => false,
            };
            if !same {
                continue;
            }
            file.set_len(0).map_err(io("truncating"))?;
            file.rewind().map_err(io("writing"))?;
            writeln!(file, "{}", std::process::id()).map_err(io("writing"))?;
            file.flush().map_err(io("writing"))?;
            return Ok(Self { file, path });
        }
        Err(io("locking")(std::io::Error::other(
            "pid file keeps being replaced",
        )))
    }

    /// Removes the pid file, then releases the lock.
    pub fn release(self) {
        let _ = std::fs::remove_file(&self.path);
        drop(self.file);
    }
}

/// Waits until the process holding the lock on `supervisor.pid` is gone, for at most
/// `timeout`. Returns whether it is gone. Open the file with [`LockWatch::open`] *before*
/// asking the daemon to exit: the daemon removes the file on its way out.
///
/// The daemon releases the lock a little before its process ends (it closes the file,
/// then returns from `main`), so once the lock is free the watch also waits until the pid
/// written in the file no longer names a live process: a caller told "gone" may rely on
/// it.
#[derive(Debug)]
pub struct LockWatch {
    file: Option<File>,
    pid: Option<i32>,
}

impl LockWatch {
    /// Opens the pid file of `rt` (if it exists) to watch its lock.
    pub fn open(rt: &RuntimeDir) -> Self {
        let mut file = File::open(rt.pid_path()).ok();
        let pid = file.as_mut().and_then(|f| {
            let mut text = String::new();
            f.read_to_string(&mut text).ok()?;
            text.trim().parse().ok()
        });
        Self { file, pid }
    }

    /// Blocks until the lock is free and the owner's process has ended, or `timeout`
    /// passes.
    pub fn wait_released(self, timeout: std::time::Duration) -> bool {
        let Some(file) = self.file else {
            return true;
        };
        let t0 = std::time::Instant::now();
        let (tx, rx) = std::sync::mpsc::channel();
        // A blocking flock has no timeout: wait in a helper thread. If the timeout
        // passes, the thread stays blocked until the process exits, which is harmless.
        let spawned = std::thread::Builder::new()
            .name("sg-lockwatch".into())
            .spawn(move || {
                let locked = Flock::lock(file, FlockArg::LockShared).is_ok();
                let _ = tx.send(locked);
            });
        if spawned.is_err() || !rx.recv_timeout(timeout).unwrap_or(false) {
            return false;
        }
        let Some(pid) = self.pid else {
            return true;
        };
        // The last steps of an exit take microseconds to a few milliseconds.
        while process_lives(pid) {
            if t0.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        true
    }
}

/// Whether `pid` names a process that has not ended (a zombie has ended).
fn process_lives(pid: i32) -> bool {
    if pid <= 0 {
        return false;
    }
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // "pid (comm) STATE ...": the comm may hold spaces and parentheses.
        Ok(stat) => stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.trim_start().chars().next())
            .is_some_and(|state| state != 'Z' && state != 'X'),
        Err(_) => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_dir_wins_and_is_absolute() {
        let rt = RuntimeDir::resolve(Some(Path::new("rel/dir")));
        assert!(rt.path().is_absolute());
        assert!(rt.path().ends_with("rel/dir"));
        assert!(rt.socket_path().ends_with("rel/dir/control.sock"));
    }

    #[test]
    fn second_lock_reports_the_owner() {
        let tmp = tempfile::tempdir().unwrap();
        let rt = RuntimeDir::at(tmp.path().join("rt"));
        rt.create().unwrap();
        let mode = std::fs::metadata(rt.path()).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o700);
        let lock = PidLock::acquire(&rt).unwrap();
        assert_eq!(rt.recorded_pid(), Some(std::process::id()));
        // flock locks belong to the open file description: a second open conflicts even
        // within one process.
        match PidLock::acquire(&rt) {
            Err(RuntimeError::AlreadyRunning { pid, .. }) => assert_eq!(pid, std::process::id()),
            other => panic!("{other:?}"),
        }
        lock.release();
        assert!(!rt.pid_path().exists());
        let again = PidLock::acquire(&rt).unwrap();
        again.release();
    }

    #[test]
    fn the_lock_of_a_supervisor_whose_process_ended_is_waited_for() {
        let tmp = tempfile::tempdir().unwrap();
        let rt = RuntimeDir::at(tmp.path().join("rt"));
        rt.create().unwrap();
        // A killed supervisor: its pid has ended, its lock is not released yet (held here
        // by another open file description, released 100 ms later).
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let held = PidLock::acquire(&rt).unwrap();
        std::fs::write(rt.pid_path(), format!("{dead}\n")).unwrap();
        let t0 = std::time::Instant::now();
        let waiter = std::thread::spawn({
            let rt = RuntimeDir::at(rt.path().to_path_buf());
            move || PidLock::acquire(&rt)
        });
        std::thread::sleep(std::time::Duration::from_millis(100));
        drop(held);
        let lock = waiter.join().unwrap().unwrap();
        assert!(t0.elapsed() >= std::time::Duration::from_millis(100));
        assert_eq!(rt.recorded_pid(), Some(std::process::id()));
        // A live owner is reported at once.
        let t1 = std::time::Instant::now();
        match PidLock::acquire(&rt) {
            Err(RuntimeError::AlreadyRunning { pid, .. }) => assert_eq!(pid, std::process::id()),
            other => panic!("{other:?}"),
        }
        assert!(t1.elapsed() < STALE_LOCK_WAIT);
        lock.release();
    }

    #[test]
    fn an_ended_process_does_not_live_even_before_it_is_reaped() {
        assert!(process_lives(std::process::id() as i32));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id() as i32;
        // Not waited for yet: a zombie once it has exited.
        let t0 = std::time::Instant::now();
        while process_lives(pid) {
            assert!(t0.elapsed().as_secs() < 10, "`true` did not end");
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert!(
            std::path::Path::new(&format!("/proc/{pid}")).exists(),
            "a zombie still has its entry"
        );
        child.wait().unwrap();
        assert!(!process_lives(pid));
        assert!(!process_lives(0));
    }
}
