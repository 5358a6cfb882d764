//! The show model: drones, their sampled trajectories and LED colours, formations, and
//! the validation of a show against the limits of show software.

use crate::config::ShowLimits;
use crate::grid::{Grid, GridError, GridSpec, Stage};
use crate::trajectory::{Trajectory, TrajectoryError};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fmt;

/// Identifier of a drone in a show: its index in [`Show::drones`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct DroneId(pub u32);

impl fmt::Display for DroneId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "#{}", self.0)
    }
}

/// An LED colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct Rgb {
    /// Red.
    pub r: u8,
    /// Green.
    pub g: u8,
    /// Blue.
    pub b: u8,
}

impl Rgb {
    /// LEDs off.
    pub const BLACK: Rgb = Rgb { r: 0, g: 0, b: 0 };
    /// Full white.
    pub const WHITE: Rgb = Rgb {
        r: 255,
        g: 255,
        b: 255,
    };

    /// Linear blend: `self` at `s = 0`, `other` at `s = 1`.
    pub fn lerp(self, other: Rgb, s: f64) -> Rgb {
        let m = |a: u8, b: u8| {
            (f64::from(a) + (f64::from(b) - f64::from(a)) * s)
                .round()
                .clamp(0.0, 255.0) as u8
        };
        Rgb {
            r: m(self.r, other.r),
            g: m(self.g, other.g),
            b: m(self.b, other.b),
        }
    }
}

/// One drone of a show.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Drone {
    /// Identifier (index in the show).
    pub id: DroneId,
    /// Name from the show file (or generated).
    pub name: String,
    /// A hidden spare flies with its LEDs off until recovery lights it up.
    pub hidden: bool,
    /// Positions at every step of the show, from step 0.
    pub trajectory: Trajectory,
    /// LED colour at every step (same length as the trajectory).
    pub leds: Vec<Rgb>,
}

impl Drone {
    /// Launch point (first sample).
    pub fn home(&self) -> Point3<f64> {
        self.trajectory.points()[0]
    }

    /// Landing point (last sample).
    pub fn land_at(&self) -> Point3<f64> {
        *self.trajectory.points().last().unwrap_or(&self.home())
    }
}

/// Errors building a show.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShowError {
    /// A show without drones.
    #[error("show has no drones")]
    NoDrones,
    /// A bad time step.
    #[error("show time step {0} s must be positive and finite")]
    BadDt(f64),
    /// A drone's trajectory is broken.
    #[error("drone {name:?}: {source}")]
    Trajectory {
        /// Drone name.
        name: String,
        /// What is wrong.
        source: TrajectoryError,
    },
    /// Two drones share a name.
    #[error("two drones are named {0:?}")]
    DuplicateName(String),
}

/// Where the show's local frame sits on Earth (from a show file's `environment.location`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoOrigin {
    /// Latitude of the local origin, degrees.
    pub lat_deg: f64,
    /// Longitude of the local origin, degrees.
    pub lon_deg: f64,
    /// Altitude of the origin above mean sea level, metres, if known.
    pub amsl_m: Option<f64>,
}

/// A show: drones flying sampled trajectories on a common clock.
///
/// Invariants (established by [`Show::new`]): at least one drone; drone `i` has id `i`;
/// every trajectory starts at step 0 and all have the same length; `leds` has that length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Show {
    name: String,
    dt: f64,
    stage: Stage,
    drones: Vec<Drone>,
    origin: Option<GeoOrigin>,
}

/// Positions of every drone at one time.
#[derive(Debug, Clone, PartialEq)]
pub struct Formation {
    /// Time, seconds.
    pub t: f64,
    /// Position of drone `i` at `t`.
    pub positions: Vec<Point3<f64>>,
}

