//! The named failure detectors of the MAVLink intake, each a pure function of a drone's
//! [`Track`] and the new observation.
//!
//! | detector | fires when (the drone being in flight: above `airborne_m`) | reason |
//! |---|---|---|
//! | `mode` | HEARTBEAT `custom_mode` switches into a failsafe mode (ArduCopter RTL 6, LAND 9, SMART_RTL 21) | [`reason::MODE`] |
//! | `disarm` | HEARTBEAT loses `MAV_MODE_FLAG_SAFETY_ARMED` after being armed (motor stop) | [`reason::DISARM`] |
//! | `status` | HEARTBEAT `system_status` is `MAV_STATE_CRITICAL` or `MAV_STATE_EMERGENCY` | [`reason::STATUS`] |
//! | `deviation` | `deviation_samples` consecutive fixes farther than `deviation_m` from the show plan at the drone's show time | [`reason::DEVIATION`] |
//! | `freefall` | `freefall_samples` consecutive vertical accelerations (Δv_z/Δt over ≥ 50 ms) below −`freefall_accel` | [`reason::FREEFALL`] |
//! | `silence` | nothing heard for `silence_s` from a drone heard before (checked on the stage tick) | [`reason::SILENCE`] |
//!
//! A drone is detected once; the first detector that fires gives its reason. Within one
//! HEARTBEAT the order is disarm, mode, status.

use nalgebra::{Point3, Vector2, Vector3};
use showguard_shared::config::DetectConfig;
use showguard_shared::ipc::reason;

/// `MAV_MODE_FLAG_SAFETY_ARMED`.
pub const ARMED_FLAG: u8 = 128;
/// `MAV_STATE_CRITICAL`.
pub const STATE_CRITICAL: u8 = 5;
/// `MAV_STATE_EMERGENCY`.
pub const STATE_EMERGENCY: u8 = 6;

/// Everything the intake knows about one drone.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Track {
    /// Monotonic time of the last accepted message, ns.
    pub last_heard_ns: Option<u64>,
    /// Last HEARTBEAT `custom_mode`.
    pub mode: Option<u32>,
    /// Last HEARTBEAT armed flag.
    pub armed: Option<bool>,
    /// Last HEARTBEAT `system_status`.
    pub system_status: Option<u8>,
    /// Last position, stage frame.
    pub p: Option<Point3<f64>>,
    /// Last velocity, stage frame.
    pub v: Vector3<f64>,
    /// Show time of the last fix per position message (GLOBAL_POSITION_INT,
    /// LOCAL_POSITION_NED), ms.
    pub fix_ms: [Option<u32>; 2],
    /// Battery remaining, % (SYS_STATUS), if reported.
    pub battery: Option<i8>,
    /// Flying a ShowGuard plan: exempt from the deviation detector.
    pub planned: bool,
    /// The detection, once failed: reason and monotonic time, ns.
    pub failed: Option<(u8, u64)>,
    /// The drone's WIND reports smoothed over [`crate::intake::WIND_MEAN_S`] (its mean
    /// wind, east and north, m/s), and the monotonic arrival time of the last one, ns.
    pub wind: Option<(Vector2<f64>, u64)>,
    accel_ref: Option<(u32, f64)>,
    freefall_run: u32,
    deviation_ms: Option<u32>,
    deviation_run: u32,
}

impl Track {
    /// Whether the drone is in flight (last fix above `airborne_m`).
    pub fn airborne(&self, cfg: &DetectConfig) -> bool {
        self.p.is_some_and(|p| p.z > cfg.airborne_m)
    }

    /// Forgets the clocks (the drone's show clock went back: a new show or a reboot).
    pub fn reset_clock(&mut self) {
        self.fix_ms = [None; 2];
        self.accel_ref = None;
        self.freefall_run = 0;
        self.deviation_ms = None;
        self.deviation_run = 0;
    }
}

