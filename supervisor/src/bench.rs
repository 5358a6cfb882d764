//! `showguard bench ipc`: the hop round trip of a sample between two processes, iceoryx2
//! against a Unix-domain socket carrying bincode, for payloads from 1 KiB to 4 MiB.
//!
//! One hop is a sample of `size` bytes from process A to process B plus an 8-byte
//! acknowledgement back; A measures the round trip. Both transports produce a fresh payload
//! for every message (a stage writes its output each time; here a copy of a template),
//! *before* the clock starts, because producing it costs the same in both: iceoryx2 writes
//! it straight into the loaned shared-memory sample, the socket path into a `Vec<u8>`. The
//! timed hop is what the transport adds once the payload is complete: for iceoryx2 send +
//! event + wake-up + ack; for the socket bincode encoding, the kernel's two copies (write
//! and read), B's decoding and the ack. So iceoryx2's hop is flat in the payload size.
//!
//! Variants: `iceoryx2-event` (WaitSet/listener wake-ups, what the stages use),
//! `iceoryx2-poll` (spinning receive with `yield_now`, shown for reference: on 2 cores it
//! starves other processes) and `uds-bincode` (blocking reads).
//!
//! JSON keys (stable): `{"ipc": [{"transport", "size_bytes", "iterations", "p50_us",
//! "p99_us", "max_us", "ratio_vs_uds_p50"}]}`.
//!
//! `showguard bench pipeline` times incidents through the real predictor, fusion, planner
//! and recovery processes (the benchmark plays telemetry). JSON keys: `{"pipeline":
//! [{"drones", "incidents", "mean_fallen", "total_p50_ms", "total_p99_ms",
//! "predictor_p50_ms", "fusion_p50_ms", "planner_p50_ms", "recovery_p50_ms",
//! "overhead_p50_us", "overhead_p99_us", "overhead_max_us", "hop_p50_us"}]}`. The overhead
//! is the transport over the five hops, stage compute excluded: each stage stamps its
//! output header just before `send` (its payload is complete by then) and adds, in
//! `transit_ns`, the time from its input's stamp to its receipt of that input.

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use serde::Serialize;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Payload sizes measured.
pub const SIZES: [usize; 4] = [1 << 10, 64 << 10, 1 << 20, 4 << 20];

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct IpcRow {
    /// `iceoryx2-event`, `iceoryx2-poll` or `uds-bincode`.
    pub transport: String,
    /// Payload bytes.
    pub size_bytes: usize,
    /// Timed round trips.
    pub iterations: usize,
    /// Median round trip, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Slowest, µs.
    pub max_us: f64,
    /// The socket's p50 divided by this row's p50 (how many times faster).
    pub ratio_vs_uds_p50: f64,
}

/// The report of `bench ipc`.
#[derive(Debug, Clone, Serialize)]
pub struct IpcReport {
    /// Rows by size, then transport.
    pub ipc: Vec<IpcRow>,
}

impl IpcReport {
    /// A readable table.
    pub fn table(&self) -> String {
        let mut s =
            String::from("transport         size        iters     p50 µs     p99 µs     max µs   ×UDS p50\n");
        for r in &self.ipc {
            s.push_str(&format!(
                "{:<16} {:>9} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.2}\n",
                r.transport,
                human(r.size_bytes),
                r.iterations,
                r.p50_us,
                r.p99_us,
                r.max_us,
                r.ratio_vs_uds_p50
            ));
        }
        s
    }
}

fn human(n: usize) -> String {
    if n >= 1 << 20 {
        format!("{} MiB", n >> 20)
    } else {
        format!("{} KiB", n >> 10)
    }
}

fn iterations(size: usize) -> usize {
    match size {
        s if s <= 64 << 10 => 2000,
        s if s <= 1 << 20 => 500,
        _ => 200,
    }
}

fn percentiles(mut v: Vec<f64>) -> (f64, f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.99), v[v.len() - 1])
}

/// The echo side, run in a child process (`showguard bench-echo`).
pub fn echo(transport: &str, namespace: &str, socket: &Path, max_size: usize) -> Result<()> {
    match transport {
        "uds" => {
            let mut s =
                UnixStream::connect(socket).with_context(|| format!("connect {}", socket.display()))?;
            let mut len = [0u8; 4];
            let mut buf = Vec::new();
            loop {
                if s.read_exact(&mut len).is_err() {
                    return Ok(());
                }
                buf.resize(u32::from_le_bytes(len) as usize, 0);
                s.read_exact(&mut buf)?;
                let (msg, _): (Vec<u8>, usize) =
                    bincode::serde::decode_from_slice(&buf, bincode::config::standard())?;
                let ack = (msg.len() as u64).to_le_bytes();
                s.write_all(&ack)?;
            }
        }
        "iox-event" | "iox-poll" => {
            let poll = transport == "iox-poll";
            set_log_level_from_env_or(LogLevel::Error);
            let node = NodeBuilder::new()
                .create::<ipc::Service>()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let (sub, pubr, listener, notifier) = iox_ports(&node, namespace, "a2b", "b2a", max_size, 8)?;
            let hello = pubr
                .loan_slice_uninit(8)
                .map_err(|e| anyhow::anyhow!("{e:?}"))?
                .write_from_fn(|_| 0);
            hello.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            loop {
                if poll {
                    loop {
                        if let Some(sample) = sub.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                            let n = sample.payload().len();
                            drop(sample);
                            if n == 0 {
                                return Ok(());
                            }
                            break;
                        }
                        std::thread::yield_now();
                    }
                } else {
                    let mut got = None;
                    while got.is_none() {
                        listener
                            .timed_wait(|_| {}, Duration::from_secs(5))
                            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
                        while let Some(sample) = sub.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                            got = Some(sample.payload().len());
                        }
                    }
                    if got == Some(0) {
                        return Ok(());
                    }
                }
                let ack = pubr
                    .loan_slice_uninit(8)
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
                    .write_from_fn(|i| i as u8);
                ack.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
                notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
            }
        }
        other => bail!("unknown transport {other:?}"),
    }
}

