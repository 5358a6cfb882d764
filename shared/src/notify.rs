//! Readiness and heartbeat notification from a stage process to its supervisor, in the
//! spirit of `sd_notify(READY=1 / WATCHDOG=1)` and s6's `notification-fd`.
//!
//! The supervisor creates a pipe per stage, keeps the read end and passes the number of the
//! inherited write end in the environment variable [`NOTIFY_FD_ENV`]. The stage writes one
//! line per message:
//!
//! * `READY\n` once, when it is ready to do its work;
//! * `HEARTBEAT <json>\n` from its main loop (about every 200 ms), `<json>` being a
//!   [`StageStats`]. A stage that is hung or stopped (`SIGSTOP`) stops beating and is killed
//!   and restarted by the supervisor's watchdog.
//!
//! **Invariant: notifying never blocks the stage for long and never panics.** The write end
//! is switched to `O_NONBLOCK`; a heartbeat that does not fit into a full pipe is dropped
//! (the next one carries fresher numbers anyway); a gone supervisor (`EPIPE`) silences the
//! notifier for good. Every message is far below `PIPE_BUF`, so writes are atomic: the
//! reader never sees half a line. Rust binaries ignore `SIGPIPE`, so `EPIPE` arrives as an
//! error, not as a signal.
//!
//! A stage started by hand (no variable) gets `None` from [`Notifier::from_env`] and simply
//! skips notifying.

use nix::errno::Errno;
use nix::fcntl::{FcntlArg, FdFlag, OFlag, fcntl};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::stat::{SFlag, fstat};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::os::fd::{AsFd, FromRawFd, OwnedFd, RawFd};
use std::sync::atomic::{AtomicBool, Ordering};

/// Environment variable holding the number of the inherited notification write fd.
pub const NOTIFY_FD_ENV: &str = "SHOWGUARD_NOTIFY_FD";

/// How long [`Notifier::ready`] waits for room in a full pipe before giving up.
const READY_WAIT_MS: u16 = 1000;

/// Numbers a stage reports with every heartbeat.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StageStats {
    /// Samples received since the stage started.
    pub samples_in: u64,
    /// Samples published since the stage started.
    pub samples_out: u64,
    /// Median processing latency, microseconds.
    pub latency_p50_us: f64,
    /// 99th percentile processing latency, microseconds.
    pub latency_p99_us: f64,
    /// Sequence number (or id) of the last incident the stage handled, 0 if none.
    pub last_incident: u64,
    /// Optional per-kind counters (e.g. the telemetry stage's rejected packets by kind:
    /// `truncated`, `bad_crc`, `replay`, …); omitted when empty. Keep it to a few dozen
    /// short keys: a heartbeat line must stay below `PIPE_BUF`.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub counters: std::collections::BTreeMap<String, u64>,
}

/// One message of the wire protocol.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// `READY`: the stage is up.
    Ready,
    /// `HEARTBEAT <json>`: the stage is alive, with its current numbers.
    Heartbeat(StageStats),
}

impl Message {
    /// The line for this message, newline included.
    pub fn to_line(&self) -> String {
        match self {
            Message::Ready => "READY\n".to_string(),
            Message::Heartbeat(stats) => heartbeat_line(stats),
        }
    }

    /// Parses one line (with or without its newline).
    pub fn parse(line: &str) -> Result<Self, NotifyError> {
        let line = line.trim_end_matches(['\n', '\r']);
        if line == "READY" {
            return Ok(Message::Ready);
        }
        if let Some(json) = line.strip_prefix("HEARTBEAT ") {
            return serde_json::from_str(json)
                .map(Message::Heartbeat)
                .map_err(|e| NotifyError::BadMessage {
                    line: line.to_string(),
                    reason: e.to_string(),
                });
        }
        Err(NotifyError::BadMessage {
            line: line.to_string(),
            reason: "expected `READY` or `HEARTBEAT <json>`".to_string(),
        })
    }
}

/// The `HEARTBEAT <json>\n` line of `stats`.
fn heartbeat_line(stats: &StageStats) -> String {
    // Plain numbers and string keys: serialising cannot fail; NaN/inf become `null`.
    let json = serde_json::to_string(stats).unwrap_or_else(|_| "{}".to_string());
    format!("HEARTBEAT {json}\n")
}