/// `mode`, `disarm`, `status`: a HEARTBEAT with `custom_mode`, armed flag and
/// `system_status`; updates the track and returns the reason if one fires.
pub fn on_heartbeat(cfg: &DetectConfig, t: &mut Track, mode: u32, armed: bool, status: u8) -> Option<u8> {
    let flying = t.airborne(cfg);
    let was_armed = t.armed == Some(true);
    let mode_changed = t.mode != Some(mode);
    t.mode = Some(mode);
    t.armed = Some(armed);
    t.system_status = Some(status);
    if !flying {
        return None;
    }
    if was_armed && !armed {
        return Some(reason::DISARM);
    }
    if mode_changed && cfg.failsafe_modes.contains(&mode) {
        return Some(reason::MODE);
    }
    if status == STATE_CRITICAL || status == STATE_EMERGENCY {
        return Some(reason::STATUS);
    }
    None
}

/// `freefall`, `deviation`: a fix at show time `t_ms` (already checked for staleness);
/// `plan` is where the show (or ShowGuard's plan) wants the drone, `None` when unknown.
pub fn on_fix(
    cfg: &DetectConfig,
    t: &mut Track,
    t_ms: u32,
    p: Point3<f64>,
    v: Vector3<f64>,
    plan: Option<Point3<f64>>,
) -> Option<u8> {
    t.p = Some(p);
    t.v = v;
    let flying = t.airborne(cfg);
    let mut fired = None;
    match t.accel_ref {
        Some((t0, vz0)) if t_ms > t0 => {
            let dt = f64::from(t_ms - t0) / 1e3;
            if dt >= 0.05 {
                let a = (v.z - vz0) / dt;
                if dt > 1.0 {
                    t.freefall_run = 0;
                } else if a < -cfg.freefall_accel {
                    t.freefall_run += 1;
                } else {
                    t.freefall_run = 0;
                }
                t.accel_ref = Some((t_ms, v.z));
            }
        }
        Some(_) => {}
        None => t.accel_ref = Some((t_ms, v.z)),
    }
    if cfg.freefall_accel > 0.0 && flying && t.freefall_run >= cfg.freefall_samples {
        fired = Some(reason::FREEFALL);
    }
    if t.deviation_ms.is_none_or(|d| t_ms > d) {
        t.deviation_ms = Some(t_ms);
        match plan {
            Some(q) if cfg.deviation_m > 0.0 && !t.planned && (p - q).norm() > cfg.deviation_m => {
                t.deviation_run += 1;
            }
            _ => t.deviation_run = 0,
        }
    }
    if fired.is_none() && flying && t.deviation_run >= cfg.deviation_samples {
        fired = Some(reason::DEVIATION);
    }
    fired
}

