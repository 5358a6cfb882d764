//! Spawning one stage process and watching it.
//!
//! Every child
//! * leads its own process group (`process_group(0)`), so that a stop or a kill reaches
//!   whatever it started (`killpg`) and a Ctrl-C on the supervisor's terminal does not;
//! * gets `PR_SET_PDEATHSIG = SIGKILL`: **stages die with the supervisor.** A stage
//!   outliving a crashed supervisor would keep holding its iceoryx2 shared memory and
//!   would be invisible to the next supervisor, which would start a second copy. (The
//!   death signal fires when the *thread* that forked exits: all spawns happen on the
//!   supervisor's event-loop thread, which lives as long as the supervisor.)
//! * has stdout and stderr appended to `<runtime>/logs/<stage>.log`, after a header line
//!   per start (time, pid, attempt);
//! * gets the write end of a fresh notification pipe (see [`showguard_shared::notify`]).
//!
//! Two threads watch a child, both blocking, neither polling: one reads its notification
//! lines, one waits for its exit with `waitid(WEXITED | WNOWAIT)` — which does *not* reap
//! it. The event loop reaps (`waitpid`) when it handles the exit, so a pid is never signalled
//! after it could have been reused.

use nix::errno::Errno;
use nix::fcntl::{FcntlArg, FdFlag, OFlag, fcntl};
use nix::sys::signal::Signal;
use nix::sys::wait::{Id, WaitPidFlag, waitid};
use nix::unistd::Pid;
use showguard_shared::notify::{Message, NOTIFY_FD_ENV};
use std::ffi::OsString;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::SystemTime;

/// Longest notification line read; longer lines are a protocol error and are cut.
const MAX_LINE: u64 = 64 * 1024;

/// Errors starting a stage.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    /// The log file could not be opened.
    #[error("opening log {path}: {source}")]
    Log {
        /// The log file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The notification pipe could not be created.
    #[error("creating the notification pipe: {0}")]
    Pipe(Errno),
    /// The program could not be started.
    #[error("cannot start {program}: {source}")]
    Exec {
        /// The program.
        program: String,
        /// The error of fork/exec.
        source: std::io::Error,
    },
    /// A watcher thread could not be started (the child is killed again).
    #[error("starting a watcher thread: {0}")]
    Thread(std::io::Error),
}

/// What to start.
#[derive(Debug)]
pub struct SpawnSpec<'a> {
    /// Stage name (for the log header and the thread names).
    pub name: &'a str,
    /// Program and arguments.
    pub argv: &'a [String],
    /// The stage's log file.
    pub log: &'a Path,
    /// Which start of this stage this is (1 = first).
    pub attempt: u64,
    /// Extra environment variables.
    pub env: &'a [(&'a str, OsString)],
}

/// A started child. Not reaped until [`Spawned::reap`].
#[derive(Debug)]
pub struct Spawned {
    proc: std::process::Child,
    pid: u32,
    log: File,
}

impl Spawned {
    /// Its pid (= its process group id).
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends `signal` to its whole process group. Only valid before [`Spawned::reap`]
    /// (guaranteed by ownership: reaping consumes the child).
    pub fn signal_group(&self, signal: Signal) {
        let pgid = Pid::from_raw(self.pid as i32);
        if let Err(e) = nix::sys::signal::killpg(pgid, signal) {
            tracing::debug!(pid = self.pid, ?signal, "killpg: {e}");
        }
    }

    /// Reaps the child after its exit was reported and appends an exit line to its log.
    /// Returns the exit status and how the process ended: `kill_reason` if the supervisor
    /// killed it for a reason, else the described status.
    pub fn reap(mut self, kill_reason: Option<&str>) -> (Option<ExitStatus>, String) {
        let status = match self.proc.try_wait() {
            Ok(Some(s)) => Some(s),
            // Reported as exited by waitid, so this returns at once.
            Ok(None) => self.proc.wait().ok(),
            Err(e) => {
                tracing::error!(pid = self.pid, "waitpid: {e}");
                None
            }
        };
        let how = match (kill_reason, status) {
            (Some(r), _) => r.to_string(),
            (None, Some(s)) => describe_exit(s),
            (None, None) => "exit status unknown".to_string(),
        };
        append_line(
            &mut self.log,
            &format!(
                "--- {} showguard supervisor: pid {} ended: {how} ---",
                rfc3339(SystemTime::now()),
                self.pid
            ),
        );
        (status, how)
    }
}

/// Appends `line` and a newline to a stage's log in one `write` call. The log is opened
/// `O_APPEND` and the stage writes to the same file, so a line written in pieces (as
/// `writeln!` on a `File` does, one call per formatted piece) could be cut by the stage's
/// own output.
fn append_line(log: &mut File, line: &str) {
    let mut buf = String::with_capacity(line.len() + 1);
    buf.push_str(line);
    buf.push('\n');
    if let Err(e) = log.write_all(buf.as_bytes()) {
        tracing::warn!("writing a stage log line: {e}");
    }
}

