#![allow(clippy::unwrap_used)]
//! The supervisor end to end: the real `showguard` binary (`up`, `status`, `start`, `stop`,
//! `restart`, `logs`, `down`) supervising `fake-stage` processes that misbehave on request.
//!
//! Every test has its own runtime directory and config; a guard runs `down` at the end and
//! kills the daemon's process group if anything is left (its stages die with it through
//! their parent-death signal).

use nix::sys::signal::{Signal, kill, killpg};
use nix::unistd::Pid;
use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const FAKE: &str = env!("CARGO_BIN_EXE_fake-stage");
const STAGES: [&str; 5] = ["telemetry", "predictor", "fusion", "planner", "recovery"];

/// Timeouts of the test configs (small, so the file runs quickly).
const HEARTBEAT_TIMEOUT_MS: u64 = 400;
const BACKOFF_INITIAL_MS: u64 = 20;
const READY_AFTER_MS: u64 = 20;
const MAX_RESTARTS: u64 = 3;

fn showguard() -> PathBuf {
    showguard_tests::workspace_bin("showguard")
}

/// A stage of a test config: name and extra `fake-stage` flags.
struct StageDef<'a> {
    name: &'a str,
    flags: &'a [&'a str],
    restart: &'a str,
}

fn normal(name: &str) -> StageDef<'_> {
    StageDef {
        name,
        flags: &[],
        restart: "permanent",
    }
}

/// A test config: small timeouts, `overrides` replacing some of them.
fn config(stages: &[StageDef<'_>], overrides: &[(&str, &str)]) -> String {
    let backoff = BACKOFF_INITIAL_MS.to_string();
    let beat = HEARTBEAT_TIMEOUT_MS.to_string();
    let restarts = MAX_RESTARTS.to_string();
    let mut keys: Vec<(&str, &str)> = vec![
        ("max_restarts", &restarts),
        ("restart_period_s", "10"),
        ("backoff_initial_ms", &backoff),
        ("backoff_max_ms", "50"),
        ("ready_timeout_ms", "1000"),
        ("heartbeat_timeout_ms", &beat),
        ("stop_timeout_ms", "500"),
    ];
    for (k, v) in overrides {
        match keys.iter_mut().find(|(key, _)| key == k) {
            Some(entry) => entry.1 = v,
            None => keys.push((k, v)),
        }
    }
    let mut t = String::from("[supervisor]\n");
    for (k, v) in keys {
        t.push_str(&format!("{k} = {v}\n"));
    }
    for s in stages {
        let mut argv = vec![
            FAKE.to_string(),
            "--heartbeat-ms".into(),
            "50".into(),
            "--ready-after-ms".into(),
            READY_AFTER_MS.to_string(),
        ];
        argv.extend(s.flags.iter().map(|f| f.to_string()));
        let argv: Vec<String> = argv.iter().map(|a| format!("{a:?}")).collect();
        t.push_str(&format!(
            "[[supervisor.stage]]\nname = \"{}\"\nrestart = \"{}\"\ncommand = [{}]\n",
            s.name,
            s.restart,
            argv.join(", ")
        ));
    }
    t
}

fn five_normal() -> String {
    let defs: Vec<_> = STAGES.iter().map(|n| normal(n)).collect();
    config(&defs, &[])
}

/// Runs a command with a deadline; a hung CLI fails the test instead of hanging it.
fn run_with_timeout(mut cmd: Command, timeout: Duration) -> Output {
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(timeout) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            let _ = kill(Pid::from_raw(pid as i32), Signal::SIGKILL);
            panic!("{cmd:?} did not finish within {timeout:?}");
        }
    }
}

/// Whether a process exists and is not a zombie (an orphan's zombie may linger when the
/// container's init does not reap).
fn alive(pid: i64) -> bool {
    if kill(Pid::from_raw(pid as i32), None).is_err() {
        return false;
    }
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // pid (comm) STATE ...
    let state = stat
        .rsplit_once(')')
        .and_then(|(_, rest)| rest.trim_start().chars().next());
    state.is_some_and(|c| c != 'Z')
}

