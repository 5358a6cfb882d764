//! `showguard demo`: the whole system on one command.
//!
//! On the embedded default show (or `--show FILE`) the demo writes a configuration for one
//! clustered incident, starts the real supervisor (`showguard up`, which starts the five
//! stage processes), and feeds the telemetry stage with the MAVLink fleet emulator over
//! loopback UDP (`--source mavlink`, the default) or lets the telemetry stage fly the
//! simulated fleet itself (`--source sim`). The demo listens on the bus like any other
//! participant ([`observe`]): the fleet snapshots, incidents, rollouts, occupancy, plans
//! and recovery plans, each with its receipt time. With MAVLink the emulated drones fly
//! the plans they are sent (commanding real drones is not part of the telemetry stage, so
//! the emulator stands in for the drones' own command link) and the simulator's ground
//! truth (secondary hits, cascades) comes from the emulator; with `--source sim` from the
//! telemetry stage's `sim_*` status counters. The same incident is then flown without
//! ShowGuard (do-nothing) in process, and [`report`] writes `summary.json`, the PNGs and
//! a self-contained `report.html`.

pub mod observe;
pub mod report;

use crate::control::{Client, Request};
use crate::daemon::RuntimeDir;
use anyhow::{Context, Result, bail};
use observe::{Observer, Record};
use showguard_shared::Trajectory;
use showguard_shared::config::Config;
use showguard_shared::ipc::NAMESPACE_ENV;
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showfile::pipeline_show;
use showguard_sim::fleet::{FailureCause, Fleet, StepEvents};
use showguard_telemetry::emulator::{self, EmulatorParams, FleetHooks, Onset, Signal};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Where the fleet comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// The MAVLink fleet emulator in this process, over loopback UDP.
    Mavlink,
    /// The telemetry stage flies the simulated fleet in memory.
    Sim,
}

/// Options of `showguard demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Visible drones of the built-in show (spares are added).
    #[arg(long, default_value_t = 500)]
    pub drones: usize,
    /// Drones failing in the incident (clustered, mixed modes).
    #[arg(long, default_value_t = 40)]
    pub fallen: usize,
    /// Seed of the incident.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Show file (`.skyc` or `.sgshow`) instead of the built-in show.
    #[arg(long)]
    pub show: Option<PathBuf>,
    /// Output directory (report.html, summary.json, PNGs, logs).
    #[arg(long, default_value = "showguard-demo")]
    pub out: PathBuf,
    /// Fleet source.
    #[arg(long, value_enum, default_value_t = Source::Mavlink)]
    pub source: Source,
    /// Longest flight, s (the demo stops earlier once the show is recovered).
    #[arg(long, default_value_t = 80.0)]
    pub max_flight_s: f64,
}

/// The simulator's ground truth of a flight.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Truth {
    /// Contacts of a failed drone with an active one.
    pub secondary_hits: u64,
    /// Active drones knocked out by them.
    pub cascades: u64,
    /// Contacts between two active drones.
    pub active_conflicts: u64,
    /// Failures of the scenario, in onset order (MAVLink source only).
    #[serde(skip)]
    pub onsets: Vec<Onset>,
    /// Show time of each secondary hit, s (MAVLink source and do-nothing only).
    #[serde(skip)]
    pub hit_times: Vec<f64>,
    /// Each secondary hit: (show time s, failed drone, drone hit).
    #[serde(skip)]
    pub hits: Vec<(f64, u32, u32)>,
}

impl Truth {
    fn count(&mut self, ev: &StepEvents) {
        self.secondary_hits += ev.secondary_hits.len() as u64;
        self.hit_times.extend(ev.secondary_hits.iter().map(|c| c.t));
        self.hits
            .extend(ev.secondary_hits.iter().map(|c| (c.t, c.a.0, c.b.0)));
        self.active_conflicts += ev.active_conflicts.len() as u64;
        self.cascades += ev
            .failed
            .iter()
            .filter(|(_, c)| *c == FailureCause::Cascade)
            .count() as u64;
    }
}

/// The emulated drones: they fly the plans the base station sends and report the truth.
struct DemoHooks {
    plans: crossbeam::channel::Receiver<(DroneId, Trajectory)>,
    truth: Arc<Mutex<Truth>>,
}

