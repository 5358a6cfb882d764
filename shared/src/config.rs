//! The ShowGuard configuration: one TOML file for stage, grid, drone body and show limits.
//!
//! Every field has a default, embedded in the binary; a file only needs the keys it
//! changes. Unknown keys are an error, so that a typo does not silently fall back to a
//! default.

use crate::footprint::Body;
use crate::grid::{GridSpec, Stage};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Limits a show must respect (defaults of show software such as Skybrush Studio).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShowLimits {
    /// Minimum distance between two drones, metres.
    pub min_spacing: f64,
    /// Maximum horizontal speed, m/s.
    pub max_speed_xy: f64,
    /// Maximum vertical speed (up or down), m/s.
    pub max_speed_z: f64,
    /// Maximum acceleration, m/s².
    pub max_accel: f64,
    /// Lowest altitude while performing (between reaching it after take-off and leaving it
    /// to land), metres.
    pub min_altitude: f64,
    /// Highest altitude, metres.
    pub max_altitude: f64,
}

impl Default for ShowLimits {
    fn default() -> Self {
        Self {
            min_spacing: 2.0,
            max_speed_xy: 8.0,
            max_speed_z: 2.0,
            max_accel: 4.0,
            min_altitude: 20.0,
            max_altitude: 120.0,
        }
    }
}

/// Where the show is flown: an explicit stage box, or one derived from the show.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// Min corner `[x, y, z]` (ENU metres); with `max`, overrides the derived stage.
    pub min: Option<[f64; 3]>,
    /// Max corner `[x, y, z]` (ENU metres).
    pub max: Option<[f64; 3]>,
    /// Margin added around the show's trajectories when the stage is derived, metres.
    pub margin: f64,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            min: None,
            max: None,
            margin: 10.0,
        }
    }
}

/// The predictors `pipeline.predictor` may name.
pub const PREDICTORS: [&str; 3] = ["ballistic", "cv", "learned"];

/// What the pipeline's stages run on: the show, the simulated incident, prediction sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Show file (`.skyc` or `.sgshow`); absent = the built-in generated show.
    pub show: Option<std::path::PathBuf>,
    /// Visible drones of the built-in show.
    pub drones: usize,
    /// Hidden spares of the built-in show; absent = 5 % of `drones`, rounded up.
    pub spares: Option<usize>,
    /// Seed of the built-in show.
    pub show_seed: u64,
    /// Fleet source of the telemetry stage: `sim` (the simulator in real time) or
    /// `mavlink` (MAVLink 2 over UDP, see [`TelemetryConfig`]).
    pub source: String,
    /// Real-time factor of the simulated fleet (2 = twice as fast as real time).
    pub speed: f64,
    /// Drones failing in the simulated incident.
    pub fallen: usize,
    /// Seed of the simulated incident.
    pub scenario_seed: u64,
    /// Clustered (true) or uniform (false) failures.
    pub clustered: bool,
    /// After an incident is over, start the next one (seed + 1).
    pub repeat: bool,
    /// Seconds flown before the first onset.
    pub lead_in_s: f64,
    /// Predictor of the predictor stage: `ballistic`, `cv` or `learned` (the Social
    /// Attention network of `pipeline.model`).
    pub predictor: String,
    /// Weights of the learned predictor: `builtin` (the model shipped in the binary) or
    /// the path of a model manifest (`.toml`, or its directory) written by `showguard train`.
    pub model: String,
    /// When the learned model cannot be loaded: fall back to the ballistic baseline with a
    /// warning (true) or fail the stage (false).
    pub model_fallback: bool,
    /// Scale of the learned predictor's sampling noise: each rollout stride draws
    /// `μ + sigma_scale · σ · ε` from the network's Gaussian (1 = as trained). In `(0, 10]`.
    pub sigma_scale: f64,
    /// Rollouts per fallen drone.
    pub rollouts: usize,
    /// Prediction horizon, seconds.
    pub horizon_s: f64,
    /// Steps of the pose window of an incident.
    pub window_steps: usize,
    /// Neighbours within this radius go with a fallen drone's window, metres.
    pub neighbour_radius: f64,
    /// Slice capacities of the messages.
    pub capacity: crate::ipc::Capacity,
}