type IoxPorts = (
    iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
    iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>,
    iceoryx2::port::listener::Listener<ipc::Service>,
    iceoryx2::port::notifier::Notifier<ipc::Service>,
);

/// Subscriber on `rx`, publisher on `tx`, with their event services.
fn iox_ports(
    node: &Node<ipc::Service>,
    ns: &str,
    rx: &str,
    tx: &str,
    rx_size: usize,
    tx_size: usize,
) -> Result<IoxPorts> {
    let e = |e: &dyn std::fmt::Debug| anyhow::anyhow!("iceoryx2: {e:?}");
    let svc = |name: &str| -> Result<_> {
        let n = ServiceName::new(&format!("{ns}/{name}")).map_err(|x| e(&x))?;
        node.service_builder(&n)
            .publish_subscribe::<[u8]>()
            .subscriber_max_buffer_size(2)
            .max_publishers(1)
            .max_subscribers(1)
            .open_or_create()
            .map_err(|x| e(&x))
    };
    let ev = |name: &str| -> Result<_> {
        let n = ServiceName::new(&format!("{ns}/{name}/ev")).map_err(|x| e(&x))?;
        node.service_builder(&n)
            .event()
            .open_or_create()
            .map_err(|x| e(&x))
    };
    let _ = rx_size;
    let sub = svc(rx)?.subscriber_builder().create().map_err(|x| e(&x))?;
    let publ = svc(tx)?
        .publisher_builder()
        .initial_max_slice_len(tx_size.max(1))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|x| e(&x))?;
    let listener = ev(rx)?.listener_builder().create().map_err(|x| e(&x))?;
    let notifier = ev(tx)?.notifier_builder().create().map_err(|x| e(&x))?;
    Ok((sub, publ, listener, notifier))
}

fn spawn_echo(exe: &Path, transport: &str, ns: &str, socket: &Path, max: usize) -> Result<Child> {
    Command::new(exe)
        .args([
            "bench-echo",
            "--transport",
            transport,
            "--namespace",
            ns,
            "--socket",
        ])
        .arg(socket)
        .args(["--max-size", &max.to_string()])
        .stdin(Stdio::null())
        .spawn()
        .context("spawning the echo process")
}