impl FleetHooks for DemoHooks {
    fn on_onset(&mut self, onset: &Onset) {
        if let Ok(mut t) = self.truth.lock() {
            t.onsets.push(*onset);
        }
    }
    fn before_step(&mut self, fleet: &mut Fleet) {
        for (d, t) in self.plans.try_iter() {
            fleet.set_plan(d, t);
        }
    }
    fn after_step(&mut self, _fleet: &Fleet, ev: &StepEvents) {
        if let Ok(mut t) = self.truth.lock() {
            t.count(ev);
        }
    }
}

/// A runtime directory removed on drop, with the supervisor stopped first.
struct Pipeline {
    exe: PathBuf,
    rt: RuntimeDir,
    up: bool,
}

impl Pipeline {
    fn down(&mut self) {
        if std::mem::take(&mut self.up) {
            let _ = Command::new(&self.exe)
                .arg("--runtime-dir")
                .arg(self.rt.path())
                .arg("down")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status();
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        self.down();
        let _ = std::fs::remove_dir_all(self.rt.path());
    }
}

/// `n` free UDP ports on 127.0.0.1 (bound together, so distinct, then released): the
/// listen ports of a telemetry stage fed by the emulator (the demo, `bench telemetry`).
pub fn free_udp_ports(n: usize) -> Result<Vec<u16>> {
    let socks: Vec<std::net::UdpSocket> = (0..n)
        .map(|_| std::net::UdpSocket::bind("127.0.0.1:0"))
        .collect::<std::io::Result<_>>()
        .context("finding free UDP ports on 127.0.0.1")?;
    Ok(socks
        .iter()
        .filter_map(|s| s.local_addr().ok())
        .map(|a| a.port())
        .collect())
}

/// The configuration of the demo's pipeline.
fn demo_config(base: &Config, a: &DemoArgs) -> Result<Config> {
    let mut cfg = base.clone();
    let p = &mut cfg.pipeline;
    p.drones = a.drones;
    p.fallen = a.fallen;
    p.scenario_seed = a.seed;
    p.clustered = true;
    p.repeat = false;
    p.lead_in_s = 4.0;
    p.speed = 1.0;
    if let Some(s) = &a.show {
        p.show = Some(std::path::absolute(s).unwrap_or_else(|_| s.clone()));
    }
    p.source = match a.source {
        Source::Mavlink => "mavlink".into(),
        Source::Sim => "sim".into(),
    };
    Ok(cfg)
}

/// Everything measured by one demo run, before it is turned into the report.
pub struct Run {
    /// The configuration the stages ran with.
    pub cfg: Config,
    /// The show.
    pub show: Arc<Show>,
    /// What the bus carried.
    pub record: Record,
    /// ShowGuard's flight.
    pub truth: Truth,
    /// The same incident without ShowGuard.
    pub do_nothing: Truth,
    /// The stages at the end (name, state, restarts).
    pub stages: Vec<(String, String, u64)>,
    /// The flight ended because the show was recovered (not the time limit).
    pub complete: bool,
    /// Why the flight ended.
    pub stop_reason: String,
    /// Seconds flown.
    pub flight_s: f64,
    /// Seconds for the whole demo.
    pub wall_s: f64,
}

/// Runs the demo and writes its report into `a.out`; returns the summary.
pub fn run(exe: &Path, base: &Config, a: &DemoArgs) -> Result<report::Summary> {
    let started = Instant::now();
    if a.fallen == 0 {
        bail!("--fallen must be at least 1");
    }
    let mut cfg = demo_config(base, a)?;
    let show = Arc::new(pipeline_show(&cfg).context("loading the demo's show")?);
    if a.fallen > show.drones().len() {
        bail!(
            "--fallen {}: the show has only {} drones",
            a.fallen,
            show.drones().len()
        );
    }
    let links = show
        .drones()
        .len()
        .div_ceil(cfg.telemetry.sysids_per_link.max(1) as usize);
    let ports = free_udp_ports(links)?;
    if a.source == Source::Mavlink {
        cfg.telemetry.listen = ports.iter().map(|p| format!("udp:127.0.0.1:{p}")).collect();
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let out = std::path::absolute(&a.out).unwrap_or_else(|_| a.out.clone());
    let ns = format!("sg-demo-{}", std::process::id());
    let rt = RuntimeDir::at(std::env::temp_dir().join(&ns));
    let _ = std::fs::remove_dir_all(rt.path());
    rt.create()?;
    let cfg_path = rt.path().join("showguard.toml");
    std::fs::write(&cfg_path, cfg.to_toml()).context("writing the demo's config")?;
    std::fs::write(out.join("config.toml"), cfg.to_toml()).context("writing config.toml")?;

    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed:>3}] {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    bar.enable_steady_tick(Duration::from_millis(120));
    bar.set_message("starting the supervisor and the five stages …");
    let mut observer = Observer::new(&ns)?;
    let mut pipeline = Pipeline {
        exe: exe.to_path_buf(),
        rt: rt.clone(),
        up: true,
    };
    let up = Command::new(exe)
        .arg("--config")
        .arg(&cfg_path)
        .arg("--runtime-dir")
        .arg(rt.path())
        .arg("up")
        .env(NAMESPACE_ENV, &ns)
        .stdin(Stdio::null())
        .output()
        .context("starting `showguard up`")?;
    if !up.status.success() {
        let logs = stage_logs(&rt);
        bail!(
            "the supervisor did not start every stage:\n{}{}\n{logs}",
            String::from_utf8_lossy(&up.stdout),
            String::from_utf8_lossy(&up.stderr)
        );
    }

    let truth = Arc::new(Mutex::new(Truth::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let (plan_tx, plan_rx) = crossbeam::channel::unbounded();
    let params = EmulatorParams {
        fallen: a.fallen,
        seed: a.seed,
        speed: 1.0,
        duration_s: None,
        lead_in_s: cfg.pipeline.lead_in_s,
        targets: ports
            .iter()
            .map(|&p| std::net::SocketAddr::from(([127, 0, 0, 1], p)))
            .collect(),
        signal: Signal::Auto,
        modes: Default::default(),
    };
    let emulator = (a.source == Source::Mavlink).then(|| {
        let (cfg, show, params, stop) = (cfg.clone(), show.clone(), params.clone(), stop.clone());
        let origin = showguard_telemetry::mavlink_stage::resolve_origin(&cfg, &show);
        let hooks = DemoHooks {
            plans: plan_rx,
            truth: truth.clone(),
        };
        std::thread::spawn(move || emulator::run(&cfg, show, origin, &params, &stop, hooks))
    });

    let mut record = Record::default();
    let flight = Instant::now();
    let mut quiet = Instant::now();
    let mut complete = false;
    let mut stop_reason = String::new();
    while flight.elapsed().as_secs_f64() < a.max_flight_s {
        let seen = record.incidents.len();
        let new = observer.poll(&mut record)?;
        let fresh = !new.is_empty() || record.incidents.len() != seen;
        for (d, t, _) in new {
            let _ = plan_tx.send((d, t));
        }
        if fresh {
            quiet = Instant::now();
        }
        bar.set_message(progress_line(&record));
        let step = record.last_frame().map_or(0, |f| f.step);
        let recovered = record
            .recovery_end_step(&show)
            .is_some_and(|end| step >= end + 10);
        if record.all_answered() && recovered && quiet.elapsed() > Duration::from_secs(2) {
            complete = true;
            break;
        }
        stop_reason = if record.incidents.is_empty() {
            "time limit: no incident was detected".into()
        } else {
            let mut why = Vec::new();
            if record.unanswered() > 0 {
                why.push(format!(
                    "{} incidents without a plan and a recovery plan",
                    record.unanswered()
                ));
            }
            if !recovered {
                why.push("the recovery drones had not all joined their slots".into());
            }
            format!("time limit: {}", why.join(", "))
        };
        if emulator.as_ref().is_some_and(|h| h.is_finished()) {
            stop_reason = stop_reason.replacen("time limit", "the emulated show ended", 1);
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let flight_s = flight.elapsed().as_secs_f64();
    if !complete {
        tracing::warn!("demo flight ended early: {stop_reason}");
    }
    if complete {
        stop_reason = format!(
            "recovered: every incident answered, the recovery drones in their slots ({} failed drones still descending or flying home)",
            record.airborne_failed()
        );
    }
    stop.store(true, Ordering::Relaxed);
    let _ = observer.poll(&mut record)?;
    observer.finish(&mut record);
    let stages = stage_rows(&rt);
    let truth = match emulator {
        Some(h) => {
            let report = h
                .join()
                .map_err(|_| anyhow::anyhow!("the fleet emulator panicked"))?
                .context("the MAVLink fleet emulator")?;
            tracing::info!(sent = report.sent, late = report.late_steps, "emulator finished");
            truth.lock().map(|t| t.clone()).unwrap_or_default()
        }
        None => sim_truth(&rt)?,
    };
    bar.set_message("stopping the pipeline …");
    pipeline.down();
    copy_logs(&rt, &out.join("logs"));
    drop(pipeline);

    bar.set_message("flying the same incident without ShowGuard (do-nothing) …");
    let mut fleet = match a.source {
        Source::Mavlink => emulator::scenario_fleet(&cfg, show.clone(), &params)?.1,
        Source::Sim => {
            showguard_telemetry::stage::episode_fleet(&show, &cfg, a.seed).map_err(anyhow::Error::msg)?
        }
    };
    // Over the same show steps as ShowGuard's flight, so that both are counted alike.
    let flown = match (record.frames.first(), record.frames.last()) {
        (Some(a), Some(b)) => b.step.saturating_sub(fleet.step_index().min(a.step)),
        _ => 0,
    };
    let last = fleet.step_index() + flown;
    let mut do_nothing = Truth::default();
    while fleet.step_index() < last && (fleet.step_index() as usize) + 1 < show.n_steps() {
        let ev = fleet.advance();
        do_nothing.count(&ev);
    }
    bar.set_message("writing the report …");
    let run = Run {
        cfg,
        show,
        record,
        truth,
        do_nothing,
        stages,
        complete,
        stop_reason,
        flight_s,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let summary = report::write(&run, &out, a)?;
    bar.finish_and_clear();
    Ok(summary)
}

fn progress_line(rec: &Record) -> String {
    let Some(f) = rec.last_frame() else {
        return "waiting for the first fleet snapshot …".into();
    };
    let failed = f.count(showguard_shared::ipc::status::FAILED);
    let down = f.count(showguard_shared::ipc::status::DOWN);
    let planned = f.count(showguard_shared::ipc::status::PLANNED);
    let phase = if rec.incidents.is_empty() {
        "flying the show"
    } else if rec.recoveries.is_empty() {
        "incident: evacuating"
    } else {
        "recovering the picture"
    };
    format!(
        "{phase} · step {} · failed in the air {failed}, down {down} · incidents {}, plans {}, recoveries {} · planned drones {planned}",
        f.step,
        rec.incidents.len(),
        rec.plans.len(),
        rec.recoveries.len()
    )
}

fn stage_logs(rt: &RuntimeDir) -> String {
    let mut s = String::new();
    for name in ["telemetry", "predictor", "fusion", "planner", "recovery"] {
        if let Ok(t) = std::fs::read_to_string(rt.stage_log(name)) {
            let tail: Vec<&str> = t.lines().rev().take(5).collect();
            s.push_str(&format!("--- {name} log (last lines) ---\n"));
            for l in tail.into_iter().rev() {
                s.push_str(l);
                s.push('\n');
            }
        }
    }
    s
}

fn stage_rows(rt: &RuntimeDir) -> Vec<(String, String, u64)> {
    Client::connect(rt)
        .ok()
        .and_then(|mut c| c.request(&Request::Status, None).ok())
        .and_then(|r| r.status)
        .map(|s| {
            s.stages
                .iter()
                .map(|st| (st.name.clone(), st.state.as_str().to_string(), st.restarts))
                .collect()
        })
        .unwrap_or_default()
}

/// The ground truth the simulated fleet of the telemetry stage reports.
fn sim_truth(rt: &RuntimeDir) -> Result<Truth> {
    let status = Client::connect(rt)
        .context("connecting to the supervisor")?
        .request(&Request::Status, None)
        .context("asking the supervisor for the status")?
        .status
        .context("the supervisor sent no status")?;
    let tel = status
        .stage("telemetry")
        .context("no telemetry stage in the status")?;
    let get = |k: &str| tel.counters.get(k).copied().unwrap_or(0);
    Ok(Truth {
        secondary_hits: get("sim_secondary_hits"),
        cascades: get("sim_cascades"),
        active_conflicts: get("sim_active_conflicts"),
        onsets: Vec::new(),
        hit_times: Vec::new(),
        hits: Vec::new(),
    })
}

fn copy_logs(rt: &RuntimeDir, to: &Path) {
    let _ = std::fs::create_dir_all(to);
    if let Ok(dir) = std::fs::read_dir(rt.logs_dir()) {
        for e in dir.flatten() {
            let _ = std::fs::copy(e.path(), to.join(e.file_name()));
        }
    }
    let _ = std::fs::copy(rt.supervisor_log(), to.join("supervisor.log"));
}