impl Show {
    /// A show from drones given in order (ids are reassigned to indices). Trajectories that
    /// start later are padded with their first point (waiting on the pad), shorter ones with
    /// their last point (landed); LED programs are padded with their last colour (black if
    /// none).
    pub fn new(
        name: impl Into<String>,
        dt: f64,
        stage: Stage,
        mut drones: Vec<Drone>,
    ) -> Result<Self, ShowError> {
        if drones.is_empty() {
            return Err(ShowError::NoDrones);
        }
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ShowError::BadDt(dt));
        }
        let mut names = std::collections::HashSet::new();
        for d in &drones {
            if !names.insert(d.name.as_str()) {
                return Err(ShowError::DuplicateName(d.name.clone()));
            }
        }
        let end = drones.iter().map(|d| d.trajectory.end_step()).max().unwrap_or(0);
        for (i, d) in drones.iter_mut().enumerate() {
            d.id = DroneId(i as u32);
            let traj = &d.trajectory;
            if traj.start_step() != 0 || traj.end_step() != end {
                let pts = (0..=end).map(|s| traj.at_clamped(s)).collect();
                let start = traj.start_step();
                d.trajectory = Trajectory::new(0, pts).map_err(|source| ShowError::Trajectory {
                    name: d.name.clone(),
                    source,
                })?;
                let first = d.leds.first().copied().unwrap_or(Rgb::BLACK);
                if start > 0 {
                    let mut leds = vec![first; start as usize];
                    leds.append(&mut d.leds);
                    d.leds = leds;
                }
            }
            let last = d.leds.last().copied().unwrap_or(Rgb::BLACK);
            d.leds.resize(end as usize + 1, last);
        }
        Ok(Self {
            name: name.into(),
            dt,
            stage,
            drones,
            origin: None,
        })
    }

    /// The show's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Sampling step, seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The stage the show is flown in.
    pub fn stage(&self) -> &Stage {
        &self.stage
    }

    /// Replaces the stage (e.g. with the one from the config).
    pub fn set_stage(&mut self, stage: Stage) {
        self.stage = stage;
    }

    /// Geographic origin of the local frame, if the show file gives one.
    pub fn origin(&self) -> Option<&GeoOrigin> {
        self.origin.as_ref()
    }

    /// Sets the geographic origin.
    pub fn set_origin(&mut self, origin: Option<GeoOrigin>) {
        self.origin = origin;
    }

    /// The drones, indexed by id.
    pub fn drones(&self) -> &[Drone] {
        &self.drones
    }

    /// A drone by id.
    pub fn drone(&self, id: DroneId) -> Option<&Drone> {
        self.drones.get(id.0 as usize)
    }

    /// Number of samples per trajectory.
    pub fn n_steps(&self) -> usize {
        self.drones[0].trajectory.len()
    }

    /// Duration from the first to the last sample, seconds.
    pub fn duration(&self) -> f64 {
        (self.n_steps() - 1) as f64 * self.dt
    }

    /// Number of hidden spares.
    pub fn hidden_count(&self) -> usize {
        self.drones.iter().filter(|d| d.hidden).count()
    }

    /// Positions of all drones at time `t` (linear between samples, clamped to the show).
    pub fn formation_at(&self, t: f64) -> Formation {
        let x = (t / self.dt).clamp(0.0, (self.n_steps() - 1) as f64);
        let s0 = x.floor() as u32;
        let frac = x - f64::from(s0);
        let positions = self
            .drones
            .iter()
            .map(|d| {
                let a = d.trajectory.at_clamped(s0);
                let b = d.trajectory.at_clamped(s0 + 1);
                a + (b - a) * frac
            })
            .collect();
        Formation { t, positions }
    }

    /// The grid of the show's stage at `spec`. When the stage is too large for one (a
    /// show file whose stage comes from its trajectories, one of them with a broken
    /// keyframe far away), the error names the sample farthest from the show.
    pub fn grid(&self, spec: GridSpec) -> Result<Grid, ShowGridError> {
        Grid::new(self.stage, spec).map_err(|source| {
            let far = matches!(source, GridError::TooManyCells { .. })
                .then(|| self.farthest_sample())
                .flatten()
                .map(Box::new);
            ShowGridError {
                source,
                stage: self.stage,
                far,
            }
        })
    }

    /// The sample farthest from the middle of the show (the per-axis median of the
    /// drones' first positions; a position that is not a number counts as farthest), or
    /// `None` for a show without samples.
    pub fn farthest_sample(&self) -> Option<FarSample> {
        if self.drones.is_empty() {
            return None;
        }
        let mid: [f64; 3] = std::array::from_fn(|ax| {
            let mut v: Vec<f64> = self
                .drones
                .iter()
                .map(|d| d.trajectory.at_clamped(0)[ax])
                .collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        });
        let mid = Point3::from(mid);
        let mut best: Option<FarSample> = None;
        for d in &self.drones {
            for s in d.trajectory.start_step()..=d.trajectory.end_step() {
                let Some(p) = d.trajectory.at(s) else { continue };
                let distance = (p - mid).norm();
                let further = match &best {
                    None => true,
                    Some(b) => distance > b.distance || (distance.is_nan() && !b.distance.is_nan()),
                };
                if further {
                    best = Some(FarSample {
                        drone: d.id,
                        name: d.name.clone(),
                        t: f64::from(s) * self.dt,
                        at: p,
                        distance,
                    });
                }
            }
        }
        best
    }

    /// Checks the show against `limits` inside `stage`; see [`ValidationReport`].
    pub fn validate(&self, limits: &ShowLimits, stage: &Stage) -> ValidationReport {
        validate(self, limits, stage)
    }
}