fn bench_uds(exe: &Path, dir: &Path, size: usize) -> Result<Vec<f64>> {
    let socket = dir.join(format!("bench-{size}.sock"));
    let _ = std::fs::remove_file(&socket);
    let listener = UnixListener::bind(&socket)?;
    let mut child = spawn_echo(exe, "uds", "-", &socket, size)?;
    let (mut s, _) = listener.accept()?;
    let n = iterations(size);
    let mut times = Vec::with_capacity(n);
    let mut ack = [0u8; 8];
    let mut template: Vec<u8> = (0..size).map(|k| k as u8).collect();
    for i in 0..n + n / 10 {
        template[0] = i as u8;
        // The producer writes its payload (a copy of the template) into its own memory;
        // the hop starts when the payload is complete: encode, write, echo decodes, ack.
        let payload = template.clone();
        let t = Instant::now();
        let buf = bincode::serde::encode_to_vec(&payload, bincode::config::standard())?;
        s.write_all(&(buf.len() as u32).to_le_bytes())?;
        s.write_all(&buf)?;
        s.read_exact(&mut ack)?;
        if i >= n / 10 {
            times.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    drop(s);
    let _ = child.wait();
    let _ = std::fs::remove_file(&socket);
    Ok(times)
}

fn bench_iox(exe: &Path, size: usize, poll: bool) -> Result<Vec<f64>> {
    let ns = format!("sg-bench-{}-{size}-{}", std::process::id(), u8::from(poll));
    set_log_level_from_env_or(LogLevel::Error);
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let (sub, publ, listener, notifier) = iox_ports(&node, &ns, "b2a", "a2b", 8, size)?;
    let mut child = spawn_echo(
        exe,
        if poll { "iox-poll" } else { "iox-event" },
        &ns,
        Path::new("-"),
        size,
    )?;
    // The echo side says hello once its ports exist; then both directions are connected.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if sub.receive().map_err(|e| anyhow::anyhow!("{e:?}"))?.is_some() {
            break;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            bail!("echo process did not connect");
        }
        listener
            .timed_wait(|_| {}, Duration::from_millis(100))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    let n = iterations(size);
    let mut times = Vec::with_capacity(n);
    let mut template: Vec<u8> = (0..size).map(|k| k as u8).collect();
    for i in 0..n + n / 10 {
        template[0] = i as u8;
        // The producer writes its payload straight into the shared-memory sample; the hop
        // starts when the payload is complete (as for the socket): send, wake, ack.
        let sample = publ
            .loan_slice_uninit(size)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
            .write_from_slice(&template);
        let t = Instant::now();
        sample.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        loop {
            if let Some(ack) = sub.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                drop(ack);
                break;
            }
            if poll {
                std::thread::yield_now();
            } else {
                listener
                    .timed_wait(|_| {}, Duration::from_secs(5))
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            }
        }
        if i >= n / 10 {
            times.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    // An empty sample tells the echo process to stop.
    publ.loan_slice_uninit(0)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?
        .write_from_fn(|_| 0)
        .send()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _ = child.wait();
    Ok(times)
}

/// Runs every transport at every size.
pub fn run_ipc(exe: &Path, dir: &Path, progress: &indicatif::ProgressBar) -> Result<IpcReport> {
    let mut rows = Vec::new();
    for &size in &SIZES {
        let uds = percentiles(bench_uds(exe, dir, size)?);
        progress.inc(1);
        let ev = percentiles(bench_iox(exe, size, false)?);
        progress.inc(1);
        let po = percentiles(bench_iox(exe, size, true)?);
        progress.inc(1);
        for (name, (p50, p99, max)) in [
            ("iceoryx2-event", ev),
            ("iceoryx2-poll", po),
            ("uds-bincode", uds),
        ] {
            rows.push(IpcRow {
                transport: name.into(),
                size_bytes: size,
                iterations: iterations(size),
                p50_us: p50,
                p99_us: p99,
                max_us: max,
                ratio_vs_uds_p50: uds.0 / p50,
            });
        }
    }
    Ok(IpcReport { ipc: rows })
}

/// One row of `bench pipeline`.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineRow {
    /// Drones in the show.
    pub drones: usize,
    /// Incidents measured.
    pub incidents: usize,
    /// Mean fallen drones per incident.
    pub mean_fallen: f64,
    /// Detection → plan published, p50 ms.
    pub total_p50_ms: f64,
    /// Detection → plan published, p99 ms.
    pub total_p99_ms: f64,
    /// Incident published → rollouts published (hop + predictor), p50 ms.
    pub predictor_p50_ms: f64,
    /// Rollouts → occupancy (hop + fusion), p50 ms.
    pub fusion_p50_ms: f64,
    /// Occupancy → plan (hop + planner), p50 ms.
    pub planner_p50_ms: f64,
    /// Fleet at the incident's `t_end` → recovery plan (hop + recovery), p50 ms.
    pub recovery_p50_ms: f64,
    /// Transport over the five hops (incident, rollouts, occupancy, plan, recovery plan),
    /// stage compute excluded: Σ (receipt − publication), p50 µs.
    pub overhead_p50_us: f64,
    /// The same, p99 µs.
    pub overhead_p99_us: f64,
    /// The same, max µs.
    pub overhead_max_us: f64,
    /// Transport per hop (incident, rollouts, occupancy, plan, recovery plan), p50 µs.
    pub hop_p50_us: [f64; 5],
}

/// The report of `bench pipeline`.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineReport {
    /// One row per fleet size.
    pub pipeline: Vec<PipelineRow>,
}

impl PipelineReport {
    /// A readable table.
    pub fn table(&self) -> String {
        let mut s = String::from(
            "drones  incidents  fallen  total p50 ms  total p99 ms  predictor  fusion  planner  recovery (p50 ms)  \
             5-hop overhead p50/p99/max µs\n",
        );
        for r in &self.pipeline {
            s.push_str(&format!(
                "{:>6} {:>10} {:>7.1} {:>13.1} {:>13.1} {:>10.1} {:>7.1} {:>8.1} {:>9.1}  {:>12.0} / {:.0} / {:.0}\n",
                r.drones,
                r.incidents,
                r.mean_fallen,
                r.total_p50_ms,
                r.total_p99_ms,
                r.predictor_p50_ms,
                r.fusion_p50_ms,
                r.planner_p50_ms,
                r.recovery_p50_ms,
                r.overhead_p50_us,
                r.overhead_p99_us,
                r.overhead_max_us
            ));
            let h = r.hop_p50_us;
            s.push_str(&format!(
                "        transport per hop p50 µs: incident {:.0}, rollouts {:.0}, occupancy {:.0}, plan {:.0}, recovery {:.0}\n",
                h[0], h[1], h[2], h[3], h[4]
            ));
        }
        s
    }
}

/// Incident `k` of a benchmark: a random scenario of `fallen` failures on `show`, flown
/// in the simulator until they are detected (at most 10 s), cut into the incident the
/// telemetry stage would publish (header and windows; not yet stamped).
fn simulated_incident(
    show: &std::sync::Arc<showguard_shared::Show>,
    cfg: &showguard_shared::Config,
    fallen: usize,
    k: usize,
) -> Result<
    Option<(
        showguard_shared::ipc::IncidentHeader,
        Vec<showguard_shared::ipc::WindowSample>,
    )>,