impl PipelineConfig {
    /// The learned predictor's manifest path, or `None` for the shipped model
    /// (`model = "builtin"`).
    pub fn model_path(&self) -> Option<&std::path::Path> {
        (self.model != "builtin").then(|| std::path::Path::new(&self.model))
    }
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            show: None,
            drones: 500,
            spares: None,
            show_seed: 1,
            source: "sim".into(),
            speed: 1.0,
            fallen: 40,
            scenario_seed: 1,
            clustered: true,
            repeat: true,
            lead_in_s: 5.0,
            predictor: "learned".into(),
            model: "builtin".into(),
            model_fallback: false,
            sigma_scale: 1.0,
            rollouts: 64,
            horizon_s: 20.0,
            window_steps: 20,
            neighbour_radius: 10.0,
            capacity: crate::ipc::Capacity::default(),
        }
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The stage box.
    pub stage: StageConfig,
    /// Cell edge and time step.
    pub grid: GridSpec,
    /// The drone body.
    pub drone: Body,
    /// Show limits.
    pub limits: ShowLimits,
    /// The pipeline's inputs and sizes.
    pub pipeline: PipelineConfig,
    /// The telemetry stage's MAVLink intake and failure detectors.
    pub telemetry: TelemetryConfig,
    /// The fusion stage's hit zone.
    pub fusion: FusionConfig,
    /// The planner stage's RRT-DAG and merge.
    pub planner: PlannerConfig,
    /// The recovery stage's assignment and transits.
    pub recovery: RecoveryConfig,
    /// How the drones keep up with their show in the wind (the lag transits keep clear of).
    pub tracking: TrackingConfig,
}

/// The airframe numbers of the tracking model ([`crate::tracking`]): where the show asks
/// for more than the drones' tilt gives against drag and wind, they fall behind it, and
/// the recovery transits keep clear of where they may be. The defaults are the simulated
/// airframe's (`sim/CALIBRATION.md`); set those of your drones (ArduPilot `ANGLE_MAX`, the
/// top level speed in still air).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingConfig {
    /// Whether transits keep clear of the modelled lag (off: of the show's nominal
    /// positions only).
    pub enabled: bool,
    /// Largest tilt, degrees (ArduPilot `ANGLE_MAX` / 100).
    pub max_tilt_deg: f64,
    /// Top level-flight airspeed, m/s.
    pub max_airspeed: f64,
    /// Natural frequency of the position loop, rad/s.
    pub bandwidth: f64,
    /// Headwind gust assumed on top of the wind reading, m/s.
    pub gust: f64,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            max_tilt_deg: 35.0,
            max_airspeed: 10.0,
            bandwidth: 2.0,
            gust: 2.0,
        }
    }
}

impl TrackingConfig {
    /// The model in the mean wind `wind` (east, north), m/s; `None` when switched off.
    pub fn model(&self, wind: [f64; 2]) -> Option<crate::tracking::TrackingModel> {
        self.enabled.then(|| crate::tracking::TrackingModel {
            wind: nalgebra::Vector2::new(wind[0], wind[1]),
            max_tilt: self.max_tilt_deg.to_radians(),
            max_airspeed: self.max_airspeed,
            bandwidth: self.bandwidth,
            thrust_to_weight: 2.0,
            gust: self.gust,
        })
    }
}

/// The fusion stage: which tiles make the hit zone (and so who moves).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// Tiles with combined `Pr` above this are in the hit zone: the drones in it at `t0`
    /// are evacuated, those whose show path enters it before `t_end` detoured, and the
    /// parking space keeps out of it. 0 (the default) moves a drone for any rollout that
    /// may meet it; above 0 keeps more of the show flying at the price of more hits (the
    /// planners still weigh every tile's risk). In `[0, 1)`.
    pub hit_threshold: f64,
    /// Metres added to the body radius of each rollout's footprint: a rollout then counts
    /// for the tiles within `radius + rollout_margin` of it. The rollouts are samples; a
    /// true path that runs between them lies in none of their footprints, and the planner
    /// would take its tiles for safe. 0 = the body alone. In `[0, 3]`.
    pub rollout_margin: f64,
}