/// Starts a stage. `on_message` is called (from a watcher thread) for every notification
/// line, `on_exit` once when the process has exited (it is not reaped yet).
///
/// Must be called from the supervisor's event-loop thread (see the module doc on
/// `PR_SET_PDEATHSIG`), and no other thread may spawn processes meanwhile: the pipe's write
/// end is inheritable for the duration of the call.
pub fn spawn(
    spec: &SpawnSpec<'_>,
    mut on_message: impl FnMut(Message) + Send + 'static,
    on_exit: impl FnOnce() + Send + 'static,
) -> Result<Spawned, SpawnError> {
    let log_err = |source| SpawnError::Log {
        path: spec.log.to_path_buf(),
        source,
    };
    let mut log = OpenOptions::new()
        .create(true)
        .append(true)
        .mode(0o600)
        .open(spec.log)
        .map_err(log_err)?;
    let out = log.try_clone().map_err(log_err)?;
    let err = log.try_clone().map_err(log_err)?;

    let (rd, wr) = nix::unistd::pipe2(OFlag::O_CLOEXEC).map_err(SpawnError::Pipe)?;
    // The child inherits the write end; everybody else must not.
    fcntl(&wr, FcntlArg::F_SETFD(FdFlag::empty())).map_err(SpawnError::Pipe)?;

    let program = spec.argv.first().cloned().unwrap_or_default();
    let mut cmd = Command::new(&program);
    cmd.args(spec.argv.iter().skip(1))
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .env(NOTIFY_FD_ENV, wr.as_raw_fd().to_string())
        .process_group(0);
    for (k, v) in spec.env {
        cmd.env(k, v);
    }
    set_parent_death_signal(&mut cmd);
    let spawned = cmd.spawn();
    // Our copy of the write end must go, or the pipe never reports the child's death.
    drop(wr);
    let proc = spawned.map_err(|source| SpawnError::Exec {
        program: program.clone(),
        source,
    })?;
    let pid = proc.id();
    append_line(
        &mut log,
        &format!(
            "--- {} showguard supervisor: started {} pid {pid} attempt {}: {} ---",
            rfc3339(SystemTime::now()),
            spec.name,
            spec.attempt,
            spec.argv.join(" ")
        ),
    );
    let child = Spawned { proc, pid, log };

    let reader = std::thread::Builder::new()
        .name(format!("sg-notify-{}", spec.name))
        .spawn(move || {
            let mut reader = BufReader::new(File::from(rd));
            let mut buf = Vec::new();
            loop {
                buf.clear();
                match reader.by_ref().take(MAX_LINE).read_until(b'\n', &mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {}
                }
                let line = String::from_utf8_lossy(&buf);
                match Message::parse(&line) {
                    Ok(m) => on_message(m),
                    Err(e) => tracing::warn!(pid, "{e}"),
                }
            }
        });
    let waiter = reader.and_then(|_| {
        std::thread::Builder::new()
            .name(format!("sg-wait-{}", spec.name))
            .spawn(move || {
                let id = || Id::Pid(Pid::from_raw(pid as i32));
                let flags = WaitPidFlag::WEXITED | WaitPidFlag::WNOWAIT;
                while let Err(Errno::EINTR) = waitid(id(), flags) {}
                on_exit();
            })
    });
    if let Err(e) = waiter {
        child.signal_group(Signal::SIGKILL);
        child.reap(Some("killed: no watcher thread"));
        return Err(SpawnError::Thread(e));
    }
    Ok(child)
}

/// Makes the child get SIGKILL when the supervisor (the spawning thread) dies.
#[allow(unsafe_code)]
fn set_parent_death_signal(cmd: &mut Command) {
    let parent = nix::unistd::getpid();
    // SAFETY: the closure runs in the forked child before exec and only makes the
    // async-signal-safe system calls prctl(2) and getppid(2); it neither allocates nor
    // takes locks (the error values are plain errno numbers).
    unsafe {
        cmd.pre_exec(move || {
            nix::sys::prctl::set_pdeathsig(Signal::SIGKILL).map_err(std::io::Error::from)?;
            // The supervisor died between fork and prctl: the signal would never come.
            if nix::unistd::getppid() != parent {
                return Err(std::io::Error::from(Errno::ESRCH));
            }
            Ok(())
        });
    }
}

/// `exit 3`, `signal 9 (SIGKILL)`, `signal 11 (SIGSEGV, core dumped)`.
pub fn describe_exit(status: ExitStatus) -> String {
    if let Some(code) = status.code() {
        return format!("exit {code}");
    }
    match status.signal() {
        Some(sig) => {
            let name = Signal::try_from(sig).map_or("unknown", |s| s.as_str());
            if status.core_dumped() {
                format!("signal {sig} ({name}, core dumped)")
            } else {
                format!("signal {sig} ({name})")
            }
        }
        None => format!("{status}"),
    }
}

/// `2026-05-01T12:34:56.789Z` (UTC), without a date crate.
pub fn rfc3339(t: SystemTime) -> String {
    let d = t.duration_since(SystemTime::UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs();
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Howard Hinnant's civil_from_days.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60,
        d.subsec_millis()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn formats_times_and_exits() {
        let t = SystemTime::UNIX_EPOCH + Duration::from_millis(1_709_210_096_789);
        assert_eq!(rfc3339(t), "2024-02-29T12:34:56.789Z");
        assert_eq!(rfc3339(SystemTime::UNIX_EPOCH), "1970-01-01T00:00:00.000Z");
        assert_eq!(describe_exit(ExitStatus::from_raw(3 << 8)), "exit 3");
        assert_eq!(describe_exit(ExitStatus::from_raw(9)), "signal 9 (SIGKILL)");
    }
}