> {
    use showguard_shared::ipc::IncidentHeader;
    use showguard_sim::fleet::Fleet;
    use showguard_sim::params::SimParams;
    use showguard_sim::scenario::{Scenario, ScenarioParams};
    use showguard_sim::telemetry::Telemetry;
    let params = ScenarioParams {
        fallen,
        ..ScenarioParams::default()
    };
    let sc = Scenario::random(show.clone(), &params, 10_000 + k as u64)?;
    let sim = SimParams {
        wind: sc.wind,
        ..SimParams::default()
    };
    let mut fleet = Fleet::new(
        show.clone(),
        sim,
        cfg.drone.radius,
        sc.failures.clone(),
        sc.first_onset() - 2.0,
        k as u64,
    );
    let mut tel = Telemetry::new(sim.telemetry, show.drones().len(), show.dt(), k as u64);
    let mut frames = std::collections::VecDeque::new();
    // Fly until the last scheduled failure is detected (or 10 s).
    let mut detected = 0;
    for _ in 0..100 {
        fleet.advance();
        let (f, newly) = tel.observe(&fleet);
        detected += newly.len();
        frames.push_back(f);
        while frames.len() > cfg.pipeline.window_steps {
            frames.pop_front();
        }
        if detected >= fallen {
            break;
        }
    }
    let Some(last) = frames.back() else {
        return Ok(None);
    };
    let failed: Vec<showguard_shared::DroneId> = (0..last.failed.len())
        .filter(|&i| last.failed[i])
        .map(|i| showguard_shared::DroneId(i as u32))
        .take(showguard_shared::ipc::MAX_FALLEN)
        .collect();
    let windows = showguard_telemetry::incident_windows(
        &frames,
        &failed,
        cfg.pipeline.neighbour_radius,
        8,
        cfg.grid.dt,
    );
    let id = k as u64 + 1;
    let mut h = IncidentHeader {
        incident_id: id,
        seq: id,
        t0_step: last.step,
        n_fallen: failed.len() as u32,
        window: cfg.pipeline.window_steps as u32,
        // Each incident is a scenario of its own: the stages keep nothing of the last one.
        episode: id as u32,
        ..IncidentHeader::default()
    };
    for (i, &f) in failed.iter().enumerate() {
        h.set_fallen(i, show, f, showguard_shared::ipc::reason::SIM);
    }
    Ok(Some((h, windows)))
}

/// How many incidents `bench planner` simulates at most per incident asked for, looking
/// for ones in its movers range.
const MAX_DRAWS: usize = 20;

/// The planners of `bench planner`, in row order.
const PLANNERS: [&str; 2] = ["rrt-dag", "straight-line"];

/// One row of `bench planner`.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerRow {
    /// Planner (`rrt-dag` or `straight-line`).
    pub planner: String,
    /// Predictor whose rollouts the fusion takes (`ballistic`, `learned` or `cv`); its own
    /// time is not counted.
    pub predictor: String,
    /// Movers an incident must have to be measured (`--movers`), inclusive.
    pub movers_range: [usize; 2],
    /// Incidents simulated to find the measured ones.
    pub simulated: usize,
    /// Drones in the show.
    pub drones: usize,
    /// Incidents measured.
    pub incidents: usize,
    /// Times each incident's fusion and plans were timed (`--repeats`): an incident's
    /// figures are the medians of its repeats, so that a pause of the host during one run
    /// does not stand for the incident.
    pub repeats: usize,
    /// Mean movers (evacuees + detours) per incident.
    pub mean_movers: f64,
    /// Mean evacuees (movers whose footprint at `t0` is in the hit zone) per incident.
    pub mean_evacuees: f64,
    /// Fusion + planning, p50 ms.
    pub p50_ms: f64,
    /// Fusion + planning, p99 ms.
    pub p99_ms: f64,
    /// Fusion + planning of each incident's first run alone (no repeats), p99 ms.
    pub p99_first_ms: f64,
    /// Planning alone, p50 ms.
    pub plan_p50_ms: f64,
    /// Planning alone, p99 ms.
    pub plan_p99_ms: f64,
    /// CPU time of fusion + planning (both cores together), p50 ms: steadier than the
    /// wall clock on a shared host, and over `p50_ms` it tells how well the two cores are
    /// used.
    pub cpu_p50_ms: f64,
    /// CPU time of fusion + planning, p99 ms.
    pub cpu_p99_ms: f64,
    /// Share of plans that are valid (collision-free, every mover parked).
    pub valid_rate: f64,
    /// Share of plans that are collision-free (the shared formation check).
    pub collision_free_rate: f64,
    /// Mean Psafe of the movers' paths.
    pub mean_psafe: f64,
    /// p99 of this planner over p99 of the straight-line baseline.
    pub ratio_p99_vs_straight_line: f64,
}

/// The report of `bench planner`.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerReport {
    /// One row per planner.
    pub planner: Vec<PlannerRow>,
}