/// One supervisor under test, cleaned up on drop (also when the test fails).
struct Sup {
    _tmp: tempfile::TempDir,
    rt: PathBuf,
    cfg: PathBuf,
    daemon: Option<i32>,
}

impl Sup {
    fn new(config_text: &str) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let rt = tmp.path().join("rt");
        let cfg = tmp.path().join("showguard.toml");
        std::fs::write(&cfg, config_text).unwrap();
        Self {
            _tmp: tmp,
            rt,
            cfg,
            daemon: None,
        }
    }

    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(showguard());
        c.arg("--runtime-dir")
            .arg(&self.rt)
            .arg("--config")
            .arg(&self.cfg)
            .args(args)
            .env_remove("SHOWGUARD_CONFIG")
            .env_remove("SHOWGUARD_RUNTIME_DIR");
        c
    }

    fn sg(&self, args: &[&str]) -> Output {
        run_with_timeout(self.cmd(args), Duration::from_secs(30))
    }

    fn up(&mut self) -> Output {
        let out = self.sg(&["up"]);
        if let Some(pid) = self.daemon_pid() {
            self.daemon = Some(pid);
        }
        out
    }

    fn up_ok(&mut self) {
        let out = self.up();
        assert!(out.status.success(), "up failed: {}", text(&out));
    }

    fn daemon_pid(&self) -> Option<i32> {
        std::fs::read_to_string(self.rt.join("supervisor.pid"))
            .ok()
            .and_then(|s| s.trim().parse().ok())
    }

    fn status(&self) -> Value {
        let out = self.sg(&["status", "--format", "json"]);
        assert!(out.status.success(), "status failed: {}", text(&out));
        serde_json::from_slice(&out.stdout).unwrap()
    }

    fn stage(&self, name: &str) -> Value {
        let st = self.status();
        st["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .cloned()
            .unwrap()
    }

    /// Polls `status` until `pred` holds (test-side polling; the daemon never polls).
    fn wait_for(&self, what: &str, timeout: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            let st = self.status();
            if pred(&st) {
                return st;
            }
            assert!(t0.elapsed() < timeout, "timed out waiting for {what}: {st:#}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn log(&self, stage: &str) -> String {
        std::fs::read_to_string(self.rt.join("logs").join(format!("{stage}.log"))).unwrap_or_default()
    }
}

impl Drop for Sup {
    fn drop(&mut self) {
        if self.rt.join("control.sock").exists() {
            let mut c = self.cmd(&["down"]);
            c.stdout(Stdio::null()).stderr(Stdio::null());
            if let Ok(mut child) = c.spawn() {
                let t0 = Instant::now();
                while t0.elapsed() < Duration::from_secs(20) {
                    if let Ok(Some(_)) = child.try_wait() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                let _ = child.kill();
                let _ = child.wait();
            }
        }
        if let Some(pid) = self.daemon.or_else(|| self.daemon_pid()) {
            // The daemon leads its own session and process group.
            let _ = killpg(Pid::from_raw(pid), Signal::SIGKILL);
        }
    }
}

fn text(out: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn stages(st: &Value) -> &Vec<Value> {
    st["stages"].as_array().unwrap()
}

fn row<'a>(st: &'a Value, name: &str) -> &'a Value {
    stages(st).iter().find(|s| s["name"] == name).unwrap()
}

fn pid_of(st: &Value, name: &str) -> i64 {
    row(st, name)["pid"].as_i64().unwrap()
}

fn all_running(st: &Value) -> bool {
    stages(st).iter().all(|s| s["state"] == "running")
}

/// The unix-ms timestamps of `fake-stage <what> <ms>` lines in a log.
fn stamps(log: &str, what: &str) -> Vec<u128> {
    let prefix = format!("fake-stage {what} ");
    log.lines()
        .filter_map(|l| l.strip_prefix(&prefix))
        .filter_map(|v| v.trim().parse().ok())
        .collect()
}

#[test]
fn up_starts_in_order_status_shows_all_and_down_stops_in_reverse() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    let st = sup.status();
    let names: Vec<_> = stages(&st).iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(names, STAGES);
    let mut pids = vec![];
    for s in stages(&st) {
        assert_eq!(s["state"], "running", "{st:#}");
        let pid = s["pid"].as_i64().unwrap();
        assert!(alive(pid));
        pids.push(pid);
        assert_eq!(s["restarts"], 0);
        assert!(s["last_exit"].is_null());
        for key in ["uptime_s", "heartbeat_age_ms"] {
            assert!(s[key].is_number(), "{key}: {s:#}");
        }
        for key in ["samples_in", "samples_out", "latency_p50_us", "latency_p99_us"] {
            assert!(s.get(key).is_some(), "{key} missing: {s:#}");
        }
        // Per-kind input counters (the telemetry stage's hostile-input kinds; empty for
        // the others).
        assert!(s["counters"].is_object(), "counters: {s:#}");
        assert_eq!(s.as_object().unwrap().len(), 12, "{s:#}");
    }
    // Heartbeat numbers arrive.
    let st = sup.wait_for("heartbeat stats", Duration::from_secs(2), |st| {
        stages(st)
            .iter()
            .all(|s| s["samples_in"].as_u64().unwrap_or(0) > 0)
    });
    assert_eq!(row(&st, "fusion")["latency_p99_us"], 80.0);
    // Each stage started after the previous one was ready.
    for w in STAGES.windows(2) {
        let ready = stamps(&sup.log(w[0]), "ready")[0];
        let start = stamps(&sup.log(w[1]), "start")[0];
        assert!(start >= ready, "{} started before {} was ready", w[1], w[0]);
    }
    let table = sup.sg(&["status"]);
    assert!(String::from_utf8_lossy(&table.stdout).contains("running"));

    let out = sup.sg(&["down"]);
    assert!(out.status.success(), "{}", text(&out));
    for pid in pids {
        assert!(!alive(pid), "stage pid {pid} still alive after down");
    }
    assert!(!sup.rt.join("control.sock").exists());
    assert!(!sup.rt.join("supervisor.pid").exists());
    if let Some(d) = sup.daemon {
        assert!(!alive(d as i64), "daemon still alive");
    }
    // Stopped in reverse order, each after the next one had exited.
    let terms: Vec<u128> = STAGES.iter().map(|s| stamps(&sup.log(s), "sigterm")[0]).collect();
    for i in 0..4 {
        assert!(terms[i] >= terms[i + 1], "stop order: {terms:?}");
    }
    let st = sup.sg(&["status"]);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("no supervisor running"));
}

