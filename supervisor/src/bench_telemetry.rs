//! `showguard sim fleet` (the MAVLink fleet emulator's command line) and `showguard bench
//! telemetry`: detection latency per detector and the load run, against the real telemetry
//! stage process with `pipeline.source = "mavlink"`.
//!
//! **Latency.** One run per detector: the emulator (in this process) flies `--drones`
//! drones with `--fallen` clustered failures, each reported on the wire in the way that
//! exercises that detector (`mode`/`disarm`/`status` by the HEARTBEAT, `freefall` by
//! motor-stop drops reported as nothing, `deviation` by silent LAND/RTL, `silence` by drones
//! that stop sending). The latency of a drone is from its failure onset (the instant of the
//! simulated failure, CLOCK_MONOTONIC) to the publication stamp of the first incident that
//! names it; it includes the wait for the drone's next 10 Hz message. Only drones whose
//! reason is the run's detector count; the others are reported (`other`, `missed`).
//!
//! **Load.** `--load-drones` drones (default 1,000, 10 Hz × HEARTBEAT, GLOBAL_POSITION_INT,
//! LOCAL_POSITION_NED = 30k msg/s, plus SYS_STATUS at 1 Hz) for `--load-s` seconds, spread
//! over links of 250 system ids. Sent (emulator), received (the stage's receiver threads,
//! `rx_datagrams`), handled (`datagrams` through the intake), the stage's own losses
//! (`queue_full` + received − handled) and the kernel's (`/proc/net/snmp` Udp RcvbufErrors
//! and InErrors over the run: machine-wide, so other UDP traffic counts too), and the CPU
//! share of the stage process (utime + stime over wall time, % of one core).
//!
//! Run it pinned like the other benchmarks: `taskset -c 0,1 showguard bench telemetry`
//! (the stage process is started under `taskset -c 0,1` too when `taskset` exists).
//!
//! JSON keys (stable): `{"latency": [{"detector", "signal", "failed", "detected", "other",
//! "missed", "p50_ms", "p99_ms", "max_ms"}], "load": {"drones", "seconds", "sent",
//! "received", "handled", "stage_lost", "queue_full", "kernel_rcvbuf_errors",
//! "kernel_in_errors", "rcvbuf_bytes", "stage_cpu_pct", "emulator_cpu_pct", "late_steps",
//! "accepted", "rejected"}, "load_avg": [1m, 5m, 15m]}`.

use anyhow::{Context, Result, bail};
use serde::Serialize;
use showguard_shared::config::Config;
use showguard_shared::ipc::{Bus, IncidentHeader, WindowSample, reason, topic};
use showguard_shared::notify::{Message, StageStats};
use showguard_shared::showfile::pipeline_show;
use showguard_sim::scenario::ModeWeights;
use showguard_telemetry::emulator::{self, EmulatorReport, Onset, Signal};
use showguard_telemetry::mavlink_stage::resolve_origin;
use std::collections::HashMap;
use std::io::BufRead;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The emulator's parameters.
pub type FleetParams = emulator::EmulatorParams;

/// `bench telemetry` arguments.
#[derive(clap::Args, Debug)]
pub struct TelemetryArgs {
    /// Visible drones of the latency runs.
    #[arg(long, default_value_t = 200)]
    pub drones: usize,
    /// Failing drones per latency run.
    #[arg(long, default_value_t = 40)]
    pub fallen: usize,
    /// Visible drones of the load run (0 skips it).
    #[arg(long, default_value_t = 1000)]
    pub load_drones: usize,
    /// Seconds of the load run.
    #[arg(long, default_value_t = 60.0)]
    pub load_s: f64,
    /// Only these detectors (comma-separated; default all).
    #[arg(long, value_delimiter = ',')]
    pub detectors: Vec<String>,
    /// Output format.
    #[arg(long, value_enum, default_value_t)]
    pub format: showguard_supervisor::output::Format,
}

/// The failure-response mix of `--modes`.
pub fn mode_weights(s: &str) -> Result<ModeWeights> {
    let z = ModeWeights {
        drop: 0.0,
        land: 0.0,
        land_no_gps: 0.0,
        rtl: 0.0,
    };
    Ok(match s {
        "mix" => ModeWeights::default(),
        "drop" => ModeWeights { drop: 1.0, ..z },
        "land" => ModeWeights {
            land: 0.5,
            land_no_gps: 0.5,
            ..z
        },
        "rtl" => ModeWeights { rtl: 1.0, ..z },
        "nodrop" => ModeWeights {
            drop: 0.0,
            ..ModeWeights::default()
        },
        _ => bail!("--modes {s}: expected mix, drop, land, rtl or nodrop"),
    })
}