/// The recovery stage: which assignment, and the transits' budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoveryConfig {
    /// `bottleneck` (the product: earliest full recovery), `greedy` (nearest spare, the
    /// baseline) or `off` (no recovery).
    pub assigner: String,
    /// Longest transit to a rendezvous, s.
    pub max_transit_s: f64,
    /// How much later than its earliest rendezvous a transit may arrive to avoid a
    /// conflict, s.
    pub retime_s: f64,
    /// Head start of the plan, wall-clock seconds: the plan starts this long (or twice the
    /// last planning time, if longer) after the fleet snapshot it is made from (covers
    /// planning and transport).
    pub lead_s: f64,
    /// Top horizontal speed of a transit, m/s (capped by `limits.max_speed_xy`). A transit
    /// is the longest fast flight of the show, often into the wind: at the show's own top
    /// speed a drone flying one into a headwind runs out of tilt and falls behind its plan.
    /// The default leaves the simulated airframe of `sim/CALIBRATION.md` (top level
    /// airspeed √(g tan 35° / k) ≈ 10.6 m/s) room for a 4 m/s headwind and the
    /// controller's corrections.
    pub transit_speed_xy: f64,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        Self {
            assigner: "bottleneck".into(),
            max_transit_s: 60.0,
            retime_s: 3.0,
            lead_s: 1.0,
            transit_speed_xy: 5.0,
        }
    }
}

/// The planner stage: which planner, and the RRT-DAG's budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// `rrt-dag` (the product) or `straight-line` (the baseline).
    pub planner: String,
    /// Vertices of each drone's DAG (first attempt; each retry doubles it).
    pub vertex_budget: usize,
    /// A drone's DAG stops growing once it holds a parking path with at least this
    /// `Psafe` (1: only a path of no risk; above 1: never, the whole budget is grown).
    pub stop_at_psafe: f64,
    /// Grid steps per action (one DAG layer).
    pub action_steps: u32,
    /// Attempts per drone before it is reported unplaced.
    pub max_attempts: u32,
    /// Planning threads.
    pub threads: usize,
    /// Drones planned against the same table in one round of the merge: the threads take
    /// them one at a time, so a slow DAG does not keep the other threads idle; a plan that
    /// meets one accepted earlier in the round is made again in the next.
    pub batch: usize,
    /// Weight α of each drone in the score `Σ α Psafe`.
    pub alpha: f64,
    /// A parking spot must stay clear of the drones that keep flying for this long after
    /// `t_end` too, s: the show goes on around parked drones, and the recovery needs time
    /// before it can move one.
    pub hold_margin_s: f64,
    /// Head start of a plan in the pipeline, wall-clock seconds: the planner stage starts
    /// each plan at the step the fleet will have reached this long (or 1.25 × the slowest
    /// of its last few calls, if longer) after the occupancy arrived, so that the plan is
    /// out before the fleet gets there and the drones take it over without a jump.
    pub lead_s: f64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            planner: "rrt-dag".into(),
            vertex_budget: 250,
            stop_at_psafe: 0.999,
            action_steps: 5,
            max_attempts: 3,
            threads: 2,
            batch: 8,
            alpha: 1.0,
            hold_margin_s: 5.0,
            lead_s: 0.2,
        }
    }
}

/// A geographic point: the origin of the stage frame for MAVLink positions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeoPoint {
    /// Latitude, degrees (WGS84).
    pub lat_deg: f64,
    /// Longitude, degrees (WGS84).
    pub lon_deg: f64,
    /// Altitude above mean sea level of the stage's ground (z = 0), metres.
    pub alt_m: f64,
}

/// One explicit entry of the MAVLink address → show drone mapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DroneLink {
    /// The show drone (index).
    pub drone: u32,
    /// The link: index into `telemetry.listen`.
    pub link: usize,
    /// MAVLink system id (1–255).
    pub sysid: u8,
    /// MAVLink component id.
    pub compid: u8,
}

/// Thresholds of the named failure detectors (0 disables the detectors that say so).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectConfig {
    /// ArduCopter `custom_mode`s that count as a failsafe (`mode` detector): RTL 6, LAND 9,
    /// SMART_RTL 21.
    pub failsafe_modes: Vec<u32>,
    /// A drone is in flight above this height (m, stage frame).
    pub airborne_m: f64,
    /// `deviation`: distance from the show plan beyond which a drone has failed, m (0 = off).
    pub deviation_m: f64,
    /// `deviation`: consecutive position samples beyond the distance.
    pub deviation_samples: u32,
    /// `freefall`: downward acceleration (m/s², positive) at which a drone is falling
    /// (gravity is 9.81; a show accelerates at most `limits.max_accel`); 0 = off.
    pub freefall_accel: f64,
    /// `freefall`: consecutive acceleration estimates beyond the threshold.
    pub freefall_samples: u32,
    /// `silence`: seconds without any message from a drone heard before (0 = off).
    pub silence_s: f64,
    /// Positions farther than this from the origin are absurd (counted, dropped), m.
    pub max_range_m: f64,
    /// Speeds above this are absurd (counted, dropped), m/s.
    pub max_speed: f64,
}