#[test]
fn kill_9_restarts_only_that_stage_quickly() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    let before = sup.status();
    let victim = pid_of(&before, "fusion");
    let t0 = Instant::now();
    kill(Pid::from_raw(victim as i32), Signal::SIGKILL).unwrap();
    let after = sup.wait_for("fusion back", Duration::from_secs(5), |st| {
        let r = row(st, "fusion");
        r["state"] == "running" && r["pid"].as_i64().is_some_and(|p| p != victim)
    });
    let latency = t0.elapsed();
    println!(
        "restart latency after kill -9: {:.1} ms (backoff {BACKOFF_INITIAL_MS} ms, readiness {READY_AFTER_MS} ms)",
        latency.as_secs_f64() * 1e3
    );
    assert!(
        latency < Duration::from_millis(500 + READY_AFTER_MS),
        "restart took {latency:?}"
    );
    let r = row(&after, "fusion");
    assert_eq!(r["restarts"], 1);
    assert_eq!(r["last_exit"], "signal 9 (SIGKILL)");
    for name in STAGES.iter().filter(|n| **n != "fusion") {
        assert_eq!(pid_of(&after, name), pid_of(&before, name), "{name} was touched");
        assert_eq!(row(&after, name)["restarts"], 0);
    }
    let log = sup.log("fusion");
    assert!(log.contains("attempt 2"), "{log}");
    assert!(log.contains("ended: signal 9 (SIGKILL)"), "{log}");
}

