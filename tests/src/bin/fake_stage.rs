//! `fake-stage`: a stand-in stage process for the supervisor tests. It speaks the
//! readiness/heartbeat protocol of `showguard_shared::notify` and misbehaves on request.
//!
//! Flags:
//! * `--ready-after-ms N`: send `READY` N ms after the start (default 0);
//! * `--never-ready`: never send `READY`;
//! * `--crash-after-ms N --exit-code C`: exit with code C (default 1) N ms after the start;
//! * `--heartbeat-ms N`: heartbeat period once ready (default 50);
//! * `--ignore-sigterm`: do not react to SIGTERM (it is blocked and never read).
//!
//! Without `--ignore-sigterm` a SIGTERM makes it exit 0. It prints timestamped lines
//! (`fake-stage start|ready|sigterm <unix-ms>`) to stdout, which the supervisor appends to
//! the stage's log, so tests can check the start and stop order.

use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::signal::{SigSet, Signal};
use nix::sys::signalfd::{SfdFlags, SignalFd};
use showguard_shared::notify::{Notifier, StageStats};
use std::io::Write;
use std::os::fd::AsFd;
use std::process::ExitCode;
use std::time::{Duration, Instant, SystemTime};

#[derive(Debug)]
struct Args {
    ready_after: Duration,
    never_ready: bool,
    crash_after: Option<Duration>,
    exit_code: u8,
    heartbeat: Duration,
    ignore_sigterm: bool,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        ready_after: Duration::ZERO,
        never_ready: false,
        crash_after: None,
        exit_code: 1,
        heartbeat: Duration::from_millis(50),
        ignore_sigterm: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = |name: &str| -> Result<u64, String> {
            it.next()
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| format!("{name} needs a number"))
        };
        match flag.as_str() {
            "--ready-after-ms" => a.ready_after = Duration::from_millis(value(&flag)?),
            "--crash-after-ms" => a.crash_after = Some(Duration::from_millis(value(&flag)?)),
            "--exit-code" => a.exit_code = u8::try_from(value(&flag)?).map_err(|_| "--exit-code: 0-255")?,
            "--heartbeat-ms" => a.heartbeat = Duration::from_millis(value(&flag)?.max(1)),
            "--never-ready" => a.never_ready = true,
            "--ignore-sigterm" => a.ignore_sigterm = true,
            other => return Err(format!("unknown flag {other}")),
        }
    }
    Ok(a)
}

fn say(what: &str) {
    let ms = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default()
        .as_millis();
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "fake-stage {what} {ms}");
    let _ = out.flush();
}

fn main() -> ExitCode {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("fake-stage: {e}");
            return ExitCode::from(2);
        }
    };
    say("start");
    // SIGTERM is blocked either way: read from a signalfd, or left pending for ever.
    let mut mask = SigSet::empty();
    mask.add(Signal::SIGTERM);
    if let Err(e) = mask.thread_block() {
        eprintln!("fake-stage: blocking SIGTERM: {e}");
        return ExitCode::from(2);
    }
    let sigfd = if args.ignore_sigterm {
        None
    } else {
        match SignalFd::with_flags(&mask, SfdFlags::SFD_CLOEXEC) {
            Ok(fd) => Some(fd),
            Err(e) => {
                eprintln!("fake-stage: signalfd: {e}");
                return ExitCode::from(2);
            }
        }
    };
    let mut notifier = match Notifier::from_env() {
        Ok(n) => n,
        Err(e) => {
            eprintln!("fake-stage: {e}");
            return ExitCode::from(2);
        }
    };

    let t0 = Instant::now();
    let mut ready = false;
    let mut next_beat = t0;
    let mut stats = StageStats::default();
    loop {
        let now = Instant::now();
        let elapsed = now.duration_since(t0);
        if args.crash_after.is_some_and(|c| elapsed >= c) {
            eprintln!("fake-stage: crashing with exit code {}", args.exit_code);
            return ExitCode::from(args.exit_code);
        }
        if !ready && !args.never_ready && elapsed >= args.ready_after {
            ready = true;
            // Stamped before the notification: the supervisor may start the next stage
            // as soon as READY arrives, and that stage's `start` stamp must not come
            // before this one (the ordering test read a stamp taken after READY).
            say("ready");
            if let Some(n) = notifier.as_mut() {
                n.ready();
            }
            next_beat = now + args.heartbeat;
        }
        if ready && now >= next_beat {
            stats.samples_in += 10;
            stats.samples_out += 9;
            stats.latency_p50_us = 12.5;
            stats.latency_p99_us = 80.0;
            if let Some(n) = notifier.as_mut() {
                n.heartbeat(&stats);
            }
            next_beat += args.heartbeat;
            if next_beat < now {
                next_beat = now + args.heartbeat;
            }
        }
        // Sleep until the next thing to do, or a SIGTERM.
        let mut due = vec![];
        if ready {
            due.push(next_beat);
        } else if !args.never_ready {
            due.push(t0 + args.ready_after);
        }
        if let Some(c) = args.crash_after {
            due.push(t0 + c);
        }
        let wait = due.into_iter().min().map_or(Duration::from_secs(3600), |d| {
            d.saturating_duration_since(Instant::now())
        });
        match &sigfd {
            None => std::thread::sleep(wait),
            Some(fd) => {
                let timeout = PollTimeout::try_from(wait).unwrap_or(PollTimeout::MAX);
                let mut fds = [PollFd::new(fd.as_fd(), PollFlags::POLLIN)];
                if poll(&mut fds, timeout).is_ok_and(|n| n > 0) && matches!(fd.read_signal(), Ok(Some(_))) {
                    say("sigterm");
                    return ExitCode::SUCCESS;
                }
            }
        }
    }
}
