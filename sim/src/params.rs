//! Calibration constants of the simulator, with their sources in `sim/CALIBRATION.md`.
//!
//! Every constant is a field with a documented default so that experiments can change it
//! from the config without touching code.

use serde::{Deserialize, Serialize};

/// Standard gravity, m/s² (the workspace's one figure).
pub use showguard_shared::G;
/// Air density at sea level, 15 °C (ISA), kg/m³.
pub const RHO: f64 = 1.225;

/// The airframe: mass, drag and thrust of a show drone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Airframe {
    /// Mass, kg.
    pub mass: f64,
    /// Drag coefficient times frontal area, m² (level flight).
    pub cd_area: f64,
    /// Maximum total thrust over weight.
    pub thrust_to_weight: f64,
    /// Maximum tilt of the thrust vector from vertical, radians.
    pub max_tilt: f64,
}

impl Default for Airframe {
    fn default() -> Self {
        Self {
            mass: 0.8,
            cd_area: 0.08,
            thrust_to_weight: 2.0,
            max_tilt: 35f64.to_radians(),
        }
    }
}

impl Airframe {
    /// Quadratic drag constant `k` in `a_drag = −k |v_air| v_air`, 1/m.
    pub fn drag_k(&self) -> f64 {
        0.5 * RHO * self.cd_area / self.mass
    }

    /// Terminal speed of a free fall in still air, m/s.
    pub fn terminal_speed(&self) -> f64 {
        (G / self.drag_k()).sqrt()
    }
}

/// Gains and limits of the position controller that tracks a reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Controller {
    /// Natural frequency of the closed position loop, rad/s.
    pub omega: f64,
    /// Damping ratio.
    pub zeta: f64,
}

impl Default for Controller {
    fn default() -> Self {
        Self {
            omega: 2.0,
            zeta: 1.0,
        }
    }
}

/// ArduPilot Copter failsafe parameters (defaults of Copter 4.x).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArduPilot {
    /// WPNAV_SPEED_DN: LAND first-stage descent (LAND_SPEED_HIGH = 0), m/s.
    pub land_speed_high: f64,
    /// LAND_SPEED: final descent, m/s.
    pub land_speed: f64,
    /// LAND_ALT_LOW: altitude where the final descent starts, m.
    pub land_alt_low: f64,
    /// RTL_ALT: minimum return altitude, m.
    pub rtl_alt: f64,
    /// WPNAV_SPEED (RTL_SPEED = 0): horizontal return speed, m/s.
    pub wpnav_speed: f64,
    /// WPNAV_ACCEL: horizontal acceleration, m/s².
    pub wpnav_accel: f64,
    /// WPNAV_SPEED_UP: climb rate, m/s.
    pub wpnav_speed_up: f64,
    /// WPNAV_ACCEL_Z: vertical acceleration, m/s².
    pub wpnav_accel_z: f64,
    /// RTL_LOIT_TIME: loiter over home before landing, s.
    pub rtl_loit_time: f64,
}

impl Default for ArduPilot {
    fn default() -> Self {
        Self {
            land_speed_high: 1.5,
            land_speed: 0.5,
            land_alt_low: 10.0,
            rtl_alt: 15.0,
            wpnav_speed: 10.0,
            wpnav_accel: 2.5,
            wpnav_speed_up: 2.5,
            wpnav_accel_z: 1.0,
            rtl_loit_time: 5.0,
        }
    }
}

/// Behaviour of a drone whose motors stopped (drop).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tumble {
    /// Relative spread of Cd·A of a tumbling airframe (uniform ±), e.g. 0.3 = ±30 %.
    pub cd_area_spread: f64,
    /// Standard deviation of the tumble-induced lateral acceleration, m/s².
    pub lateral_sigma: f64,
    /// Correlation time of that lateral acceleration, s.
    pub lateral_tau: f64,
}

impl Default for Tumble {
    fn default() -> Self {
        Self {
            cd_area_spread: 0.3,
            lateral_sigma: 1.0,
            lateral_tau: 1.0,
        }
    }
}

/// Wind: a mean horizontal vector plus Ornstein–Uhlenbeck gusts on each axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindParams {
    /// Mean wind (east, north), m/s.
    pub mean: [f64; 2],
    /// Gust standard deviation, m/s (vertical gusts use a third of it).
    pub gust_sigma: f64,
    /// Gust correlation time, s.
    pub gust_tau: f64,
}

impl Default for WindParams {
    fn default() -> Self {
        Self {
            mean: [3.0, 0.0],
            gust_sigma: 1.0,
            gust_tau: 5.0,
        }
    }
}

/// What the base station hears: noisy, delayed poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryParams {
    /// Horizontal position noise (standard deviation), m.
    pub sigma_xy: f64,
    /// Vertical position noise, m.
    pub sigma_z: f64,
    /// Velocity noise, m/s.
    pub sigma_v: f64,
    /// Delay between a pose and its arrival at the base station, s.
    pub delay: f64,
    /// Detection latency after a failure's onset: uniform in `[min, max]`, s.
    pub detection_delay: [f64; 2],
    /// Error of the base station's reading of the mean wind (an anemometer, a weather
    /// service, the autopilots' WIND reports), standard deviation per horizontal axis, m/s:
    /// one draw per flight.
    pub wind_sigma: f64,
}

impl Default for TelemetryParams {
    fn default() -> Self {
        Self {
            sigma_xy: 0.1,
            sigma_z: 0.15,
            sigma_v: 0.1,
            delay: 0.2,
            detection_delay: [0.2, 0.5],
            wind_sigma: 0.5,
        }
    }
}

/// All simulator parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SimParams {
    /// The airframe.
    pub airframe: Airframe,
    /// The position controller.
    pub controller: Controller,
    /// ArduPilot failsafe parameters.
    pub ardupilot: ArduPilot,
    /// Drop behaviour.
    pub tumble: Tumble,
    /// Wind.
    pub wind: WindParams,
    /// Telemetry.
    pub telemetry: TelemetryParams,
    /// Integration sub-steps per grid step.
    pub substeps: Substeps,
}

/// Integration sub-steps per grid step (at least 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Substeps(pub u32);

impl Default for Substeps {
    fn default() -> Self {
        Self(10)
    }
}