#[test]
fn sigstopped_stage_is_killed_by_the_heartbeat_watchdog_and_restarted() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    let before = sup.status();
    let victim = pid_of(&before, "planner");
    let t0 = Instant::now();
    kill(Pid::from_raw(victim as i32), Signal::SIGSTOP).unwrap();
    let after = sup.wait_for("planner restarted", Duration::from_secs(5), |st| {
        let r = row(st, "planner");
        r["state"] == "running" && r["pid"].as_i64().is_some_and(|p| p != victim)
    });
    let took = t0.elapsed();
    println!("SIGSTOP to running again: {:.0} ms", took.as_secs_f64() * 1e3);
    assert!(
        took >= Duration::from_millis(HEARTBEAT_TIMEOUT_MS - 100),
        "{took:?}"
    );
    assert_eq!(row(&after, "planner")["last_exit"], "killed: heartbeat timeout");
    assert!(!alive(victim));
    for name in STAGES.iter().filter(|n| **n != "planner") {
        assert_eq!(pid_of(&after, name), pid_of(&before, name));
    }
}

#[test]
fn crash_loop_marks_the_stage_failed_and_spares_the_others() {
    let defs: Vec<_> = STAGES
        .iter()
        .map(|n| {
            if *n == "predictor" {
                StageDef {
                    name: n,
                    flags: &["--crash-after-ms", "0", "--exit-code", "3"],
                    restart: "permanent",
                }
            } else {
                normal(n)
            }
        })
        .collect();
    let mut sup = Sup::new(&config(&defs, &[]));
    let out = sup.up();
    assert!(
        !out.status.success(),
        "up should report the failure: {}",
        text(&out)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("predictor") && err.contains("exit 3"), "{err}");
    let st = sup.status();
    let p = row(&st, "predictor");
    assert_eq!(p["state"], "failed", "{st:#}");
    assert_eq!(p["restarts"], MAX_RESTARTS);
    assert_eq!(p["last_exit"], "exit 3");
    assert!(p["pid"].is_null());
    for name in STAGES.iter().filter(|n| **n != "predictor") {
        assert_eq!(row(&st, name)["state"], "running", "{name}: {st:#}");
    }
    // Stays failed; `start` tries again (and fails again, reporting why).
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(sup.stage("predictor")["state"], "failed");
    let out = sup.sg(&["start", "predictor"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("failed"),
        "{}",
        text(&out)
    );
    assert_eq!(sup.stage("predictor")["restarts"], 2 * MAX_RESTARTS + 1);
}

#[test]
fn never_ready_stage_is_killed_after_the_ready_timeout() {
    let defs = [
        normal("telemetry"),
        StageDef {
            name: "predictor",
            flags: &["--never-ready"],
            restart: "permanent",
        },
        normal("fusion"),
    ];
    let mut sup = Sup::new(&config(
        &defs,
        &[("ready_timeout_ms", "300"), ("max_restarts", "1")],
    ));
    let t0 = Instant::now();
    let out = sup.up();
    assert!(!out.status.success(), "{}", text(&out));
    assert!(t0.elapsed() >= Duration::from_millis(600));
    let st = sup.status();
    let p = row(&st, "predictor");
    assert_eq!(p["state"], "failed");
    assert_eq!(p["last_exit"], "killed: not ready after 300 ms");
    assert_eq!(p["restarts"], 1);
    // The stage after it was still started.
    assert_eq!(row(&st, "fusion")["state"], "running");
}

#[test]
fn stop_start_and_restart_one_stage() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    let before = sup.status();
    let old = pid_of(&before, "fusion");

    let out = sup.sg(&["stop", "fusion"]);
    assert!(out.status.success(), "{}", text(&out));
    let st = sup.status();
    let f = row(&st, "fusion");
    assert_eq!(f["state"], "stopped");
    assert!(f["pid"].is_null());
    assert_eq!(f["last_exit"], "exit 0");
    assert!(!alive(old));
    // Not restarted behind our back.
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(sup.stage("fusion")["state"], "stopped");

    let out = sup.sg(&["start", "fusion"]);
    assert!(out.status.success(), "{}", text(&out));
    let st = sup.status();
    let started = pid_of(&st, "fusion");
    assert_eq!(row(&st, "fusion")["state"], "running");
    assert_ne!(started, old);

    // `logs --follow` sees what is appended after it started.
    let mut follow = sup
        .cmd(&["logs", "fusion", "--follow"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let follow_out = follow.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(follow_out).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });

    let out = sup.sg(&["restart", "fusion"]);
    assert!(out.status.success(), "{}", text(&out));
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut seen = false;
    while let Ok(line) = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        if line.contains("attempt 3") {
            seen = true;
            break;
        }
    }
    let _ = follow.kill();
    let _ = follow.wait();
    assert!(seen, "logs --follow did not show the restart");
    let st = sup.status();
    let restarted = pid_of(&st, "fusion");
    assert_eq!(row(&st, "fusion")["state"], "running");
    assert_ne!(restarted, started);
    assert!(!alive(started));
    assert_eq!(row(&st, "fusion")["restarts"], 2);
    for name in STAGES.iter().filter(|n| **n != "fusion") {
        assert_eq!(pid_of(&st, name), pid_of(&before, name));
    }

    let out = sup.sg(&["logs", "fusion"]);
    assert!(out.status.success(), "{}", text(&out));
    let log = String::from_utf8_lossy(&out.stdout);
    for attempt in 1..=3 {
        assert!(log.contains(&format!("attempt {attempt}")), "{log}");
    }
    assert_eq!(stamps(&log, "sigterm").len(), 2, "{log}");
}

