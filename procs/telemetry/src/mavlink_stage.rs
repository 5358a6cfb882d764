//! The telemetry stage with `pipeline.source = "mavlink"`: real drones (or the emulator)
//! over MAVLink 2 / UDP instead of the simulator.
//!
//! The main loop (the [`Runtime`] WaitSet) wakes on the intake event of the [`udp`]
//! receiver threads, on plans and recovery plans, and on the tick (`dt / speed`). On an
//! intake wake it drains the channel through [`Intake::datagram`] and publishes an incident
//! at once when a detector fired (the detection latency is not rounded up to the tick). On
//! the tick it drains too, runs the silence detector, records a frame for the incident
//! windows, publishes the fleet snapshot and reports the intake counters with the heartbeat.
//!
//! The fleet snapshot gives each drone its last reported pose; a drone never heard is shown
//! at its show position at the stage clock (drones' show time) with status ACTIVE. A failed
//! drone is FAILED while in the air and DOWN once below `airborne_m`; plans only mark drones
//! PLANNED (commanding drones over MAVLink is not part of the stage yet).

use crate::geo::{DEFAULT_ORIGIN, Origin};
use crate::incident_windows;
use crate::intake::{Intake, plan_position};
use crate::udp::{self, WakeSpec};
use iceoryx2::prelude::*;
use nalgebra::{Point3, Vector3};
use showguard_shared::config::{Config, GeoPoint};
use showguard_shared::ipc::{
    DroneSample, FleetHeader, IncidentHeader, MAX_FALLEN, PlanHeader, PlanPoint, WindowSample, monotonic_ns,
    plans_of, status, topic,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::{DroneId, Show};
use showguard_shared::showfile::pipeline_show;
use showguard_sim::telemetry::{ReportedPose, TelemetryFrame};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// Neighbours sent with each fallen drone's window.
const MAX_NEIGHBOURS: usize = 8;
/// Datagrams handled per wake-up at most, so that heartbeats and the tick keep their pace
/// under a flood (the rest waits in the channel for the next round).
const DRAIN_MAX: usize = 50_000;
/// Topic of the intake wake-up event, below the namespace.
pub const INTAKE_EVENT: &str = "telemetry/intake/ev";

/// The stage frame's origin: `telemetry.origin`, else the show's geographic origin, else
/// [`DEFAULT_ORIGIN`].
pub fn resolve_origin(cfg: &Config, show: &Show) -> Origin {
    let geo = cfg.telemetry.origin.unwrap_or_else(|| {
        show.origin().map_or(DEFAULT_ORIGIN, |o| GeoPoint {
            lat_deg: o.lat_deg,
            lon_deg: o.lon_deg,
            alt_m: o.amsl_m.unwrap_or(0.0),
        })
    });
    Origin::new(geo)
}

/// WIND reports older than this are not used, ns.
const WIND_MAX_AGE_NS: u64 = 10_000_000_000;

/// The wind handed to the predictor at `now_ns`: the mean of the fleet's fresh WIND
/// reports, else the configured `telemetry.wind` (east, north), m/s.
fn wind_reading(intake: &Intake, cfg: &Config, now_ns: u64) -> [f64; 2] {
    intake
        .wind(now_ns, WIND_MAX_AGE_NS)
        .map_or(cfg.telemetry.wind, |(w, _)| [w.x, w.y])
}

/// The frame of every drone's current pose at show step `step`.
fn frame(intake: &Intake, show: &Show, t: f64, step: u32, wind: [f64; 2]) -> TelemetryFrame {
    let poses = intake
        .tracks()
        .iter()
        .enumerate()
        .map(|(i, tr)| match tr.p {
            Some(p) => ReportedPose { p, v: tr.v },
            None => ReportedPose {
                p: plan_position(show, i, t)
                    .or_else(|| show.drones()[i].trajectory.points().first().copied())
                    .unwrap_or(Point3::origin()),
                v: Vector3::zeros(),
            },
        })
        .collect();
    let failed = intake.tracks().iter().map(|t| t.failed.is_some()).collect();
    TelemetryFrame {
        step,
        measured_t: t,
        poses,
        failed,
        wind,
    }
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("telemetry")?;
    let show = Arc::new(pipeline_show(cfg).map_err(|e| rt.fail(e))?);
    let p = &cfg.pipeline;
    let cap = &p.capacity;
    let n = show.drones().len();
    let addrs = cfg.telemetry.listen_addrs().map_err(|e| rt.fail(e))?;
    let origin = resolve_origin(cfg, &show);
    let fleet_out = rt
        .bus()
        .publisher::<FleetHeader, DroneSample>(topic::FLEET, cap.max_drones)?;
    let incident_out = rt.bus().publisher::<IncidentHeader, WindowSample>(
        topic::INCIDENT,
        cap.max_fallen * (1 + MAX_NEIGHBOURS) * p.window_steps,
    )?;
    let plans_in = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::PLAN)?;
    let recovery_in = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::RECOVERY)?;
    let service = rt.bus().service_name(INTAKE_EVENT);
    let listener = {
        let name = ServiceName::new(&service).map_err(|e| rt.fail(format!("{e:?}")))?;
        rt.bus()
            .node()
            .service_builder(&name)
            .event()
            .open_or_create()
            .map_err(|e| rt.fail(format!("intake event service: {e:?}")))?
            .listener_builder()
            .create()
            .map_err(|e| rt.fail(format!("intake listener: {e:?}")))?
    };
    let namespace = rt.bus().service_name("");
    let rx = udp::start(
        &addrs,
        cfg.telemetry.recv_buffer_bytes,
        Some(WakeSpec {
            namespace: namespace.trim_end_matches('/').to_string(),
            service,
            node: "telemetry".into(),
        }),
    )
    .map_err(|e| rt.fail(e))?;
    let mut intake = Intake::new(&cfg.telemetry, origin, n, addrs.len(), Some(show.clone()));
    if intake.mapping().unmapped() > 0 {
        tracing::warn!(
            unmapped = intake.mapping().unmapped(),
            links = addrs.len(),
            "more drones than the links' system ids: add listen addresses or telemetry.map entries"
        );
    }
    tracing::info!(
        drones = n,
        links = addrs.len(),
        origin = ?origin.geo,
        signing = cfg.telemetry.signing_key.is_some(),
        "MAVLink intake"
    );
    let epoch = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut counter = 0u64;
    let (mut fleet_seq, mut incident_seq) = (0u64, 0u64);
    let dt = show.dt();
    let tick = Duration::from_secs_f64(dt / p.speed);
    let hidden: Vec<u8> = show.drones().iter().map(|d| u8::from(d.hidden)).collect();
    let mut frames: VecDeque<TelemetryFrame> = VecDeque::new();
    let mut warned_plans = false;
    let clock = |intake: &Intake, now: u64| {
        let t = intake.show_time(now).unwrap_or(0.0).max(0.0);
        (t, (t / dt).floor() as u32)
    };
    let drain = |rt: &mut Runtime, intake: &mut Intake| {
        rx.pending.store(false, Ordering::Release);
        let mut k = 0;
        while k < DRAIN_MAX {
            let Ok(d) = rx.rx.try_recv() else { break };
            intake.datagram(d.link, &d.bytes, d.t_ns);
            k += 1;
        }
        rt.count_in(k);
        if k == DRAIN_MAX {
            // More is waiting: make sure the loop comes back at once.
            rx.pending.store(false, Ordering::Release);
        }
    };
    let mut publish_incident = |rt: &mut Runtime,
                                intake: &mut Intake,
                                frames: &mut VecDeque<TelemetryFrame>,
                                answers_seq: u64|
     -> Result<(), StageError> {
        let newly = intake.take_newly();
        if newly.is_empty() {
            return Ok(());
        }
        let now = monotonic_ns();
        let (t, step) = clock(intake, now);
        let wind = wind_reading(intake, cfg, now);
        let f = frame(intake, &show, t, step, wind);
        if frames.back().is_some_and(|b| b.step == step) {
            frames.pop_back();
        }
        frames.push_back(f);
        while frames.len() > p.window_steps {
            frames.pop_front();
        }
        let dcfg = &cfg.telemetry.detect;
        let fallen: Vec<(DroneId, u8, u64)> = intake
            .tracks()
            .iter()
            .enumerate()
            .filter_map(|(i, tr)| {
                let (r, at) = tr.failed?;
                tr.airborne(dcfg).then_some((DroneId(i as u32), r, at))
            })
            .take(MAX_FALLEN)
            .collect();
        let ids: Vec<DroneId> = fallen.iter().map(|f| f.0).collect();
        let windows = incident_windows(frames, &ids, p.neighbour_radius, MAX_NEIGHBOURS, show.dt());
        let detected_ns = newly
            .iter()
            .filter_map(|&d| intake.tracks()[d as usize].failed.map(|f| f.1))
            .max()
            .unwrap_or(now);
        counter += 1;
        incident_seq += 1;
        let mut h = IncidentHeader {
            incident_id: (epoch << 20) | counter,
            seq: incident_seq,
            answers_seq,
            t0_step: step,
            n_fallen: fallen.len() as u32,
            window: p.window_steps as u32,
            detected_ns,
            wind: wind.map(|w| w as f32),
            ..IncidentHeader::default()
        };
        for (i, f) in fallen.iter().enumerate() {
            h.set_fallen(i, &show, f.0, f.1);
        }
        h.stamp_ns = monotonic_ns();
        incident_out.send(&h, &windows)?;
        rt.count_out(h.stamp_ns.saturating_sub(detected_ns));
        tracing::info!(
            incident = h.incident_id,
            fallen = fallen.len(),
            newly = newly.len(),
            step,
            "incident published"
        );
        Ok(())
    };
    rt.run(
        &[plans_in.listener(), recovery_in.listener(), &listener],
        tick,
        |rt, wake| {
            match wake {
                Wake::Input(i @ (0 | 1)) => {
                    let sub = if i == 0 { &plans_in } else { &recovery_in };
                    for (_h, items) in sub.take_all()? {
                        rt.count_in(1);
                        for (d, _traj) in plans_of(&items) {
                            intake.set_planned(d as usize);
                        }
                        if !warned_plans {
                            warned_plans = true;
                            tracing::warn!(
                                "plans received: drones marked PLANNED, not commanded over MAVLink"
                            );
                        }
                    }
                }
                Wake::Input(_) => {
                    let _ = listener.try_wait(|_| {});
                    drain(rt, &mut intake);
                    publish_incident(rt, &mut intake, &mut frames, fleet_seq)?;
                }
                Wake::Tick => {
                    drain(rt, &mut intake);
                    let now = monotonic_ns();
                    intake.tick(now);
                    publish_incident(rt, &mut intake, &mut frames, fleet_seq)?;
                    let (t, step) = clock(&intake, now);
                    let reading = wind_reading(&intake, cfg, now);
                    let f = frame(&intake, &show, t, step, reading);
                    let dcfg = &cfg.telemetry.detect;
                    let items: Vec<DroneSample> = intake
                        .tracks()
                        .iter()
                        .enumerate()
                        .map(|(i, tr)| DroneSample {
                            p: [
                                f.poses[i].p.x as f32,
                                f.poses[i].p.y as f32,
                                f.poses[i].p.z as f32,
                            ],
                            v: [
                                f.poses[i].v.x as f32,
                                f.poses[i].v.y as f32,
                                f.poses[i].v.z as f32,
                            ],
                            status: match tr.failed {
                                Some(_) if !tr.airborne(dcfg) => status::DOWN,
                                Some(_) => status::FAILED,
                                None if tr.planned => status::PLANNED,
                                None => status::ACTIVE,
                            },
                            hidden: hidden[i],
                            _pad: [0; 2],
                        })
                        .collect();
                    if frames.back().is_some_and(|b| b.step == step) {
                        frames.pop_back();
                    }
                    frames.push_back(f);
                    while frames.len() > p.window_steps {
                        frames.pop_front();
                    }
                    fleet_seq += 1;
                    let header = FleetHeader {
                        seq: fleet_seq,
                        step,
                        drones: items.len() as u32,
                        stamp_ns: monotonic_ns(),
                        wind: reading.map(|w| w as f32),
                    };
                    fleet_out.send(&header, &items)?;
                    let s = &rx.stats;
                    rt.set_counters(intake.counters().iter());
                    rt.set_counters([
                        ("rx_datagrams", s.received.load(Ordering::Relaxed)),
                        ("queue_full", s.queue_full.load(Ordering::Relaxed)),
                        ("recv_errors", s.errors.load(Ordering::Relaxed)),
                        (
                            "rcvbuf_bytes",
                            rx.rcvbuf.iter().copied().min().unwrap_or(0) as u64,
                        ),
                    ]);
                    fleet_out.refresh()?;
                    incident_out.refresh()?;
                }
            }
            Ok(())
        },
    )
}