/// Errors setting up a notifier or parsing a message.
#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    /// The variable is not a file descriptor number.
    #[error("{NOTIFY_FD_ENV}={value}: not a file descriptor number")]
    BadValue {
        /// The variable's value.
        value: String,
    },
    /// The descriptor is not open in this process.
    #[error("{NOTIFY_FD_ENV}={fd}: descriptor is not open")]
    NotOpen {
        /// The descriptor.
        fd: RawFd,
    },
    /// The descriptor is open but not a pipe.
    #[error("{NOTIFY_FD_ENV}={fd}: descriptor is not a pipe")]
    NotAPipe {
        /// The descriptor.
        fd: RawFd,
    },
    /// The descriptor was already taken by an earlier [`Notifier::from_env`].
    #[error("{NOTIFY_FD_ENV}: the notification descriptor was already taken")]
    AlreadyTaken,
    /// `fcntl`/`fstat` on the descriptor failed.
    #[error("notification descriptor {fd}: {source}")]
    Sys {
        /// The descriptor.
        fd: RawFd,
        /// The system error.
        source: Errno,
    },
    /// A line that is not a protocol message.
    #[error("bad notification line {line:?}: {reason}")]
    BadMessage {
        /// The line.
        line: String,
        /// What is wrong.
        reason: String,
    },
}

/// Set once the inherited descriptor has been turned into an [`OwnedFd`].
static TAKEN: AtomicBool = AtomicBool::new(false);

/// The stage side of the notification pipe.
#[derive(Debug)]
pub struct Notifier {
    pipe: std::fs::File,
    /// The supervisor is gone (`EPIPE`): stay silent.
    closed: bool,
    /// Heartbeats dropped because the pipe was full.
    dropped: u64,
}

impl Notifier {
    /// The notifier the supervisor set up for this process, or `None` when
    /// [`NOTIFY_FD_ENV`] is absent (a stage started by hand).
    ///
    /// Takes ownership of the descriptor (once per process; a second call returns
    /// [`NotifyError::AlreadyTaken`]), marks it close-on-exec so that programs this stage
    /// runs do not inherit it, and switches it to non-blocking writes.
    pub fn from_env() -> Result<Option<Self>, NotifyError> {
        let Ok(value) = std::env::var(NOTIFY_FD_ENV) else {
            return Ok(None);
        };
        let fd: RawFd = value
            .trim()
            .parse()
            .ok()
            .filter(|fd| *fd >= 0)
            .ok_or_else(|| NotifyError::BadValue { value: value.clone() })?;
        if TAKEN.swap(true, Ordering::SeqCst) {
            return Err(NotifyError::AlreadyTaken);
        }
        Self::take_raw(fd).map(Some)
    }

    /// Wraps an already owned pipe write end (for tests and embedders).
    pub fn from_fd(fd: OwnedFd) -> Result<Self, NotifyError> {
        Self::setup(fd).map_err(|(_, e)| e)
    }

    #[allow(unsafe_code)]
    fn take_raw(fd: RawFd) -> Result<Self, NotifyError> {
        // SAFETY: F_GETFD only reads the descriptor flags; on a number that is not open it
        // fails with EBADF and touches nothing.
        if unsafe { nix::libc::fcntl(fd, nix::libc::F_GETFD) } < 0 {
            return Err(NotifyError::NotOpen { fd });
        }
        // SAFETY: the descriptor is open (checked above), it was inherited from the
        // supervisor for this process's exclusive use as the notification pipe, and the
        // TAKEN flag guarantees that ownership is taken at most once per process.
        let owned = unsafe { OwnedFd::from_raw_fd(fd) };
        Self::setup(owned).map_err(|(fd, e)| {
            // Leave a descriptor we were wrongly pointed at open, as we found it.
            std::mem::forget(fd);
            e
        })
    }