#[test]
fn second_up_fails_and_one_daemon_keeps_running() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    let daemon = sup.daemon.unwrap();
    let pids: Vec<i64> = STAGES.iter().map(|n| pid_of(&sup.status(), n)).collect();
    let out = sup.sg(&["up"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("already running (pid {daemon})")), "{err}");
    assert_eq!(sup.daemon_pid(), Some(daemon));
    let st = sup.status();
    for (name, pid) in STAGES.iter().zip(&pids) {
        assert_eq!(pid_of(&st, name), *pid, "{name} started twice");
    }
    // Same with --foreground.
    let out = sup.sg(&["up", "--foreground"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already running"));
}

#[test]
fn stale_socket_and_pid_file_of_a_dead_supervisor_are_cleaned() {
    let mut sup = Sup::new(&five_normal());
    std::fs::create_dir_all(sup.rt.join("logs")).unwrap();
    // A pid file and a socket nobody listens on.
    std::fs::write(sup.rt.join("supervisor.pid"), "999999\n").unwrap();
    drop(std::os::unix::net::UnixListener::bind(sup.rt.join("control.sock")).unwrap());
    assert!(sup.rt.join("control.sock").exists());
    sup.up_ok();
    assert_ne!(sup.daemon, Some(999_999));
    assert!(all_running(&sup.status()));
}

#[test]
fn unknown_stage_is_a_clear_error() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    for verb in ["start", "stop", "restart", "logs"] {
        let out = sup.sg(&[verb, "fuson"]);
        assert!(!out.status.success(), "{verb}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("unknown stage `fuson`"), "{verb}: {err}");
        assert!(
            err.contains("telemetry") && err.contains("recovery"),
            "{verb}: {err}"
        );
    }
    assert!(all_running(&sup.status()));
}

#[test]
fn bad_config_names_the_key_and_starts_nothing() {
    let mut sup = Sup::new(&five_normal().replace("max_restarts", "max_restart"));
    let out = sup.up();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("max_restart"), "{err}");
    assert!(!sup.rt.join("control.sock").exists());
    assert!(!sup.rt.join("supervisor.pid").exists());
    assert!(sup.daemon.is_none());

    let out = sup.sg(&["config", "validate"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("max_restart"));
    std::fs::write(&sup.cfg, five_normal()).unwrap();
    let out = sup.sg(&["config", "validate"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("5 stages"));
    let bad_stage = five_normal().replace("restart = \"permanent\"", "restart = \"sometimes\"");
    std::fs::write(&sup.cfg, bad_stage).unwrap();
    let out = sup.sg(&["config", "validate"]);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("sometimes"),
        "{}",
        text(&out)
    );
}

#[test]
fn down_sigkills_a_stage_that_ignores_sigterm() {
    let defs = [
        normal("telemetry"),
        StageDef {
            name: "stubborn",
            flags: &["--ignore-sigterm"],
            restart: "permanent",
        },
    ];
    let mut sup = Sup::new(&config(&defs, &[]));
    sup.up_ok();
    let st = sup.status();
    let stubborn = pid_of(&st, "stubborn");
    let other = pid_of(&st, "telemetry");
    let t0 = Instant::now();
    let out = sup.sg(&["down"]);
    let took = t0.elapsed();
    assert!(out.status.success(), "{}", text(&out));
    assert!(took >= Duration::from_millis(500), "down took only {took:?}");
    assert!(!alive(stubborn) && !alive(other));
    let log = sup.log("stubborn");
    assert!(
        log.contains("killed: still running 500 ms after SIGTERM"),
        "{log}"
    );
    assert!(stamps(&log, "sigterm").is_empty());
    assert_eq!(stamps(&sup.log("telemetry"), "sigterm").len(), 1);
}

#[test]
fn transient_and_temporary_stages_follow_their_policy() {
    let defs = [
        normal("telemetry"),
        StageDef {
            name: "done",
            flags: &["--crash-after-ms", "150", "--exit-code", "0"],
            restart: "transient",
        },
        StageDef {
            name: "broken",
            flags: &["--crash-after-ms", "150", "--exit-code", "4"],
            restart: "transient",
        },
        StageDef {
            name: "once",
            flags: &["--crash-after-ms", "150", "--exit-code", "5"],
            restart: "temporary",
        },
    ];
    let mut sup = Sup::new(&config(&defs, &[]));
    sup.up_ok();
    let st = sup.wait_for("policies applied", Duration::from_secs(5), |st| {
        row(st, "done")["state"] == "stopped"
            && row(st, "once")["state"] == "stopped"
            && row(st, "broken")["restarts"].as_u64().unwrap_or(0) >= 1
    });
    assert_eq!(row(&st, "done")["last_exit"], "exit 0");
    assert_eq!(row(&st, "done")["restarts"], 0);
    assert_eq!(row(&st, "once")["last_exit"], "exit 5");
    assert_eq!(row(&st, "once")["restarts"], 0);
    assert_eq!(row(&st, "telemetry")["state"], "running");
}

#[test]
fn stages_die_with_a_killed_supervisor() {
    let mut sup = Sup::new(&five_normal());
    sup.up_ok();
    let pids: Vec<i64> = STAGES.iter().map(|n| pid_of(&sup.status(), n)).collect();
    let daemon = sup.daemon.unwrap();
    kill(Pid::from_raw(daemon), Signal::SIGKILL).unwrap();
    let t0 = Instant::now();
    while pids.iter().any(|p| alive(*p)) {
        assert!(t0.elapsed() < Duration::from_secs(5), "orphaned stages: {pids:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
    // The next `up` cleans the stale socket and pid file and starts afresh.
    sup.up_ok();
    assert_ne!(sup.daemon, Some(daemon));
    assert!(all_running(&sup.status()));
}