/// The sample of a show farthest from its middle ([`Show::farthest_sample`]).
#[derive(Debug, Clone, PartialEq)]
pub struct FarSample {
    /// The drone.
    pub drone: DroneId,
    /// Its name.
    pub name: String,
    /// When, s from the show's start.
    pub t: f64,
    /// Where, m.
    pub at: Point3<f64>,
    /// How far from the middle of the show, m.
    pub distance: f64,
}

/// A show whose stage makes no grid ([`Show::grid`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ShowGridError {
    /// Why the grid was refused.
    pub source: GridError,
    /// The show's stage.
    pub stage: Stage,
    /// The sample farthest from the show, when the stage is too large.
    pub far: Option<Box<FarSample>>,
}

impl std::error::Error for ShowGridError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

impl fmt::Display for ShowGridError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (lo, hi) = (self.stage.min(), self.stage.max());
        write!(
            f,
            "the show's stage ({:.0} × {:.0} × {:.0} m) makes no grid: {}",
            hi.x - lo.x,
            hi.y - lo.y,
            hi.z - lo.z,
            self.source
        )?;
        if let Some(far) = &self.far {
            write!(
                f,
                "; drone '{}' ({}) is at ({:.1}, {:.1}, {:.1}) m at t = {:.1} s, {:.0} m from the middle \
                 of the show: a broken keyframe? (`showguard show validate` lists every violation)",
                far.name, far.drone, far.at.x, far.at.y, far.at.z, far.t, far.distance
            )?;
        }
        Ok(())
    }
}

/// What a validation found wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViolationKind {
    /// Two drones closer than the minimum spacing.
    TooClose,
    /// Horizontal speed above the limit.
    HorizontalSpeed,
    /// Vertical speed above the limit.
    VerticalSpeed,
    /// Acceleration above the limit.
    Acceleration,
    /// Outside the stage box.
    OutOfStage,
    /// Above the maximum altitude.
    TooHigh,
    /// Below the minimum altitude between reaching it and leaving it for landing.
    TooLow,
}