/// `silence`: checked on the stage's tick.
pub fn on_tick(cfg: &DetectConfig, t: &Track, now_ns: u64) -> Option<u8> {
    let last = t.last_heard_ns?;
    let quiet = now_ns.saturating_sub(last) as f64 / 1e9;
    (cfg.silence_s > 0.0 && t.airborne(cfg) && quiet > cfg.silence_s).then_some(reason::SILENCE)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flying() -> (DetectConfig, Track) {
        let cfg = DetectConfig::default();
        let mut t = Track::default();
        on_fix(
            &cfg,
            &mut t,
            0,
            Point3::new(0.0, 0.0, 30.0),
            Vector3::zeros(),
            None,
        );
        assert_eq!(on_heartbeat(&cfg, &mut t, 4, true, 4), None);
        (cfg, t)
    }

    #[test]
    fn mode_detector_fires_on_a_switch_to_land_or_rtl_in_flight_only() {
        let (cfg, mut t) = flying();
        assert_eq!(
            on_heartbeat(&cfg, &mut t, 5, true, 4),
            None,
            "LOITER is no failsafe"
        );
        assert_eq!(on_heartbeat(&cfg, &mut t, 9, true, 4), Some(reason::MODE));
        let (cfg, mut t) = flying();
        assert_eq!(on_heartbeat(&cfg, &mut t, 6, true, 4), Some(reason::MODE));
        // On the ground: no detection.
        let mut g = Track::default();
        on_fix(
            &cfg,
            &mut g,
            0,
            Point3::new(0.0, 0.0, 0.1),
            Vector3::zeros(),
            None,
        );
        on_heartbeat(&cfg, &mut g, 4, true, 4);
        assert_eq!(on_heartbeat(&cfg, &mut g, 9, true, 4), None);
    }

    #[test]
    fn disarm_detector_fires_when_motors_stop_in_flight() {
        let (cfg, mut t) = flying();
        assert_eq!(on_heartbeat(&cfg, &mut t, 4, false, 4), Some(reason::DISARM));
        // Never armed (heard first disarmed in the air, e.g. a stale vehicle): nothing.
        let mut u = Track::default();
        on_fix(
            &cfg,
            &mut u,
            0,
            Point3::new(0.0, 0.0, 30.0),
            Vector3::zeros(),
            None,
        );
        assert_eq!(on_heartbeat(&cfg, &mut u, 4, false, 4), None);
    }

    #[test]
    fn status_detector_fires_on_critical_and_emergency() {
        for s in [STATE_CRITICAL, STATE_EMERGENCY] {
            let (cfg, mut t) = flying();
            assert_eq!(on_heartbeat(&cfg, &mut t, 4, true, s), Some(reason::STATUS));
        }
        let (cfg, mut t) = flying();
        assert_eq!(on_heartbeat(&cfg, &mut t, 4, true, 3), None, "STANDBY");
    }

    #[test]
    fn deviation_detector_needs_consecutive_far_fixes() {
        let (cfg, mut t) = flying();
        let plan = Some(Point3::new(0.0, 0.0, 30.0));
        let far = Point3::new(4.0, 0.0, 30.0);
        assert_eq!(on_fix(&cfg, &mut t, 100, far, Vector3::zeros(), plan), None);
        // The same fix time again (the other position message): not a second sample.
        assert_eq!(on_fix(&cfg, &mut t, 100, far, Vector3::zeros(), plan), None);
        assert_eq!(
            on_fix(
                &cfg,
                &mut t,
                200,
                Point3::new(1.0, 0.0, 30.0),
                Vector3::zeros(),
                plan
            ),
            None
        );
        assert_eq!(on_fix(&cfg, &mut t, 300, far, Vector3::zeros(), plan), None);
        assert_eq!(
            on_fix(&cfg, &mut t, 400, far, Vector3::zeros(), plan),
            Some(reason::DEVIATION)
        );
        // A drone on a ShowGuard plan is exempt.
        let (cfg, mut t) = flying();
        t.planned = true;
        for k in 1..5 {
            assert_eq!(on_fix(&cfg, &mut t, 100 * k, far, Vector3::zeros(), plan), None);
        }
    }

    #[test]
    fn freefall_detector_sees_minus_g_not_a_show_manoeuvre() {
        let (cfg, mut t) = flying();
        // A show manoeuvre: −4 m/s² (limits.max_accel).
        let mut vz = 0.0;
        for k in 1..10u32 {
            vz -= 0.4;
            let p = Point3::new(0.0, 0.0, 30.0);
            assert_eq!(
                on_fix(&cfg, &mut t, 100 * k, p, Vector3::new(0.0, 0.0, vz), None),
                None
            );
        }
        let (cfg, mut t) = flying();
        let mut fired = None;
        let mut vz = 0.0;
        for k in 1..4u32 {
            vz -= 0.95;
            let p = Point3::new(0.0, 0.0, 30.0 - f64::from(k));
            fired = fired.or(on_fix(&cfg, &mut t, 100 * k, p, Vector3::new(0.0, 0.0, vz), None));
            if k == 1 {
                assert_eq!(fired, None, "one estimate is not enough");
            }
        }
        assert_eq!(fired, Some(reason::FREEFALL));
    }

    #[test]
    fn silence_detector_fires_after_the_timeout() {
        let (cfg, mut t) = flying();
        t.last_heard_ns = Some(1_000_000_000);
        assert_eq!(on_tick(&cfg, &t, 1_900_000_000), None);
        assert_eq!(on_tick(&cfg, &t, 2_100_000_000), Some(reason::SILENCE));
        t.last_heard_ns = None;
        assert_eq!(on_tick(&cfg, &t, 9_000_000_000), None, "never heard");
    }
}