/// `showguard sim fleet`: runs the emulator with the config's show and mapping.
pub fn sim_fleet(cfg: &Config, p: &FleetParams, drones: Option<usize>) -> Result<EmulatorReport> {
    let mut cfg = cfg.clone();
    if let Some(d) = drones {
        cfg.pipeline.drones = d;
    }
    let show = Arc::new(pipeline_show(&cfg)?);
    let origin = resolve_origin(&cfg, &show);
    let mut p = p.clone();
    if p.targets.is_empty() {
        p.targets = cfg.telemetry.listen_addrs().map_err(anyhow::Error::msg)?;
    }
    let stop = AtomicBool::new(false);
    Ok(emulator::run(
        &cfg,
        show,
        origin,
        &p,
        &stop,
        |o: &emulator::Onset| {
            tracing::info!(drone = o.drone, mode = o.mode, t = o.t_show, "failure onset");
        },
    )?)
}

/// The readable summary of an emulator run.
pub fn fleet_table(r: &EmulatorReport) -> String {
    let k = r.sent_by_kind;
    format!(
        "drones {}  steps {} (late {})  datagrams sent {} (heartbeat {}, global {}, local {}, sys_status {}, statustext {}, wind {})  send errors {}  failures {}\n",
        r.drones,
        r.steps,
        r.late_steps,
        r.sent,
        k[0],
        k[1],
        k[2],
        k[3],
        k[4],
        k[5],
        r.send_errors,
        r.onsets.len()
    )
}

/// One detector's latency row.
#[derive(Debug, Clone, Serialize)]
pub struct LatencyRow {
    /// Detector name (= the incident reason).
    pub detector: String,
    /// The emulator's signal for the run.
    pub signal: Signal,
    /// Drones that failed in the run.
    pub failed: usize,
    /// Detected by this detector.
    pub detected: usize,
    /// Detected first by another detector.
    pub other: usize,
    /// Never in an incident.
    pub missed: usize,
    /// Median onset → incident, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Slowest, ms.
    pub max_ms: f64,
}

/// The load run.
#[derive(Debug, Clone, Serialize)]
pub struct LoadRow {
    /// Drones emulated (visible + spares).
    pub drones: usize,
    /// Seconds.
    pub seconds: f64,
    /// Datagrams sent by the emulator.
    pub sent: u64,
    /// Read from the sockets by the stage.
    pub received: u64,
    /// Handled by the intake.
    pub handled: u64,
    /// Received but not handled (queue overflow included).
    pub stage_lost: u64,
    /// Dropped by the stage's full channel.
    pub queue_full: u64,
    /// Kernel: UDP datagrams dropped for a full socket buffer (machine-wide delta).
    pub kernel_rcvbuf_errors: u64,
    /// Kernel: UDP InErrors (machine-wide delta).
    pub kernel_in_errors: u64,
    /// Socket receive buffer per link, bytes (as reported by SO_RCVBUF).
    pub rcvbuf_bytes: u64,
    /// Stage process CPU, % of one core.
    pub stage_cpu_pct: f64,
    /// This process (emulator) CPU, % of one core.
    pub emulator_cpu_pct: f64,
    /// Emulator steps that started more than a period late.
    pub late_steps: u64,
    /// Frames accepted by the intake.
    pub accepted: u64,
    /// Frames or datagrams rejected (any hostile kind).
    pub rejected: u64,
}

/// The report.
#[derive(Debug, Clone, Serialize)]
pub struct TelemetryReport {
    /// Per detector.
    pub latency: Vec<LatencyRow>,
    /// The load run, if run.
    pub load: Option<LoadRow>,
    /// `/proc/loadavg` at the end (1, 5, 15 min): how busy the machine was.
    pub load_avg: [f64; 3],
}