/// One violation: a kind, the drone(s), and the time span it lasted (consecutive samples
/// are merged into one violation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Violation {
    /// What is wrong.
    pub kind: ViolationKind,
    /// The drone (or the two drones for [`ViolationKind::TooClose`]).
    pub drones: Vec<DroneId>,
    /// Their names, in the same order.
    pub names: Vec<String>,
    /// First time it happens, seconds.
    pub t_start: f64,
    /// Last time it happens, seconds.
    pub t_end: f64,
    /// Time of the worst value, seconds.
    pub t_worst: f64,
    /// Worst value (distance m, speed m/s, acceleration m/s², altitude m).
    pub worst: f64,
    /// The limit it breaks.
    pub limit: f64,
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let who = self
            .names
            .iter()
            .map(|n| format!("{n:?}"))
            .collect::<Vec<_>>()
            .join(" and ");
        let what = match self.kind {
            ViolationKind::TooClose => format!("{:.2} m apart (min spacing {:.2} m)", self.worst, self.limit),
            ViolationKind::HorizontalSpeed => {
                format!("horizontal speed {:.2} m/s (limit {:.2})", self.worst, self.limit)
            }
            ViolationKind::VerticalSpeed => {
                format!("vertical speed {:.2} m/s (limit {:.2})", self.worst, self.limit)
            }
            ViolationKind::Acceleration => {
                format!("acceleration {:.2} m/s² (limit {:.2})", self.worst, self.limit)
            }
            ViolationKind::OutOfStage => format!("{:.2} m outside the stage", self.worst),
            ViolationKind::TooHigh => format!("altitude {:.2} m (max {:.2})", self.worst, self.limit),
            ViolationKind::TooLow => format!(
                "altitude {:.2} m during the show (min {:.2})",
                self.worst, self.limit
            ),
        };
        write!(
            f,
            "{who}: {what} at t = {:.2} s (from {:.2} s to {:.2} s)",
            self.t_worst, self.t_start, self.t_end
        )
    }
}

/// A value reached by one drone at one time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Extreme {
    /// The drone.
    pub drone: DroneId,
    /// Time, seconds.
    pub t: f64,
    /// The value.
    pub value: f64,
}

/// The closest approach of two drones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosestPair {
    /// First drone.
    pub a: DroneId,
    /// Second drone.
    pub b: DroneId,
    /// Time, seconds.
    pub t: f64,
    /// Distance, metres.
    pub distance: f64,
}

/// The result of [`Show::validate`]: the extreme values and every violation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationReport {
    /// Closest approach of two drones over the whole show (`None` for a single drone, or
    /// when no two drones ever come within [`ValidationReport::search_radius`]).
    pub min_distance: Option<ClosestPair>,
    /// Radius within which the closest pair was searched, metres.
    pub search_radius: f64,
    /// Highest horizontal speed.
    pub max_speed_xy: Option<Extreme>,
    /// Highest vertical speed (up or down).
    pub max_speed_z: Option<Extreme>,
    /// Highest acceleration.
    pub max_accel: Option<Extreme>,
    /// Highest altitude.
    pub max_altitude: Option<Extreme>,
    /// Every violation, by start time.
    pub violations: Vec<Violation>,
}

impl ValidationReport {
    /// Whether the show breaks no limit.
    pub fn is_clean(&self) -> bool {
        self.violations.is_empty()
    }
}

/// Relative slack on the limits so that a show designed exactly at a limit passes.
const SLACK: f64 = 1e-6;

struct Episode {
    start: u32,
    last: u32,
    worst: f64,
    worst_step: u32,
}

/// Merges per-sample violations into time spans.
struct Episodes {
    open: HashMap<(ViolationKind, u32, u32), Episode>,
    done: Vec<((ViolationKind, u32, u32), Episode)>,
}

impl Episodes {
    fn new() -> Self {
        Self {
            open: HashMap::new(),
            done: Vec::new(),
        }
    }

    /// Records a violation at `step`; `worse(a, b)` says whether `a` is worse than `b`.
    fn record(&mut self, key: (ViolationKind, u32, u32), step: u32, value: f64, higher_is_worse: bool) {
        if let Some(ep) = self.open.get_mut(&key) {
            if ep.last + 1 >= step {
                ep.last = step;
                let worse = if higher_is_worse {
                    value > ep.worst
                } else {
                    value < ep.worst
                };
                if worse {
                    ep.worst = value;
                    ep.worst_step = step;
                }
                return;
            }
            if let Some(old) = self.open.remove(&key) {
                self.done.push((key, old));
            }
        }
        self.open.insert(
            key,
            Episode {
                start: step,
                last: step,
                worst: value,
                worst_step: step,
            },
        );
    }

    fn finish(mut self) -> Vec<((ViolationKind, u32, u32), Episode)> {
        self.done.extend(self.open.drain());
        self.done
    }
}

/// A cell list for finding close pairs among points in one pass, reused across steps.
struct CellList {
    origin: Point3<f64>,
    bucket: f64,
    dims: [usize; 3],
    heads: Vec<u32>,
    next: Vec<u32>,
    touched: Vec<usize>,
}