impl Default for DetectConfig {
    fn default() -> Self {
        Self {
            failsafe_modes: vec![6, 9, 21],
            airborne_m: 1.0,
            deviation_m: 3.0,
            deviation_samples: 2,
            freefall_accel: 7.0,
            freefall_samples: 2,
            silence_s: 1.0,
            max_range_m: 5000.0,
            max_speed: 60.0,
        }
    }
}

/// The telemetry stage's MAVLink 2 intake (`pipeline.source = "mavlink"`), shared with the
/// fleet emulator (`showguard sim fleet`).
///
/// Drone `i` is, by default, system id `1 + i % sysids_per_link` with component id
/// `compid` on link `i / sysids_per_link` (link `k` = the `k`-th `listen` address); `map`
/// entries override single drones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// UDP addresses to listen on, `udp:host:port`, one per link.
    pub listen: Vec<String>,
    /// System ids per link in the default mapping (1–255).
    pub sysids_per_link: u32,
    /// Component id of the autopilots in the default mapping.
    pub compid: u8,
    /// Explicit (link, sysid, compid) → drone entries, overriding the default mapping.
    pub map: Vec<DroneLink>,
    /// Origin of the stage frame; absent = the show's geographic origin, else 22.2855 N,
    /// 114.1577 E, 0 m.
    pub origin: Option<GeoPoint>,
    /// Socket receive buffer requested per link, bytes.
    pub recv_buffer_bytes: usize,
    /// MAVLink 2 signing secret key, 64 hex digits; when set, unsigned, wrongly signed and
    /// replayed packets are dropped.
    pub signing_key: Option<String>,
    /// The failure detectors.
    pub detect: DetectConfig,
    /// The mean wind at the show (east, north), m/s, as the operator reads it (anemometer,
    /// weather service): handed to the predictor with every incident (the learned model
    /// reads it; a falling or GPS-less drone drifts with the wind).
    pub wind: [f64; 2],
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            listen: vec!["udp:127.0.0.1:14550".into()],
            sysids_per_link: 250,
            compid: 1,
            map: Vec::new(),
            origin: None,
            recv_buffer_bytes: 8 << 20,
            signing_key: None,
            detect: DetectConfig::default(),
            wind: [0.0, 0.0],
        }
    }
}

impl TelemetryConfig {
    /// The socket addresses of `listen` (`udp:` prefix optional).
    pub fn listen_addrs(&self) -> Result<Vec<std::net::SocketAddr>, String> {
        self.listen.iter().map(|a| parse_udp(a)).collect()
    }

    /// The signing key, if one is configured.
    pub fn signing_key_bytes(&self) -> Result<Option<[u8; 32]>, String> {
        let Some(hex) = &self.signing_key else {
            return Ok(None);
        };
        let hex = hex.trim();
        if hex.len() != 64 || !hex.is_ascii() {
            return Err("must be 64 hex digits (32 bytes)".into());
        }
        let mut key = [0u8; 32];
        for (i, b) in key.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|_| "not a hex digit".to_string())?;
        }
        Ok(Some(key))
    }
}

/// The strongest mean wind `telemetry.wind` may give, m/s (no show flies in it; a larger
/// figure is a typo).
pub const MAX_WIND_SPEED: f64 = 60.0;

/// Parses `udp:host:port` (or `host:port`) into a socket address.
pub fn parse_udp(s: &str) -> Result<std::net::SocketAddr, String> {
    use std::net::ToSocketAddrs;
    let rest = s.strip_prefix("udp:").unwrap_or(s);
    rest.to_socket_addrs()
        .map_err(|e| format!("{s}: {e}"))?
        .next()
        .ok_or_else(|| format!("{s}: no address"))
}

/// Errors loading or checking a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown keys or wrong types.
    #[error("config {origin}: {message}")]
    Parse {
        /// The file (or "text").
        origin: String,
        /// The parser's message, naming the key.
        message: String,
    },
    /// A value out of its range.
    #[error("config {origin}: `{key}` = {value}: {reason}")]
    Invalid {
        /// The file (or "text").
        origin: String,
        /// The key.
        key: &'static str,
        /// The value.
        value: String,
        /// What is wrong.
        reason: &'static str,
    },
}