impl PlannerReport {
    /// A readable table.
    pub fn table(&self) -> String {
        let mut s = String::new();
        if let Some(r) = self.planner.first() {
            let [lo, hi] = r.movers_range;
            let range = if hi == usize::MAX {
                format!("{lo} or more")
            } else {
                format!("{lo}–{hi}")
            };
            s.push_str(&format!(
                "rollouts of the {} predictor; incidents with {range} movers: {} of {} simulated; each timed {} times (medians; p99 of the first runs alone: {:.1} ms)\n",
                r.predictor, r.incidents, r.simulated, r.repeats, r.p99_first_ms
            ));
        }
        s.push_str(
            "planner        drones  incidents  movers  evacuees  p50 ms  p99 ms  plan p50 ms  plan p99 ms  cpu p50 ms  cpu p99 ms  valid  collision-free  psafe   ×p99 vs straight-line\n",
        );
        for r in &self.planner {
            s.push_str(&format!(
                "{:<14} {:>6} {:>10} {:>7.1} {:>9.1} {:>7.1} {:>7.1} {:>12.1} {:>12.1} {:>11.1} {:>11.1} {:>6.2} {:>15.2} {:>6.3} {:>10.2}\n",
                r.planner,
                r.drones,
                r.incidents,
                r.mean_movers,
                r.mean_evacuees,
                r.p50_ms,
                r.p99_ms,
                r.plan_p50_ms,
                r.plan_p99_ms,
                r.cpu_p50_ms,
                r.cpu_p99_ms,
                r.valid_rate,
                r.collision_free_rate,
                r.mean_psafe,
                r.ratio_p99_vs_straight_line
            ));
        }
        s
    }
}

/// CPU time of this process so far, ms (0 where the clock cannot be read).
fn cpu_ms() -> f64 {
    showguard_shared::ipc::process_cpu_ms().unwrap_or(0.0)
}