impl TelemetryReport {
    /// A readable table.
    pub fn table(&self) -> String {
        let mut s =
            String::from("detector   signal   failed detected  other missed    p50 ms    p99 ms    max ms\n");
        for r in &self.latency {
            s.push_str(&format!(
                "{:<10} {:<8} {:>6} {:>8} {:>6} {:>6} {:>9.0} {:>9.0} {:>9.0}\n",
                r.detector,
                format!("{:?}", r.signal).to_lowercase(),
                r.failed,
                r.detected,
                r.other,
                r.missed,
                r.p50_ms,
                r.p99_ms,
                r.max_ms
            ));
        }
        if let Some(l) = &self.load {
            s.push_str(&format!(
                "\nload: {} drones × 10 Hz for {:.0} s: sent {}  received {}  handled {}  stage lost {} (queue full {})\n\
                 kernel drops (machine-wide): RcvbufErrors {}  InErrors {}  (SO_RCVBUF {} B)\n\
                 CPU: stage {:.1} % of a core, emulator {:.1} %; emulator late steps {}; accepted {} rejected {}\n",
                l.drones,
                l.seconds,
                l.sent,
                l.received,
                l.handled,
                l.stage_lost,
                l.queue_full,
                l.kernel_rcvbuf_errors,
                l.kernel_in_errors,
                l.rcvbuf_bytes,
                l.stage_cpu_pct,
                l.emulator_cpu_pct,
                l.late_steps,
                l.accepted,
                l.rejected
            ));
        }
        s.push_str(&format!(
            "load average {:.2} {:.2} {:.2}\n",
            self.load_avg[0], self.load_avg[1], self.load_avg[2]
        ));
        s
    }
}

/// A stage process with its heartbeat reader.
struct StageProc {
    child: Child,
    stats: Arc<Mutex<Option<StageStats>>>,
    ready: std::sync::mpsc::Receiver<()>,
    dir: std::path::PathBuf,
}

impl Drop for StageProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn spawn_stage(exe: &Path, toml: &str, ns: &str) -> Result<StageProc> {
    let dir = std::env::temp_dir().join(format!("showguard-benchtel-{ns}"));
    std::fs::create_dir_all(&dir)?;
    let cfg = dir.join("cfg.toml");
    std::fs::write(&cfg, toml)?;
    let (rd, wr) = nix::unistd::pipe().context("notification pipe")?;
    let taskset = Path::new("/usr/bin/taskset").exists();
    let mut cmd = if taskset {
        let mut c = Command::new("/usr/bin/taskset");
        c.args(["-c", "0,1"]).arg(exe);
        c
    } else {
        Command::new(exe)
    };
    let log = std::fs::File::create(dir.join("telemetry.log"))?;
    let child = cmd
        .arg("--config")
        .arg(&cfg)
        .args(["stage", "telemetry"])
        .env("SHOWGUARD_NAMESPACE", ns)
        .env("SHOWGUARD_RUNTIME_DIR", &dir)
        .env(
            showguard_shared::notify::NOTIFY_FD_ENV,
            wr.as_raw_fd().to_string(),
        )
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .context("spawning the telemetry stage")?;
    drop(wr);
    let stats = Arc::new(Mutex::new(None));
    let (tx, ready) = std::sync::mpsc::sync_channel(1);
    let st = stats.clone();
    std::thread::spawn(move || {
        let r = std::io::BufReader::new(std::fs::File::from(rd));
        for line in r.lines() {
            let Ok(line) = line else { break };
            match Message::parse(&line) {
                Ok(Message::Ready) => {
                    let _ = tx.try_send(());
                }
                Ok(Message::Heartbeat(s)) => {
                    if let Ok(mut g) = st.lock() {
                        *g = Some(s);
                    }
                }
                Err(_) => {}
            }
        }
    });
    Ok(StageProc {
        child,
        stats,
        ready,
        dir,
    })
}

fn wait_ready(s: &StageProc) -> Result<()> {
    s.ready
        .recv_timeout(Duration::from_secs(60))
        .context("the telemetry stage did not become ready within 60 s")
}