impl Config {
    /// Parses a TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        cfg.check(origin)?;
        Ok(cfg)
    }

    /// Loads a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The effective configuration as TOML.
    pub fn to_toml(&self) -> String {
        // Serialising plain structs of numbers and options cannot fail.
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// The explicit stage, if the config gives one.
    pub fn stage(&self) -> Result<Option<Stage>, ConfigError> {
        match (self.stage.min, self.stage.max) {
            (Some(min), Some(max)) => Stage::new(min, max).map(Some).map_err(|_| ConfigError::Invalid {
                origin: "config".into(),
                key: "stage.max",
                value: format!("{max:?}"),
                reason: "must be above stage.min on every axis",
            }),
            (None, None) => Ok(None),
            _ => Err(ConfigError::Invalid {
                origin: "config".into(),
                key: "stage.min",
                value: "(only one corner)".into(),
                reason: "give both stage.min and stage.max, or neither",
            }),
        }
    }

    fn check(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &'static str, value: String, reason: &'static str| ConfigError::Invalid {
            origin: origin.into(),
            key,
            value,
            reason,
        };
        let positive: [(&'static str, f64); 11] = [
            ("tracking.max_airspeed", self.tracking.max_airspeed),
            ("tracking.bandwidth", self.tracking.bandwidth),
            ("grid.cell", self.grid.cell),
            ("grid.dt", self.grid.dt),
            ("drone.radius", self.drone.radius),
            ("limits.min_spacing", self.limits.min_spacing),
            ("limits.max_speed_xy", self.limits.max_speed_xy),
            ("limits.max_speed_z", self.limits.max_speed_z),
            ("limits.max_accel", self.limits.max_accel),
            ("limits.max_altitude", self.limits.max_altitude),
            ("stage.margin", self.stage.margin + 1.0),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(key, v.to_string(), "must be a positive finite number"));
            }
        }
        let tr = &self.tracking;
        if !(tr.max_tilt_deg > 0.0 && tr.max_tilt_deg < 90.0) {
            return Err(bad(
                "tracking.max_tilt_deg",
                tr.max_tilt_deg.to_string(),
                "must be between 0 and 90 degrees",
            ));
        }
        if !(tr.gust.is_finite() && (0.0..=MAX_WIND_SPEED).contains(&tr.gust)) {
            return Err(bad(
                "tracking.gust",
                tr.gust.to_string(),
                "must be between 0 and 60 m/s",
            ));
        }
        if !(self.limits.min_altitude >= 0.0 && self.limits.min_altitude < self.limits.max_altitude) {
            return Err(bad(
                "limits.min_altitude",
                self.limits.min_altitude.to_string(),
                "must be ≥ 0 and below limits.max_altitude",
            ));
        }
        let p = &self.pipeline;
        if !(p.speed.is_finite() && p.speed > 0.0) {
            return Err(bad(
                "pipeline.speed",
                p.speed.to_string(),
                "must be a positive finite number",
            ));
        }
        if p.model.trim().is_empty() {
            return Err(bad(
                "pipeline.model",
                format!("{:?}", p.model),
                "must be `builtin` or the path of a model manifest",
            ));
        }
        if !PREDICTORS.contains(&p.predictor.as_str()) {
            return Err(bad(
                "pipeline.predictor",
                p.predictor.clone(),
                "must be `ballistic`, `cv` or `learned`",
            ));
        }
        let pl = &self.planner;
        if !matches!(pl.planner.as_str(), "rrt-dag" | "straight-line") {
            return Err(bad(
                "planner.planner",
                pl.planner.clone(),
                "must be `rrt-dag` or `straight-line`",
            ));
        }
        if pl.vertex_budget < 10 || pl.vertex_budget > 100_000 {
            return Err(bad(
                "planner.vertex_budget",
                pl.vertex_budget.to_string(),
                "must be 10..=100000",
            ));
        }
        if !(pl.stop_at_psafe > 0.0 && pl.stop_at_psafe.is_finite()) {
            return Err(bad(
                "planner.stop_at_psafe",
                pl.stop_at_psafe.to_string(),
                "must be a number above 0 (1: stop only at a risk-free path; above 1: never stop early)",
            ));
        }
        if pl.action_steps == 0 || pl.action_steps > 50 {
            return Err(bad(
                "planner.action_steps",
                pl.action_steps.to_string(),
                "must be 1..=50",
            ));
        }
        if pl.max_attempts == 0 || pl.max_attempts > 8 {
            return Err(bad(
                "planner.max_attempts",
                pl.max_attempts.to_string(),
                "must be 1..=8",
            ));
        }
        if pl.threads == 0 || pl.threads > 64 {
            return Err(bad("planner.threads", pl.threads.to_string(), "must be 1..=64"));
        }
        if pl.batch == 0 || pl.batch > 256 {
            return Err(bad("planner.batch", pl.batch.to_string(), "must be 1..=256"));
        }
        if !(pl.alpha.is_finite() && pl.alpha > 0.0) {
            return Err(bad(
                "planner.alpha",
                pl.alpha.to_string(),
                "must be a positive number",
            ));
        }
        if !(pl.hold_margin_s.is_finite() && (0.0..=600.0).contains(&pl.hold_margin_s)) {
            return Err(bad(
                "planner.hold_margin_s",
                pl.hold_margin_s.to_string(),
                "must be between 0 and 600 seconds",
            ));
        }
        if !(pl.lead_s.is_finite() && (0.0..=60.0).contains(&pl.lead_s)) {
            return Err(bad(
                "planner.lead_s",
                pl.lead_s.to_string(),
                "must be between 0 and 60 seconds",
            ));
        }
        let c = self.drone.clearance;
        if !(c.is_finite() && (0.0..=1.0).contains(&c)) {
            return Err(bad(
                "drone.clearance",
                c.to_string(),
                "must be between 0 and 1 metre",
            ));
        }
        let th = self.fusion.hit_threshold;
        if !(th.is_finite() && (0.0..1.0).contains(&th)) {
            return Err(bad(
                "fusion.hit_threshold",
                th.to_string(),
                "must be at least 0 and below 1 (a probability)",
            ));
        }
        let ss = self.pipeline.sigma_scale;
        if !(ss.is_finite() && ss > 0.0 && ss <= 10.0) {
            return Err(bad(
                "pipeline.sigma_scale",
                ss.to_string(),
                "must be above 0 and at most 10",
            ));
        }
        let m = self.fusion.rollout_margin;
        if !(m.is_finite() && (0.0..=3.0).contains(&m)) {
            return Err(bad(
                "fusion.rollout_margin",
                m.to_string(),
                "must be between 0 and 3 metres",
            ));
        }
        let rc = &self.recovery;
        if !matches!(rc.assigner.as_str(), "bottleneck" | "greedy" | "off") {
            return Err(bad(
                "recovery.assigner",
                rc.assigner.clone(),
                "must be `bottleneck`, `greedy` or `off`",
            ));
        }
        for (key, v) in [
            ("recovery.max_transit_s", rc.max_transit_s),
            ("recovery.retime_s", rc.retime_s),
            ("recovery.lead_s", rc.lead_s),
        ] {
            if !(v.is_finite() && (0.0..=3600.0).contains(&v)) {
                return Err(bad(key, v.to_string(), "must be between 0 and 3600 seconds"));
            }
        }
        if !(rc.transit_speed_xy.is_finite() && rc.transit_speed_xy > 0.0) {
            return Err(bad(
                "recovery.transit_speed_xy",
                rc.transit_speed_xy.to_string(),
                "must be a speed above 0 m/s",
            ));
        }
        if !matches!(p.source.as_str(), "sim" | "mavlink") {
            return Err(bad(
                "pipeline.source",
                p.source.clone(),
                "must be `sim` or `mavlink`",
            ));
        }
        self.check_telemetry(origin)?;
        if p.fallen == 0 || p.fallen > crate::ipc::MAX_FALLEN || p.fallen > p.capacity.max_fallen {
            return Err(bad(
                "pipeline.fallen",
                p.fallen.to_string(),
                "must be between 1 and the fallen capacity (≤ 128)",
            ));
        }
        if p.rollouts == 0 || p.rollouts > p.capacity.max_rollouts || p.window_steps == 0 {
            return Err(bad(
                "pipeline.rollouts",
                p.rollouts.to_string(),
                "must be between 1 and pipeline.capacity.max_rollouts",
            ));
        }
        self.stage().map_err(|e| match e {
            ConfigError::Invalid {
                key, value, reason, ..
            } => ConfigError::Invalid {
                origin: origin.into(),
                key,
                value,
                reason,
            },
            other => other,
        })?;
        Ok(())
    }
}