/// Fusion + planning in process, on simulated incidents of the built-in show: the
/// rollouts of `pipeline`'s predictor (its own time not counted), the real fusion, then
/// the RRT-DAG and the straight-line baseline on the same fusion, each plan re-checked
/// with the shared formation check. Only incidents whose movers (found outside the timed
/// span) lie in `movers` are measured, until `incidents` of them are. The RRT-DAG is the
/// one of `planner` (the `[planner]` section of the configuration: budget, early stop, …),
/// the fusion the one of `fusion` (hit threshold, rollout margin). Each measured
/// incident's fusion and plans are timed `repeats` times (the same work: fusion and
/// planners are pure) and the incident counts with the medians; the first runs alone
/// give `p99_first_ms`.
#[allow(clippy::too_many_arguments)]
pub fn run_planner(
    planner: &showguard_shared::config::PlannerConfig,
    fusion: &showguard_shared::config::FusionConfig,
    pipeline: &showguard_shared::config::PipelineConfig,
    drones: usize,
    incidents: usize,
    fallen: usize,
    (movers_lo, movers_hi): (usize, usize),
    repeats: usize,
    progress: &indicatif::ProgressBar,
) -> Result<PlannerReport> {
    let repeats = repeats.max(1);
    use showguard_fusion::{DroneRollouts, fuse};
    use showguard_planner::prioritized::RrtDagPlanner;
    use showguard_planner::straight_line::StraightLine;
    use showguard_planner::{MotionLimits, PlanOutcome, formation_with_show};
    use showguard_predictor::RolloutSpec;
    let mut cfg =
        showguard_shared::Config::from_toml(&format!("[pipeline]\ndrones = {drones}\n"), "bench planner")?;
    cfg.planner = planner.clone();
    cfg.fusion = fusion.clone();
    let fusion_params = showguard_fusion::stage::params_of(&cfg);
    cfg.pipeline.predictor.clone_from(&pipeline.predictor);
    cfg.pipeline.model.clone_from(&pipeline.model);
    cfg.pipeline.model_fallback = pipeline.model_fallback;
    let mut predictor = showguard_predictor::stage::select(&cfg.pipeline)
        .with_context(|| format!("loading the predictor {:?}", cfg.pipeline.predictor))?;
    let show = std::sync::Arc::new(showguard_shared::showfile::pipeline_show(&cfg)?);
    let grid = showguard_shared::grid::Grid::new(*show.stage(), cfg.grid)?;
    let limits = MotionLimits::from(&cfg.limits);
    let rrt = RrtDagPlanner::from_config(&cfg);
    let straight = StraightLine {
        limits,
        ..StraightLine::default()
    };
    // [fusion + plan ms, plan ms, movers, valid, collision-free, mean psafe, evacuees,
    // fusion + plan CPU ms, first run's fusion + plan ms] per planner.
    let mut stats: [Vec<[f64; 9]>; 2] = Default::default();
    let mut simulated = 0usize;
    for k in 0..incidents.saturating_mul(MAX_DRAWS) {
        if stats[0].len() >= incidents {
            break;
        }
        let Some((h, windows)) = simulated_incident(&show, &cfg, fallen, k)? else {
            continue;
        };
        simulated += 1;
        let inputs = showguard_predictor::stage::inputs_of(&h, &windows);
        let spec = RolloutSpec {
            n: cfg.pipeline.rollouts,
            horizon: (cfg.pipeline.horizon_s / cfg.grid.dt).ceil() as usize,
            dt: cfg.grid.dt,
            seed: h.incident_id,
        };
        let sets = predictor.predict(&inputs, &spec)?;
        let rollouts: Vec<DroneRollouts<'_>> = sets
            .iter()
            .map(|s| DroneRollouts {
                drone: s.drone,
                start_step: s.start_step,
                paths: &s.paths,
            })
            .collect();
        let failed: Vec<showguard_shared::DroneId> = h.fallen[..h.n_fallen as usize]
            .iter()
            .map(|&d| showguard_shared::DroneId(d))
            .collect();
        let started = Instant::now();
        let cpu0 = cpu_ms();
        let fusion = fuse(&grid, &cfg.drone, h.t0_step, &rollouts, &fusion_params)?;
        let mut fusion_runs = vec![(started.elapsed().as_secs_f64() * 1e3, cpu_ms() - cpu0)];
        // The workload asked for: who moves, found once more outside the timed span.
        let n_movers = showguard_planner::who_moves(&show, &grid, &cfg.drone, &fusion, &failed).len();
        if !(movers_lo..=movers_hi).contains(&n_movers) {
            tracing::debug!(
                incident = k,
                movers = n_movers,
                "bench planner incident outside the movers range"
            );
            continue;
        }
        // The repeats of the fusion (its result is the same each time).
        for _ in 1..repeats {
            let started = Instant::now();
            let cpu0 = cpu_ms();
            std::hint::black_box(fuse(&grid, &cfg.drone, h.t0_step, &rollouts, &fusion_params)?);
            fusion_runs.push((started.elapsed().as_secs_f64() * 1e3, cpu_ms() - cpu0));
        }
        progress.inc(1);
        for (i, stat) in stats.iter_mut().enumerate() {
            // [fusion + plan ms, plan ms, fusion + plan CPU ms] of each repeat.
            let mut runs: Vec<[f64; 3]> = Vec::with_capacity(repeats);
            let mut outcome: Option<PlanOutcome> = None;
            for &(f_ms, f_cpu) in &fusion_runs {
                let started = Instant::now();
                let cpu0 = cpu_ms();
                let out: PlanOutcome = if i == 0 {
                    rrt.plan(&show, &grid, &cfg.drone, &fusion, &failed, h.incident_id)?
                } else {
                    straight.plan(&show, &grid, &cfg.drone, &fusion, &failed)?
                };
                let plan_ms = started.elapsed().as_secs_f64() * 1e3;
                let plan_cpu_ms = cpu_ms() - cpu0;
                runs.push([f_ms + plan_ms, plan_ms, f_cpu + plan_cpu_ms]);
                outcome = Some(out);
            }
            let Some(out) = outcome else { continue };
            let median = |c: usize| percentiles(runs.iter().map(|r| r[c]).collect()).0;
            let (total_ms, plan_ms, cpu_total_ms) = (median(0), median(1), median(2));
            let fusion_ms = total_ms - plan_ms;
            let evacuees = out
                .movers
                .iter()
                .filter(|m| m.1 == showguard_planner::MoveReason::Evacuate)
                .count();
            tracing::debug!(
                incident = k,
                planner = PLANNERS[i],
                movers = out.movers.len(),
                evacuees,
                fusion_ms,
                plan_ms,
                cpu_ms = cpu_total_ms,
                first_ms = runs[0][0],
                "bench planner incident (medians of the repeats)"
            );
            let end = out
                .plan
                .plans
                .iter()
                .map(|p| p.trajectory.end_step())
                .max()
                .unwrap_or(fusion.t_end)
                .max(fusion.t_end);
            let free = formation_with_show(&show, &out.plan, fusion.t0, end, &failed)
                .check_collision_free(&grid, &cfg.drone)
                .is_ok();
            let psafe = if out.psafe.is_empty() {
                1.0
            } else {
                out.psafe.iter().map(|x| x.1).sum::<f64>() / out.psafe.len() as f64
            };
            stat.push([
                total_ms,
                plan_ms,
                out.movers.len() as f64,
                f64::from(u8::from(free && out.unplaced.is_empty())),
                f64::from(u8::from(free)),
                psafe,
                evacuees as f64,
                cpu_total_ms,
                runs[0][0],
            ]);
        }
    }
    if stats[0].len() < incidents {
        tracing::warn!(
            measured = stats[0].len(),
            asked = incidents,
            simulated,
            "bench planner: fewer incidents in the movers range {movers_lo}-{movers_hi} than asked for"
        );
    }
    let col = |v: &[[f64; 9]], c: usize| v.iter().map(|r| r[c]).collect::<Vec<f64>>();
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let straight_p99 = percentiles(col(&stats[1], 0)).1;
    let rows = PLANNERS
        .iter()
        .zip(&stats)
        .map(|(name, v)| {
            let (p50, p99, _) = percentiles(col(v, 0));
            let (plan_p50, plan_p99, _) = percentiles(col(v, 1));
            let (cpu_p50, cpu_p99, _) = percentiles(col(v, 7));
            PlannerRow {
                planner: (*name).to_string(),
                predictor: predictor.name().to_string(),
                movers_range: [movers_lo, movers_hi],
                simulated,
                drones,
                incidents: v.len(),
                repeats,
                mean_movers: mean(col(v, 2)),
                mean_evacuees: mean(col(v, 6)),
                p50_ms: p50,
                p99_ms: p99,
                p99_first_ms: percentiles(col(v, 8)).1,
                plan_p50_ms: plan_p50,
                plan_p99_ms: plan_p99,
                cpu_p50_ms: cpu_p50,
                cpu_p99_ms: cpu_p99,
                valid_rate: mean(col(v, 3)),
                collision_free_rate: mean(col(v, 4)),
                mean_psafe: mean(col(v, 5)),
                ratio_p99_vs_straight_line: p99 / straight_p99,
            }
        })
        .collect();
    Ok(PlannerReport { planner: rows })
}

