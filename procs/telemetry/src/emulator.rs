//! The MAVLink fleet emulator behind `showguard sim fleet`: flies the simulator in real
//! time and sends every drone's MAVLink 2 stream over UDP, failures included.
//!
//! Each drone sends, every show step (10 Hz at `dt` = 0.1 s and speed 1), one datagram
//! each of HEARTBEAT (GUIDED, armed, ACTIVE), GLOBAL_POSITION_INT and LOCAL_POSITION_NED
//! (its true simulated state; `time_boot_ms` is the show clock, which ShowGuard expects show
//! firmware to report), plus SYS_STATUS once a second (staggered). A drone is sent on the
//! link and with the (sysid, compid) of the shared [`Mapping`], so stage and emulator agree
//! from one config. With a signing key every frame is signed (one stream per drone).
//!
//! How a failure shows on the wire ([`Signal`]): `auto` is what an ArduPilot vehicle
//! would report — LAND (GPS or not) switches to mode LAND, no-GPS LAND also reports
//! `MAV_STATE_CRITICAL`, RTL switches to mode RTL, a motor stop disarms in flight with
//! `MAV_STATE_EMERGENCY`, each with a STATUSTEXT; the other signals force one indication
//! for every failure (to time each detector): `mode`, `disarm`, `status`, `silent`
//! (nothing reported: only the physics reveals it) and `mute` (the drone stops sending).

use crate::geo::Origin;
use crate::mapping::Mapping;
use crate::wire::{Signer, encode};
use mavlink::dialects::ardupilotmega::{
    GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavMessage, MavModeFlag,
    MavSeverity, MavState, MavType, STATUSTEXT_DATA, SYS_STATUS_DATA, WIND_DATA,
};
use showguard_shared::config::Config;
use showguard_shared::ipc::monotonic_ns;
use showguard_shared::show::Show;
use showguard_sim::dynamics::FailureMode;
use showguard_sim::fleet::{Fleet, Status, StepEvents};
use showguard_sim::params::SimParams;
use showguard_sim::scenario::{Layout, ModeWeights, Scenario, ScenarioParams};
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// ArduCopter GUIDED (what a show drone flies in).
pub const MODE_GUIDED: u32 = 4;
/// ArduCopter RTL.
pub const MODE_RTL: u32 = 6;
/// ArduCopter LAND.
pub const MODE_LAND: u32 = 9;

/// How failures are reported on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Signal {
    /// What ArduPilot reports for each failure mode.
    Auto,
    /// A switch to LAND (RTL for RTL failures).
    Mode,
    /// Disarm in flight.
    Disarm,
    /// `MAV_STATE_CRITICAL`.
    Status,
    /// Nothing: mode, armed and status stay as they were.
    Silent,
    /// The drone stops sending at the onset.
    Mute,
}

impl std::str::FromStr for Signal {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "auto" => Signal::Auto,
            "mode" => Signal::Mode,
            "disarm" => Signal::Disarm,
            "status" => Signal::Status,
            "silent" => Signal::Silent,
            "mute" => Signal::Mute,
            _ => {
                return Err(format!(
                    "{s}: expected auto, mode, disarm, status, silent or mute"
                ));
            }
        })
    }
}

/// What to emulate.
#[derive(Debug, Clone)]
pub struct EmulatorParams {
    /// Drones that fail (clustered).
    pub fallen: usize,
    /// Seed of the scenario and the flight.
    pub seed: u64,
    /// Real-time factor.
    pub speed: f64,
    /// Stop after this many real seconds (default: when the show ends).
    pub duration_s: Option<f64>,
    /// Seconds flown before the first onset.
    pub lead_in_s: f64,
    /// Where link `k` is sent (default: the config's `telemetry.listen`).
    pub targets: Vec<SocketAddr>,
    /// How failures are reported.
    pub signal: Signal,
    /// Mix of failure responses.
    pub modes: ModeWeights,
}