fn stage_toml(drones: usize, ports: &[u16]) -> String {
    let listen: Vec<String> = ports.iter().map(|p| format!("\"udp:127.0.0.1:{p}\"")).collect();
    format!(
        "[pipeline]\nsource = \"mavlink\"\ndrones = {drones}\n[telemetry]\nlisten = [{}]\nrecv_buffer_bytes = {}\n",
        listen.join(", "),
        8 << 20
    )
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn cpu_ticks(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the parenthesised command: state is field 3, utime 14, stime 15.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

fn snmp_udp() -> HashMap<String, u64> {
    let text = std::fs::read_to_string("/proc/net/snmp").unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| l.starts_with("Udp:")).collect();
    let mut out = HashMap::new();
    if let [names, values, ..] = lines.as_slice() {
        for (n, v) in names.split_whitespace().zip(values.split_whitespace()).skip(1) {
            out.insert(n.to_string(), v.parse().unwrap_or(0));
        }
    }
    out
}

fn load_avg() -> [f64; 3] {
    let s = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let v: Vec<f64> = s
        .split_whitespace()
        .take(3)
        .filter_map(|x| x.parse().ok())
        .collect();
    [0, 1, 2].map(|i| v.get(i).copied().unwrap_or(f64::NAN))
}

fn latency_run(exe: &Path, cfg: &Config, a: &TelemetryArgs, detector: &str) -> Result<LatencyRow> {
    let (signal, modes) = match detector {
        "mode" => (Signal::Mode, "mix"),
        "disarm" => (Signal::Disarm, "mix"),
        "status" => (Signal::Status, "mix"),
        "freefall" => (Signal::Silent, "drop"),
        "deviation" => (Signal::Silent, "nodrop"),
        "silence" => (Signal::Mute, "mix"),
        _ => bail!("unknown detector {detector}"),
    };
    let per = cfg.telemetry.sysids_per_link.max(1) as usize;
    let mut ecfg = cfg.clone();
    ecfg.pipeline.drones = a.drones;
    let show = Arc::new(pipeline_show(&ecfg)?);
    let links = show.drones().len().div_ceil(per);
    let ports = showguard_supervisor::demo::free_udp_ports(links)?;
    let ns = format!("sg-benchtel-{}-{detector}", std::process::id());
    let toml = stage_toml(a.drones, &ports);
    ecfg = Config::from_toml(&toml, "bench")?;
    let bus = Bus::with_namespace("bench-telemetry", &ns)?;
    let incidents = bus.subscriber::<IncidentHeader, WindowSample>(topic::INCIDENT)?;
    let stage = spawn_stage(exe, &toml, &ns)?;
    wait_ready(&stage)?;
    let origin = resolve_origin(&ecfg, &show);
    let params = FleetParams {
        fallen: a.fallen,
        seed: 7,
        speed: 1.0,
        duration_s: Some(15.0),
        lead_in_s: 3.0,
        targets: ports
            .iter()
            .map(|p| std::net::SocketAddr::from(([127, 0, 0, 1], *p)))
            .collect(),
        signal,
        modes: mode_weights(modes)?,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let (ecfg2, show2, stop2) = (ecfg.clone(), show.clone(), stop.clone());
    let em =
        std::thread::spawn(move || emulator::run(&ecfg2, show2, origin, &params, &stop2, |_: &Onset| {}));
    let mut first: HashMap<u32, (u64, u8)> = HashMap::new();
    let collect = |first: &mut HashMap<u32, (u64, u8)>| -> Result<()> {
        for (h, _) in incidents.take_all()? {
            for i in 0..(h.n_fallen as usize).min(h.fallen.len()) {
                first.entry(h.fallen[i]).or_insert((h.stamp_ns, h.reasons[i]));
            }
        }
        Ok(())
    };
    while !em.is_finished() {
        incidents.wait(Duration::from_millis(100))?;
        collect(&mut first)?;
    }
    let report = em
        .join()
        .map_err(|_| anyhow::anyhow!("the emulator thread panicked"))??;
    // Let the silence detector and the last incidents through.
    let end = Instant::now() + Duration::from_millis(2500);
    while Instant::now() < end {
        incidents.wait(Duration::from_millis(100))?;
        collect(&mut first)?;
    }
    drop(stage);
    let want = match detector {
        "mode" => reason::MODE,
        "disarm" => reason::DISARM,
        "status" => reason::STATUS,
        "freefall" => reason::FREEFALL,
        "deviation" => reason::DEVIATION,
        _ => reason::SILENCE,
    };
    let mut lat = Vec::new();
    let (mut other, mut missed) = (0, 0);
    let onsets: &[Onset] = &report.onsets;
    for o in onsets {
        match first.get(&o.drone) {
            Some(&(stamp, r)) if r == want => lat.push(stamp.saturating_sub(o.onset_ns) as f64 / 1e6),
            Some(_) => other += 1,
            None => missed += 1,
        }
    }
    lat.sort_by(f64::total_cmp);
    Ok(LatencyRow {
        detector: detector.to_string(),
        signal,
        failed: onsets.len(),
        detected: lat.len(),
        other,
        missed,
        p50_ms: percentile(&lat, 0.5),
        p99_ms: percentile(&lat, 0.99),
        max_ms: lat.last().copied().unwrap_or(f64::NAN),
    })
}

fn load_run(exe: &Path, cfg: &Config, a: &TelemetryArgs) -> Result<LoadRow> {
    let per = cfg.telemetry.sysids_per_link.max(1) as usize;
    let mut ecfg = cfg.clone();
    ecfg.pipeline.drones = a.load_drones;
    let show = Arc::new(pipeline_show(&ecfg)?);
    let links = show.drones().len().div_ceil(per);
    let ports = showguard_supervisor::demo::free_udp_ports(links)?;
    let ns = format!("sg-benchtel-{}-load", std::process::id());
    let toml = stage_toml(a.load_drones, &ports);
    ecfg = Config::from_toml(&toml, "bench")?;
    let stage = spawn_stage(exe, &toml, &ns)?;
    wait_ready(&stage)?;
    let pid = stage.child.id();
    let origin = resolve_origin(&ecfg, &show);
    let params = FleetParams {
        fallen: 10,
        seed: 3,
        speed: 1.0,
        duration_s: Some(a.load_s),
        lead_in_s: a.load_s / 2.0,
        targets: ports
            .iter()
            .map(|p| std::net::SocketAddr::from(([127, 0, 0, 1], *p)))
            .collect(),
        signal: Signal::Auto,
        modes: ModeWeights::default(),
    };
    let snmp0 = snmp_udp();
    let cpu0 = cpu_ticks(pid).unwrap_or(0);
    let me0 = cpu_ticks(std::process::id()).unwrap_or(0);
    let t0 = Instant::now();
    let stop = AtomicBool::new(false);
    let report = emulator::run(&ecfg, show, origin, &params, &stop, |_: &Onset| {})?;
    let wall = t0.elapsed().as_secs_f64();
    let cpu1 = cpu_ticks(pid).unwrap_or(0);
    let me1 = cpu_ticks(std::process::id()).unwrap_or(0);
    // Let the stage drain and beat.
    std::thread::sleep(Duration::from_millis(1500));
    let snmp1 = snmp_udp();
    let stats = stage
        .stats
        .lock()
        .map_err(|_| anyhow::anyhow!("stats lock"))?
        .clone()
        .unwrap_or_default();
    drop(stage);
    let c = |k: &str| stats.counters.get(k).copied().unwrap_or(0);
    let d = |k: &str| {
        snmp1
            .get(k)
            .copied()
            .unwrap_or(0)
            .saturating_sub(snmp0.get(k).copied().unwrap_or(0))
    };
    let tck = 100.0; // USER_HZ on Linux
    let rejected: u64 = [
        "garbage",
        "mavlink1",
        "truncated",
        "bad_flags",
        "unknown_msg",
        "bad_crc",
        "unknown_system",
        "unsigned",
        "bad_signature",
        "replay",
        "duplicate",
        "reordered",
        "bad_payload",
        "bad_position",
        "stale",
    ]
    .iter()
    .map(|k| c(k))
    .sum();
    Ok(LoadRow {
        drones: report.drones,
        seconds: wall,
        sent: report.sent,
        received: c("rx_datagrams"),
        handled: c("datagrams"),
        stage_lost: c("rx_datagrams").saturating_sub(c("datagrams")) + c("queue_full"),
        queue_full: c("queue_full"),
        kernel_rcvbuf_errors: d("RcvbufErrors"),
        kernel_in_errors: d("InErrors"),
        rcvbuf_bytes: c("rcvbuf_bytes"),
        stage_cpu_pct: (cpu1.saturating_sub(cpu0)) as f64 / tck / wall * 100.0,
        emulator_cpu_pct: (me1.saturating_sub(me0)) as f64 / tck / wall * 100.0,
        late_steps: report.late_steps,
        accepted: c("accepted"),
        rejected,
    })
}

/// Runs the benchmark.
pub fn run(exe: &Path, cfg: &Config, a: &TelemetryArgs) -> Result<TelemetryReport> {
    let all = ["mode", "disarm", "status", "freefall", "deviation", "silence"];
    let which: Vec<&str> = if a.detectors.is_empty() {
        all.to_vec()
    } else {
        a.detectors.iter().map(String::as_str).collect()
    };
    let mut latency = Vec::new();
    for d in which {
        eprintln!("bench telemetry: {d} …");
        latency.push(latency_run(exe, cfg, a, d)?);
    }
    let load = if a.load_drones > 0 {
        eprintln!(
            "bench telemetry: load, {} drones for {} s …",
            a.load_drones, a.load_s
        );
        Some(load_run(exe, cfg, a)?)
    } else {
        None
    };
    Ok(TelemetryReport {
        latency,
        load,
        load_avg: load_avg(),
    })
}