    /// Checks that `fd` is a pipe and prepares it; gives the descriptor back on failure.
    fn setup(fd: OwnedFd) -> Result<Self, (OwnedFd, NotifyError)> {
        use std::os::fd::AsRawFd;
        let raw = fd.as_raw_fd();
        let sys = |source| NotifyError::Sys { fd: raw, source };
        let prepared = fstat(fd.as_fd()).map_err(sys).and_then(|st| {
            if SFlag::from_bits_truncate(st.st_mode) & SFlag::S_IFMT != SFlag::S_IFIFO {
                return Err(NotifyError::NotAPipe { fd: raw });
            }
            fcntl(fd.as_fd(), FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC)).map_err(sys)?;
            let flags = fcntl(fd.as_fd(), FcntlArg::F_GETFL).map_err(sys)?;
            let flags = OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK;
            fcntl(fd.as_fd(), FcntlArg::F_SETFL(flags)).map_err(sys)?;
            Ok(())
        });
        if let Err(e) = prepared {
            return Err((fd, e));
        }
        Ok(Self {
            pipe: std::fs::File::from(fd),
            closed: false,
            dropped: 0,
        })
    }

    /// Tells the supervisor the stage is ready. Waits up to a second for room in a full
    /// pipe (only possible with a wedged supervisor); never fails.
    pub fn ready(&mut self) {
        let line = Message::Ready.to_line();
        if self.try_write(&line) == Written::Full {
            let mut fds = [PollFd::new(self.pipe.as_fd(), PollFlags::POLLOUT)];
            if poll(&mut fds, PollTimeout::from(READY_WAIT_MS)).is_ok_and(|n| n > 0) {
                let _ = self.try_write(&line);
            }
        }
    }

    /// Sends a heartbeat with the stage's current numbers; dropped if the pipe is full.
    pub fn heartbeat(&mut self, stats: &StageStats) {
        if self.try_write(&heartbeat_line(stats)) == Written::Full {
            self.dropped += 1;
        }
    }

    /// Heartbeats dropped so far because the supervisor did not read fast enough.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Whether the supervisor has gone away (the notifier is silent from then on).
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    fn try_write(&mut self, line: &str) -> Written {
        if self.closed {
            return Written::Closed;
        }
        loop {
            // One write of less than PIPE_BUF bytes: all or nothing.
            match self.pipe.write(line.as_bytes()) {
                Ok(_) => return Written::Done,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Written::Full,
                Err(_) => {
                    // EPIPE (supervisor gone) or anything else: stop trying.
                    self.closed = true;
                    return Written::Closed;
                }
            }
        }
    }
}

#[derive(Debug, PartialEq, Eq)]
enum Written {
    Done,
    Full,
    Closed,
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{BufRead, BufReader};

    fn stats() -> StageStats {
        StageStats {
            samples_in: 10,
            samples_out: 9,
            latency_p50_us: 1.5,
            latency_p99_us: 20.0,
            last_incident: 3,
            counters: Default::default(),
        }
    }

    #[test]
    fn lines_round_trip() {
        for m in [Message::Ready, Message::Heartbeat(stats())] {
            assert_eq!(Message::parse(&m.to_line()).unwrap(), m);
        }
        let mut with = stats();
        with.counters.insert("bad_crc".into(), 7);
        let line = Message::Heartbeat(with.clone()).to_line();
        assert!(line.contains("\"counters\":{\"bad_crc\":7}"), "{line}");
        assert_eq!(Message::parse(&line).unwrap(), Message::Heartbeat(with));
        // A line of an older stage without counters still parses.
        assert!(!Message::Heartbeat(stats()).to_line().contains("counters"));
        assert!(Message::parse("HELLO").is_err());
        assert!(Message::parse("HEARTBEAT {").is_err());
    }

    #[test]
    fn writes_lines_and_survives_full_and_closed_pipe() {
        let (rd, wr) = nix::unistd::pipe().unwrap();
        let mut n = Notifier::from_fd(wr).unwrap();
        n.ready();
        n.heartbeat(&stats());
        let mut reader = BufReader::new(std::fs::File::from(rd));
        let mut line = String::new();
        reader.read_line(&mut line).unwrap();
        assert_eq!(Message::parse(&line).unwrap(), Message::Ready);
        line.clear();
        reader.read_line(&mut line).unwrap();
        assert_eq!(Message::parse(&line).unwrap(), Message::Heartbeat(stats()));
        // Fill the pipe: heartbeats are dropped, not blocking.
        for _ in 0..10_000 {
            n.heartbeat(&stats());
        }
        assert!(n.dropped() > 0);
        assert!(!n.is_closed());
        drop(reader);
        n.heartbeat(&stats());
        n.heartbeat(&stats());
        assert!(n.is_closed());
    }

    #[test]
    fn rejects_a_non_pipe() {
        let f = std::fs::File::open("/dev/null").unwrap();
        let e = Notifier::from_fd(OwnedFd::from(f)).unwrap_err();
        assert!(matches!(e, NotifyError::NotAPipe { .. }), "{e}");
    }
}