/// One failure as it happened in the emulator.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Onset {
    /// The drone.
    pub drone: u32,
    /// `drop`, `land` or `rtl`.
    pub mode: &'static str,
    /// Show time of the onset, s.
    pub t_show: f64,
    /// CLOCK_MONOTONIC of the onset (the real time the emulated drone failed), ns.
    pub onset_ns: u64,
}

/// What the emulator did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct EmulatorReport {
    /// Drones emulated.
    pub drones: usize,
    /// Datagrams sent.
    pub sent: u64,
    /// Datagrams per message kind: heartbeat, global, local, sys_status, statustext, wind.
    pub sent_by_kind: [u64; 6],
    /// Failed sends (e.g. ECONNREFUSED with nobody listening).
    pub send_errors: u64,
    /// Steps flown.
    pub steps: u64,
    /// Steps that started more than one period late (the machine could not keep up).
    pub late_steps: u64,
    /// Failures, in onset order.
    pub onsets: Vec<Onset>,
}

/// Errors of the emulator.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    /// The scenario could not be drawn.
    #[error("scenario: {0}")]
    Scenario(String),
    /// A socket could not be opened.
    #[error("UDP socket for {target}: {source}")]
    Socket {
        /// The target.
        target: SocketAddr,
        /// The error.
        source: std::io::Error,
    },
    /// Bad parameters.
    #[error("{0}")]
    Params(String),
}

fn mode_name(m: FailureMode) -> &'static str {
    match m {
        FailureMode::Drop => "drop",
        FailureMode::Land { .. } => "land",
        FailureMode::Rtl => "rtl",
    }
}

/// Per-drone wire state.
#[derive(Debug, Clone)]
struct Emitted {
    seq: u8,
    signer: Option<Signer>,
    failure: Option<FailureMode>,
    told: bool,
    /// The error of this drone's wind estimate, m/s.
    wind_error: nalgebra::Vector3<f64>,
}

/// What the caller of [`run`] sees of the emulated fleet. A closure `FnMut(&Onset)` is
/// one (it only hears the failures).
pub trait FleetHooks {
    /// A drone failed (called in the step its failure shows).
    fn on_onset(&mut self, onset: &Onset);
    /// Before each step: e.g. hand the fleet the trajectories the base station
    /// commanded, as real drones would fly them.
    fn before_step(&mut self, _fleet: &mut Fleet) {}
    /// After each step, with what happened in it (the simulator's ground truth).
    fn after_step(&mut self, _fleet: &Fleet, _events: &StepEvents) {}
}

impl<F: FnMut(&Onset)> FleetHooks for F {
    fn on_onset(&mut self, onset: &Onset) {
        self(onset);
    }
}

/// The emulator's scenario (clustered failures of `p.fallen` drones with `p.modes`, seed
/// `p.seed`) and the fleet about to fly it, `p.lead_in_s` before the first onset: what
/// [`run`] flies, e.g. for flying the same incident without ShowGuard.
pub fn scenario_fleet(
    cfg: &Config,
    show: Arc<Show>,
    p: &EmulatorParams,
) -> Result<(Scenario, Fleet), EmulatorError> {
    let params = ScenarioParams {
        fallen: p.fallen.min(show.drones().len()),
        layout: Layout::Clustered,
        modes: p.modes,
        ..ScenarioParams::default()
    };
    let scenario = Scenario::random(show.clone(), &params, p.seed)
        .map_err(|e| EmulatorError::Scenario(e.to_string()))?;
    let fleet = scenario.fleet(SimParams::default(), cfg.drone.radius, p.lead_in_s);
    Ok((scenario, fleet))
}