const NONE: u32 = u32::MAX;

impl CellList {
    fn new(stage: &Stage, bucket: f64, n: usize) -> Self {
        let size = stage.size();
        // Bound the table size; points beyond it are clamped into the border buckets,
        // which keeps the search correct (only slower for far-out points).
        let mut bucket = bucket;
        let dims = loop {
            let d = [0, 1, 2].map(|a| ((size[a] / bucket).ceil() as usize).max(1));
            if d[0] * d[1] * d[2] <= 4_000_000 {
                break d;
            }
            bucket *= 1.5;
        };
        Self {
            origin: stage.min(),
            bucket,
            dims,
            heads: vec![NONE; dims[0] * dims[1] * dims[2]],
            next: vec![NONE; n],
            touched: Vec::new(),
        }
    }

    fn coords(&self, p: &Point3<f64>) -> [usize; 3] {
        [0, 1, 2].map(|a| {
            let f = ((p[a] - self.origin[a]) / self.bucket).floor();
            if f.is_nan() {
                0
            } else {
                (f.max(0.0) as usize).min(self.dims[a] - 1)
            }
        })
    }

    fn index(&self, c: [usize; 3]) -> usize {
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    /// Calls `f(i, j, distance)` for every pair closer than the bucket size.
    fn close_pairs(&mut self, pts: &[Point3<f64>], mut f: impl FnMut(usize, usize, f64)) {
        for &b in &self.touched {
            self.heads[b] = NONE;
        }
        self.touched.clear();
        for (i, p) in pts.iter().enumerate() {
            let b = self.index(self.coords(p));
            if self.heads[b] == NONE {
                self.touched.push(b);
            }
            self.next[i] = self.heads[b];
            self.heads[b] = i as u32;
        }
        let r = self.bucket;
        for (i, p) in pts.iter().enumerate() {
            let c = self.coords(p);
            for dz in -1i64..=1 {
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let n = [c[0] as i64 + dx, c[1] as i64 + dy, c[2] as i64 + dz];
                        if (0..3).any(|a| n[a] < 0 || n[a] >= self.dims[a] as i64) {
                            continue;
                        }
                        let mut j = self.heads[self.index(n.map(|v| v as usize))];
                        while j != NONE {
                            let ju = j as usize;
                            if ju > i {
                                let d = (pts[ju] - p).norm();
                                if d < r {
                                    f(i, ju, d);
                                }
                            }
                            j = self.next[ju];
                        }
                    }
                }
            }
        }
    }
}