impl Config {
    fn check_telemetry(&self, origin: &str) -> Result<(), ConfigError> {
        let t = &self.telemetry;
        let bad = |key: &'static str, value: String, reason: &'static str| ConfigError::Invalid {
            origin: origin.into(),
            key,
            value,
            reason,
        };
        if t.listen.is_empty() {
            return Err(bad(
                "telemetry.listen",
                "[]".into(),
                "give at least one `udp:host:port`",
            ));
        }
        if let Err(e) = t.listen_addrs() {
            return Err(bad("telemetry.listen", e, "must be `udp:host:port`"));
        }
        if !(1..=255).contains(&t.sysids_per_link) {
            return Err(bad(
                "telemetry.sysids_per_link",
                t.sysids_per_link.to_string(),
                "must be between 1 and 255",
            ));
        }
        if t.signing_key_bytes().is_err() {
            return Err(bad(
                "telemetry.signing_key",
                "(hidden)".into(),
                "must be 64 hex digits (32 bytes)",
            ));
        }
        let mut seen = std::collections::HashSet::new();
        for m in &t.map {
            if m.link >= t.listen.len() || m.sysid == 0 {
                return Err(bad(
                    "telemetry.map",
                    format!("{m:?}"),
                    "link must index telemetry.listen and sysid must be 1–255",
                ));
            }
            if !seen.insert((m.link, m.sysid, m.compid)) {
                return Err(bad(
                    "telemetry.map",
                    format!("{m:?}"),
                    "(link, sysid, compid) given twice",
                ));
            }
        }
        if let Some(o) = t.origin
            && !(o.lat_deg.abs() <= 90.0 && o.lon_deg.abs() <= 180.0 && o.alt_m.is_finite())
        {
            return Err(bad(
                "telemetry.origin",
                format!("{o:?}"),
                "latitude ±90°, longitude ±180°",
            ));
        }
        let [we, wn] = t.wind;
        if !(we.is_finite() && wn.is_finite() && we.hypot(wn) <= MAX_WIND_SPEED) {
            return Err(bad(
                "telemetry.wind",
                format!("{:?}", t.wind),
                "must be [east, north] in m/s, at most 60 m/s",
            ));
        }
        let d = &t.detect;
        let non_negative: [(&'static str, f64); 5] = [
            ("telemetry.detect.airborne_m", d.airborne_m),
            ("telemetry.detect.deviation_m", d.deviation_m),
            ("telemetry.detect.freefall_accel", d.freefall_accel),
            ("telemetry.detect.silence_s", d.silence_s),
            ("telemetry.detect.max_range_m", d.max_range_m - 1.0),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(key, v.to_string(), "must be a finite number ≥ 0"));
            }
        }
        if !(d.max_speed.is_finite() && d.max_speed > 0.0) {
            return Err(bad(
                "telemetry.detect.max_speed",
                d.max_speed.to_string(),
                "must be a positive finite number",
            ));
        }
        if d.deviation_samples == 0 || d.freefall_samples == 0 {
            return Err(bad(
                "telemetry.detect.deviation_samples",
                format!("{}/{}", d.deviation_samples, d.freefall_samples),
                "deviation_samples and freefall_samples must be ≥ 1",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn telemetry_section_checks_name_the_key() {
        let c = Config::from_toml(
            "[pipeline]\nsource = \"mavlink\"\n[telemetry]\nlisten = [\"udp:127.0.0.1:14550\", \"udp:127.0.0.1:14551\"]\n\
             signing_key = \"000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f\"\n\
             [telemetry.detect]\ndeviation_m = 0.0\n",
            "t.toml",
        )
        .unwrap();
        assert_eq!(c.telemetry.listen_addrs().unwrap().len(), 2);
        assert_eq!(c.telemetry.signing_key_bytes().unwrap().unwrap()[31], 0x1f);
        for (text, key) in [
            ("[telemetry]\nlisten = [\"nonsense\"]\n", "telemetry.listen"),
            ("[telemetry]\nsigning_key = \"abc\"\n", "telemetry.signing_key"),
            ("[telemetry]\nsysids_per_link = 0\n", "telemetry.sysids_per_link"),
            (
                "[telemetry.detect]\nsilence_s = -1.0\n",
                "telemetry.detect.silence_s",
            ),
            (
                "[[telemetry.map]]\ndrone = 1\nlink = 3\nsysid = 1\ncompid = 1\n",
                "telemetry.map",
            ),
            ("[telemetry.detect]\nfreefal = 1.0\n", "freefal"),
            ("[telemetry]\nwind = [100.0, 0.0]\n", "telemetry.wind"),
            ("[telemetry]\nwind = [3.0]\n", "wind"),
            ("[tracking]\nmax_tilt_deg = 90.0\n", "tracking.max_tilt_deg"),
            ("[tracking]\nmax_airspeed = 0.0\n", "tracking.max_airspeed"),
            ("[tracking]\ngust = -1.0\n", "tracking.gust"),
        ] {
            let e = Config::from_toml(text, "t.toml").unwrap_err().to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn defaults_round_trip_through_toml() {
        let c = Config::default();
        let back = Config::from_toml(&c.to_toml(), "text").unwrap();
        assert_eq!(c, back);
    }

    #[test]
    fn pipeline_spares_sets_the_hidden_drones_of_the_built_in_show() {
        let c = Config::from_toml("[pipeline]\ndrones = 40\nspares = 7\n", "p.toml").unwrap();
        assert_eq!(c.pipeline.spares, Some(7));
        let show = crate::showfile::pipeline_show(&c).unwrap();
        assert_eq!((show.drones().len(), show.hidden_count()), (47, 7));
        // Absent: 5 % of the drones, rounded up.
        let c = Config::from_toml("[pipeline]\ndrones = 40\n", "p.toml").unwrap();
        assert_eq!(crate::showfile::pipeline_show(&c).unwrap().hidden_count(), 2);
    }

    #[test]
    fn partial_file_keeps_other_defaults() {
        let c = Config::from_toml("[grid]\ncell = 1.0\n", "text").unwrap();
        assert_eq!(c.grid.cell, 1.0);
        assert_eq!(c.grid.dt, 0.1);
        assert_eq!(c.limits, ShowLimits::default());
    }

    #[test]
    fn predictor_keys() {
        let c = Config::from_toml(
            "[pipeline]\npredictor = \"learned\"\nmodel = \"m/x.toml\"\nmodel_fallback = true\n",
            "p.toml",
        )
        .unwrap();
        assert_eq!(
            (c.pipeline.predictor.as_str(), c.pipeline.model.as_str()),
            ("learned", "m/x.toml")
        );
        assert!(c.pipeline.model_fallback);
        assert_eq!(Config::default().pipeline.model, "builtin");
        let e = Config::from_toml("[pipeline]\npredictor = \"lstm\"\n", "p.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("pipeline.predictor") && e.contains("learned"), "{e}");
        let e = Config::from_toml("[pipeline]\nmodel = \"\"\n", "p.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("pipeline.model"), "{e}");
    }

    #[test]
    fn errors_name_the_key() {
        let e = Config::from_toml("[grid]\ncel = 1.0\n", "a.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cel") && e.contains("a.toml"), "{e}");
        let e = Config::from_toml("[drone]\nclearance = 3.0\n", "b.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("drone.clearance"), "{e}");
        let e = Config::from_toml("[drone]\nradius = -1.0\n", "b.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("drone.radius"), "{e}");
        let e = Config::from_toml("[stage]\nmin = [0.0, 0.0, 0.0]\n", "c.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("stage.min"), "{e}");
        for bad in ["1.0", "-0.1", "nan"] {
            let e = Config::from_toml(&format!("[fusion]\nhit_threshold = {bad}\n"), "d.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("fusion.hit_threshold") && e.contains("d.toml"), "{e}");
        }
        let c = Config::from_toml("[fusion]\nhit_threshold = 0.02\n", "d.toml").unwrap();
        assert_eq!(c.fusion.hit_threshold, 0.02);
        for bad in ["3.5", "-0.1", "nan"] {
            let e = Config::from_toml(&format!("[fusion]\nrollout_margin = {bad}\n"), "d.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("fusion.rollout_margin") && e.contains("d.toml"), "{e}");
        }
        for bad in ["0", "-1", "11", "inf"] {
            let e = Config::from_toml(&format!("[pipeline]\nsigma_scale = {bad}\n"), "e.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("pipeline.sigma_scale") && e.contains("e.toml"), "{e}");
        }
        let c = Config::from_toml("[fusion]\nrollout_margin = 0.5\n", "d.toml").unwrap();
        assert_eq!(c.fusion.rollout_margin, 0.5);
        for bad in ["0", "257"] {
            let e = Config::from_toml(&format!("[planner]\nbatch = {bad}\n"), "f.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("planner.batch") && e.contains("f.toml"), "{e}");
        }
        assert_eq!(
            Config::from_toml("[planner]\nbatch = 1\n", "f.toml")
                .unwrap()
                .planner
                .batch,
            1
        );
        assert_eq!(Config::default().planner.batch, 8);
        for bad in ["-0.1", "61", "nan"] {
            let e = Config::from_toml(&format!("[planner]\nlead_s = {bad}\n"), "f.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("planner.lead_s") && e.contains("f.toml"), "{e}");
        }
        for bad in ["0.0", "-2.0", "inf"] {
            let e = Config::from_toml(&format!("[recovery]\ntransit_speed_xy = {bad}\n"), "e.toml")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("recovery.transit_speed_xy") && e.contains("e.toml"),
                "{e}"
            );
        }
    }
}