/// Kills child processes on drop.
struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Incidents measured against the real predictor, fusion, planner and recovery processes:
/// the benchmark plays the telemetry stage, flying one simulated scenario per incident up to
/// the detection of its failures, and times each stage from the headers' stamps.
pub fn run_pipeline(
    exe: &Path,
    drones: &[usize],
    incidents: usize,
    fallen: usize,
    progress: &indicatif::ProgressBar,
) -> Result<PipelineReport> {
    use showguard_shared::ipc::{
        Bus, IncidentHeader, OccupancyHeader, OccupancyItem, PlanHeader, PlanPoint, RolloutHeader,
        RolloutPoint, WindowSample, monotonic_ns, topic,
    };
    use showguard_shared::ipc::{DroneSample, FleetHeader, status};
    let mut rows = Vec::new();
    for &n in drones {
        let dir = std::env::temp_dir().join(format!("showguard-benchpipe-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let cfg_path = dir.join("cfg.toml");
        std::fs::write(
            &cfg_path,
            format!("[pipeline]\ndrones = {n}\nfallen = {fallen}\n"),
        )?;
        let cfg = showguard_shared::Config::load(&cfg_path)?;
        let ns = format!("sg-benchpipe-{}-{n}", std::process::id());
        let bus = Bus::with_namespace("bench-pipeline", &ns)?;
        let cap = &cfg.pipeline.capacity;
        let out = bus.publisher::<IncidentHeader, WindowSample>(
            topic::INCIDENT,
            cap.max_fallen * 9 * cfg.pipeline.window_steps,
        )?;
        let roll = bus.subscriber::<RolloutHeader, RolloutPoint>(topic::ROLLOUTS)?;
        let occ = bus.subscriber::<OccupancyHeader, OccupancyItem>(topic::OCCUPANCY)?;
        let plans = bus.subscriber::<PlanHeader, PlanPoint>(topic::PLAN)?;
        let recs = bus.subscriber::<PlanHeader, PlanPoint>(topic::RECOVERY)?;
        let fleet = bus.publisher::<FleetHeader, DroneSample>(topic::FLEET, cap.max_drones)?;
        let mut kids = Children(Vec::new());
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs)?;
        for stage in ["recovery", "planner", "fusion", "predictor"] {
            let log = std::fs::File::create(logs.join(format!("{stage}.log")))?;
            kids.0.push(
                Command::new(exe)
                    .args(["--config"])
                    .arg(&cfg_path)
                    .args(["stage", stage])
                    .env("SHOWGUARD_NAMESPACE", &ns)
                    .env("SHOWGUARD_RUNTIME_DIR", &dir)
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .stderr(log)
                    .spawn()
                    .context("spawning a stage")?,
            );
        }
        let show = std::sync::Arc::new(showguard_shared::showfile::pipeline_show(&cfg)?);
        let min_steps =
            showguard_planner::prioritized::RrtDagPlanner::from_config(&cfg).min_steps(cfg.grid.dt);
        // A fleet snapshot at `step` of the incident `h`: its fallen drones failed, everyone
        // else where the show has them; the publication time.
        let snapshot = |h: &IncidentHeader, step: u32| -> Result<u64> {
            let fallen = &h.fallen[..(h.n_fallen as usize).min(h.fallen.len())];
            let samples: Vec<DroneSample> = show
                .drones()
                .iter()
                .map(|d| DroneSample {
                    p: d.trajectory.at_clamped(step).coords.map(|x| x as f32).into(),
                    status: if fallen.contains(&d.id.0) {
                        status::FAILED
                    } else {
                        status::ACTIVE
                    },
                    hidden: u8::from(d.hidden),
                    ..DroneSample::default()
                })
                .collect();
            let stamp = monotonic_ns();
            fleet.send(
                &FleetHeader {
                    seq: h.incident_id,
                    step,
                    drones: samples.len() as u32,
                    stamp_ns: stamp,
                    wind: [0.0; 2],
                },
                &samples,
            )?;
            Ok(stamp)
        };
        // Give the stages time to generate the show and connect.
        std::thread::sleep(Duration::from_secs(3));
        let (mut total, mut pred, mut fus, mut plan_t, mut rec, mut nf, mut hops) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut per_hop: [Vec<f64>; 5] = Default::default();
        for k in 0..incidents {
            let Some((mut h, windows)) = simulated_incident(&show, &cfg, fallen, k)? else {
                continue;
            };
            let id = h.incident_id;
            // The fleet as it is at the detection (the recovery stage must not plan this
            // incident from the snapshot the last one ended with).
            snapshot(&h, h.t0_step)?;
            h.detected_ns = monotonic_ns();
            h.stamp_ns = h.detected_ns;
            out.send(&h, &windows)?;
            let (mut r_ns, mut o_ns, mut p_ns, mut c_ns) = (None, None, None, None);
            let mut transit = None;
            let mut cum = [0u64; 4];
            // The formation plan (event-driven wait: its receipt time is measured).
            let deadline = Instant::now() + Duration::from_secs(30);
            let mut t_end = None;
            while p_ns.is_none() && Instant::now() < deadline {
                plans.wait(deadline.saturating_duration_since(Instant::now()))?;
                for (x, items) in plans.take_all()? {
                    if x.incident_id == id {
                        p_ns = Some(x.stamp_ns);
                        cum[2] = x.transit_ns;
                        // The recovery stage waits for t_end and for every mover at rest.
                        let plans = showguard_shared::ipc::plans_of(&items);
                        let parked = showguard_recovery::earliest_start(
                            plans.iter().map(|(_, t)| t),
                            x.t0_step,
                            min_steps,
                        );
                        t_end = Some(x.t_end_step.max(parked));
                    }
                }
            }
            // The recovery stage plans once the fleet has reached the incident's t_end
            // (and every mover is at rest): here the fleet gets there at once (a snapshot
            // at that step: the fallen drones failed, everyone else where the show has
            // them), so the recovery hop times the recovery's own work, not the fall.
            let fleet_ns = match t_end {
                Some(step) => Some(snapshot(&h, step)?),
                None => None,
            };
            // Event-driven wait on the last hop (recovery → here), so its receipt time is
            // measured, not rounded up to a polling period.
            let deadline = Instant::now() + Duration::from_secs(30);
            while fleet_ns.is_some() && c_ns.is_none() && Instant::now() < deadline {
                recs.wait(deadline.saturating_duration_since(Instant::now()))?;
                let now = monotonic_ns();
                for (x, _) in recs.take_all()? {
                    if x.incident_id == id {
                        c_ns = Some(x.stamp_ns);
                        cum[3] = x.transit_ns;
                        transit = Some(x.transit_ns + now.saturating_sub(x.stamp_ns));
                    }
                }
            }
            for (x, _) in roll.take_all()? {
                if x.incident_id == id {
                    r_ns = Some(x.stamp_ns);
                    cum[0] = x.transit_ns;
                }
            }
            for (x, _) in occ.take_all()? {
                if x.incident_id == id {
                    o_ns = Some(x.stamp_ns);
                    cum[1] = x.transit_ns;
                }
            }
            let (Some(r), Some(o), Some(p), Some(f), Some(c), Some(t)) =
                (r_ns, o_ns, p_ns, fleet_ns, c_ns, transit)
            else {
                let got = [
                    ("rollouts", r_ns.is_some()),
                    ("occupancy", o_ns.is_some()),
                    ("plan", p_ns.is_some()),
                    ("recovery plan", c_ns.is_some()),
                ];
                let missing: Vec<&str> = got.iter().filter(|g| !g.1).map(|g| g.0).collect();
                bail!(
                    "incident {id} at {n} drones: no {} within 30 s (stage logs in {})",
                    missing.join(", no "),
                    dir.join("logs").display()
                );
            };
            let ms = |a: u64, b: u64| b.saturating_sub(a) as f64 / 1e6;
            total.push(ms(h.detected_ns, p));
            pred.push(ms(h.stamp_ns, r));
            fus.push(ms(r, o));
            plan_t.push(ms(o, p));
            rec.push(ms(f, c));
            hops.push(t as f64 / 1e3);
            let ends = [cum[0], cum[1], cum[2], cum[3], t];
            for (i, w) in ends.iter().enumerate() {
                let before = if i == 0 { 0 } else { ends[i - 1] };
                per_hop[i].push(w.saturating_sub(before) as f64 / 1e3);
            }
            nf.push(f64::from(h.n_fallen));
            progress.inc(1);
        }
        drop(kids);
        let _ = std::fs::remove_dir_all(&dir);
        let (t50, t99, _) = percentiles(total);
        let (h50, h99, hmax) = percentiles(hops);
        rows.push(PipelineRow {
            drones: n,
            incidents,
            mean_fallen: nf.iter().sum::<f64>() / nf.len().max(1) as f64,
            total_p50_ms: t50,
            total_p99_ms: t99,
            predictor_p50_ms: percentiles(pred).0,
            fusion_p50_ms: percentiles(fus).0,
            planner_p50_ms: percentiles(plan_t).0,
            recovery_p50_ms: percentiles(rec).0,
            overhead_p50_us: h50,
            overhead_p99_us: h99,
            overhead_max_us: hmax,
            hop_p50_us: per_hop.map(|v| percentiles(v).0),
        });
    }
    Ok(PipelineReport { pipeline: rows })
}