/// Runs the emulator until the show ends, `duration_s` passes or `stop` is set; `hooks`
/// hear every failure as it happens and may steer the fleet between steps.
pub fn run(
    cfg: &Config,
    show: Arc<Show>,
    origin: Origin,
    p: &EmulatorParams,
    stop: &AtomicBool,
    mut hooks: impl FleetHooks,
) -> Result<EmulatorReport, EmulatorError> {
    if !(p.speed.is_finite() && p.speed > 0.0) {
        return Err(EmulatorError::Params(format!(
            "speed {}: must be positive",
            p.speed
        )));
    }
    if p.targets.is_empty() {
        return Err(EmulatorError::Params("no target address".into()));
    }
    let n = show.drones().len();
    let (scenario, mut fleet) = scenario_fleet(cfg, show.clone(), p)?;
    let mapping = Mapping::new(&cfg.telemetry, n, p.targets.len());
    let key = cfg
        .telemetry
        .signing_key_bytes()
        .map_err(|e| EmulatorError::Params(format!("telemetry.signing_key: {e}")))?;
    let mut socks = Vec::new();
    for &target in &p.targets {
        let bind: SocketAddr = if target.is_ipv4() {
            ([0, 0, 0, 0], 0).into()
        } else {
            (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
        };
        let s = UdpSocket::bind(bind).map_err(|source| EmulatorError::Socket { target, source })?;
        socks.push(s);
    }
    let wind_sigma = SimParams::default().telemetry.wind_sigma;
    let mut em: Vec<Emitted> = (0..n)
        .map(|i| {
            let e = showguard_sim::telemetry::wind_error(scenario.seed ^ i as u64, wind_sigma);
            Emitted {
                seq: 0,
                signer: key.map(|k| Signer::new(k, 0)),
                failure: None,
                told: false,
                wind_error: nalgebra::Vector3::new(e[0], e[1], 0.0),
            }
        })
        .collect();
    let mut report = EmulatorReport {
        drones: n,
        ..EmulatorReport::default()
    };
    let dt = show.dt();
    let period = Duration::from_secs_f64(dt / p.speed);
    let start = std::time::Instant::now();
    let mono0 = monotonic_ns();
    let t_start = fleet.time();
    let mut buf = Vec::with_capacity(512);
    tracing::info!(
        drones = n,
        fallen = scenario.failures.len(),
        onset = scenario.first_onset(),
        "emulator flying"
    );
    let mut k: u32 = 0;
    while !stop.load(Ordering::Relaxed) && (fleet.step_index() as usize) + 1 < show.n_steps() {
        let elapsed = start.elapsed();
        if p.duration_s.is_some_and(|d| elapsed.as_secs_f64() >= d) {
            break;
        }
        let due = period * k;
        if let Some(wait) = due.checked_sub(elapsed) {
            std::thread::sleep(wait);
        } else if elapsed - due > period {
            report.late_steps += 1;
        }
        k += 1;
        hooks.before_step(&mut fleet);
        let events = fleet.advance();
        hooks.after_step(&fleet, &events);
        report.steps += 1;
        let t = fleet.time();
        let t_ms = (t * 1e3).round().max(0.0) as u32;
        #[allow(clippy::needless_range_loop)] // `i` indexes the fleet, the mapping and `em`
        for i in 0..n {
            if em[i].failure.is_none()
                && let Status::Failed { guidance, onset, .. } = &fleet.status()[i]
            {
                let mode = guidance.mode();
                em[i].failure = Some(mode);
                let o = Onset {
                    drone: i as u32,
                    mode: mode_name(mode),
                    t_show: *onset,
                    // Step k (from 0) carries the state at t_start + (k + 1)·dt and goes out
                    // at k periods after the start: sim time runs one step ahead of it.
                    onset_ns: mono0 + ((onset - t_start - dt).max(0.0) / p.speed * 1e9) as u64,
                };
                hooks.on_onset(&o);
                report.onsets.push(o);
            }
            let Some((link, sysid, compid)) = mapping.address(i as u32) else {
                continue;
            };
            let failure = em[i].failure;
            if failure.is_some() && p.signal == Signal::Mute {
                continue;
            }
            let down = matches!(fleet.status()[i], Status::Down { .. });
            let s = fleet.states()[i];
            let (mut mode, mut armed, mut state) = (MODE_GUIDED, !down, MavState::MAV_STATE_ACTIVE);
            let mut text = None;
            if let Some(f) = failure {
                match (p.signal, f) {
                    (Signal::Auto, FailureMode::Drop) => {
                        armed = false;
                        state = MavState::MAV_STATE_EMERGENCY;
                        text = Some("Crash: motors stopped");
                    }
                    (Signal::Auto, FailureMode::Land { gps }) => {
                        mode = MODE_LAND;
                        if !gps {
                            state = MavState::MAV_STATE_CRITICAL;
                        }
                        text = Some(if gps {
                            "Failsafe: LAND"
                        } else {
                            "EKF Failsafe: GPS lost, LAND"
                        });
                    }
                    (Signal::Auto, FailureMode::Rtl) => {
                        mode = MODE_RTL;
                        text = Some("Radio Failsafe: RTL");
                    }
                    (Signal::Mode, FailureMode::Rtl) => mode = MODE_RTL,
                    (Signal::Mode, _) => mode = MODE_LAND,
                    (Signal::Disarm, _) => armed = false,
                    (Signal::Status, _) => state = MavState::MAV_STATE_CRITICAL,
                    (Signal::Silent | Signal::Mute, _) => {}
                }
            }
            if down && failure.is_some() {
                state = MavState::MAV_STATE_STANDBY;
            }
            let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
            if armed {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            let (lat, lon, alt) = origin.to_geodetic(&s.p);
            let mut msgs: Vec<(usize, MavMessage)> = vec![
                (
                    0,
                    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                        custom_mode: mode,
                        mavtype: MavType::MAV_TYPE_QUADROTOR,
                        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                        base_mode: base,
                        system_status: state,
                        mavlink_version: 3,
                    }),
                ),
                (
                    1,
                    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                        time_boot_ms: t_ms,
                        lat: (lat * 1e7).round() as i32,
                        lon: (lon * 1e7).round() as i32,
                        alt: (alt * 1e3).round() as i32,
                        relative_alt: (s.p.z * 1e3).round() as i32,
                        vx: (s.v.y * 100.0).round() as i16,
                        vy: (s.v.x * 100.0).round() as i16,
                        vz: (-s.v.z * 100.0).round() as i16,
                        hdg: u16::MAX,
                    }),
                ),
                (
                    2,
                    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                        time_boot_ms: t_ms,
                        x: s.p.y as f32,
                        y: s.p.x as f32,
                        z: -s.p.z as f32,
                        vx: s.v.y as f32,
                        vy: s.v.x as f32,
                        vz: -s.v.z as f32,
                    }),
                ),
            ];
            if (k as usize + i).is_multiple_of(10) {
                msgs.push((
                    3,
                    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                        voltage_battery: 15_800,
                        battery_remaining: 70,
                        ..SYS_STATUS_DATA::default()
                    }),
                ));
            }
            if (k as usize + i).is_multiple_of(10) {
                // ArduPilot's WIND: its EKF's estimate (the wind here, plus this drone's
                // own estimation error), as the direction it comes from and its speed.
                let w = fleet.wind() + em[i].wind_error;
                let speed = w.xy().norm();
                let from = (-w.x).atan2(-w.y).to_degrees().rem_euclid(360.0);
                msgs.push((
                    5,
                    MavMessage::WIND(WIND_DATA {
                        direction: from as f32,
                        speed: speed as f32,
                        speed_z: w.z as f32,
                    }),
                ));
            }
            if let Some(txt) = text
                && !em[i].told
            {
                em[i].told = true;
                msgs.push((
                    4,
                    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                        severity: MavSeverity::MAV_SEVERITY_CRITICAL,
                        text: txt.into(),
                    }),
                ));
            }
            for (kind, m) in &msgs {
                buf.clear();
                let e = &mut em[i];
                encode(m, sysid, compid, e.seq, e.signer.as_mut(), &mut buf);
                e.seq = e.seq.wrapping_add(1);
                match socks[link].send_to(&buf, p.targets[link]) {
                    Ok(_) => {
                        report.sent += 1;
                        report.sent_by_kind[*kind] += 1;
                    }
                    Err(_) => report.send_errors += 1,
                }
            }
        }
    }
    tracing::info!(
        sent = report.sent,
        steps = report.steps,
        late = report.late_steps,
        "emulator done"
    );
    Ok(report)
}