fn validate(show: &Show, limits: &ShowLimits, stage: &Stage) -> ValidationReport {
    let n = show.drones.len();
    let steps = show.n_steps();
    let dt = show.dt;
    let mut eps = Episodes::new();
    let time = |s: u32| f64::from(s) * dt;
    let over = |v: f64, lim: f64| v > lim * (1.0 + SLACK);

    let mut max_xy: Option<Extreme> = None;
    let mut max_z: Option<Extreme> = None;
    let mut max_acc: Option<Extreme> = None;
    let mut max_alt: Option<Extreme> = None;
    let bump = |slot: &mut Option<Extreme>, drone: DroneId, s: u32, value: f64| {
        if slot.as_ref().is_none_or(|e| value > e.value) {
            *slot = Some(Extreme {
                drone,
                t: time(s),
                value,
            });
        }
    };

    for d in &show.drones {
        let pts = d.trajectory.points();
        let id = d.id.0;
        // The altitude floor applies between the first and last time the drone is at or
        // above it (take-off and landing are below it by nature).
        let first_up = pts
            .iter()
            .position(|p| p.z >= limits.min_altitude * (1.0 - SLACK));
        let last_up = pts
            .iter()
            .rposition(|p| p.z >= limits.min_altitude * (1.0 - SLACK));
        for (s, p) in pts.iter().enumerate() {
            let su = s as u32;
            bump(&mut max_alt, d.id, su, p.z);
            if over(p.z, limits.max_altitude) {
                eps.record((ViolationKind::TooHigh, id, id), su, p.z, true);
            }
            if let (Some(a), Some(b)) = (first_up, last_up)
                && s > a
                && s < b
                && p.z < limits.min_altitude * (1.0 - SLACK)
            {
                eps.record((ViolationKind::TooLow, id, id), su, p.z, false);
            }
            if !stage.contains(p) {
                let lo = stage.min();
                let hi = stage.max();
                let out = (0..3)
                    .map(|a| (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0))
                    .fold(0.0, f64::max);
                eps.record((ViolationKind::OutOfStage, id, id), su, out, true);
            }
            if s + 1 < pts.len() {
                let v = (pts[s + 1] - p) / dt;
                let vxy = v.xy().norm();
                let vz = v.z.abs();
                bump(&mut max_xy, d.id, su, vxy);
                bump(&mut max_z, d.id, su, vz);
                if over(vxy, limits.max_speed_xy) {
                    eps.record((ViolationKind::HorizontalSpeed, id, id), su, vxy, true);
                }
                if over(vz, limits.max_speed_z) {
                    eps.record((ViolationKind::VerticalSpeed, id, id), su, vz, true);
                }
            }
            if s >= 1 && s + 1 < pts.len() {
                let acc = ((pts[s + 1] - p) - (p - pts[s - 1])).norm() / (dt * dt);
                bump(&mut max_acc, d.id, su, acc);
                if over(acc, limits.max_accel) {
                    eps.record((ViolationKind::Acceleration, id, id), su, acc, true);
                }
            }
        }
    }

    // Closest pairs: search within a radius that grows until some pair is found.
    let mut min_distance: Option<ClosestPair> = None;
    let mut radius = (2.0 * limits.min_spacing).max(1.0);
    if n >= 2 {
        let mut pts = vec![Point3::origin(); n];
        for attempt in 0..6 {
            let mut cl = CellList::new(stage, radius, n);
            for s in 0..steps as u32 {
                for (i, d) in show.drones.iter().enumerate() {
                    pts[i] = d.trajectory.at_clamped(s);
                }
                cl.close_pairs(&pts, |i, j, dist| {
                    if min_distance.as_ref().is_none_or(|m| dist < m.distance) {
                        min_distance = Some(ClosestPair {
                            a: DroneId(i as u32),
                            b: DroneId(j as u32),
                            t: time(s),
                            distance: dist,
                        });
                    }
                    if attempt == 0 && dist < limits.min_spacing * (1.0 - SLACK) {
                        eps.record((ViolationKind::TooClose, i as u32, j as u32), s, dist, false);
                    }
                });
            }
            if min_distance.is_some() {
                break;
            }
            radius *= 4.0;
        }
    }

    let name = |id: u32| show.drones[id as usize].name.clone();
    let mut violations: Vec<Violation> = eps
        .finish()
        .into_iter()
        .map(|((kind, a, b), ep)| {
            let ids: Vec<u32> = if a == b { vec![a] } else { vec![a, b] };
            let limit = match kind {
                ViolationKind::TooClose => limits.min_spacing,
                ViolationKind::HorizontalSpeed => limits.max_speed_xy,
                ViolationKind::VerticalSpeed => limits.max_speed_z,
                ViolationKind::Acceleration => limits.max_accel,
                ViolationKind::OutOfStage => 0.0,
                ViolationKind::TooHigh => limits.max_altitude,
                ViolationKind::TooLow => limits.min_altitude,
            };
            Violation {
                kind,
                drones: ids.iter().map(|&i| DroneId(i)).collect(),
                names: ids.iter().map(|&i| name(i)).collect(),
                t_start: time(ep.start),
                t_end: time(ep.last),
                t_worst: time(ep.worst_step),
                worst: ep.worst,
                limit,
            }
        })
        .collect();
    violations.sort_by(|x, y| {
        x.t_start
            .total_cmp(&y.t_start)
            .then(x.kind.cmp(&y.kind))
            .then(x.drones.cmp(&y.drones))
    });
    ValidationReport {
        min_distance,
        search_radius: radius,
        max_speed_xy: max_xy,
        max_speed_z: max_z,
        max_accel: max_acc,
        max_altitude: max_alt,
        violations,
    }
}
