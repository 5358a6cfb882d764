//! The training data of the trajectory predictor.
//!
//! Each [`Episode`] is one drone of a representative show that fails in one mode (drop,
//! LAND with or without GPS, RTL) at a random time of the performance. It holds what the
//! predictor sees when the failure is detected, and what it must predict:
//!
//! * `window`: the drone's last `window_steps` reported (noisy) poses, ending at the
//!   detection step (inclusive);
//! * `neighbours`: the reported poses of the drones around it over the same steps;
//! * `future`: its true positions from the step after detection until ground contact, stage
//!   exit or the step cap.
//!
//! A share of the episodes ([`DatasetParams::late_share`]) is cut later in the same
//! failure: the window ends at a random step between the detection and
//! [`DatasetParams::late_max_s`] after the onset, as when the base station predicts a
//! fallen drone again from its newest telemetry; "detection" below is then that step.
//!
//! The failure mode is *not* part of the input: it is kept in [`Episode::label`], for
//! evaluation only.
//!
//! Every episode draws from its own random stream (seeded from the dataset seed and its
//! id), so a dataset is bit-identical for the same parameters whatever the number of
//! threads. Each episode also draws its own wind (mean speed uniform in
//! 0–[`WIND_SPEED_MAX`] m/s in a uniform direction, gusts uniform in
//! [`GUST_SIGMA_RANGE`]), so that a dataset covers many winds.
//!
//! On disk (`.sgds`) a dataset is the 8-byte magic [`MAGIC`], the format version
//! ([`FORMAT_VERSION`]) as a little-endian `u32`, then the bincode-2 encoding (serde,
//! standard configuration) of the [`Dataset`].

use crate::dynamics::{FailureClass, FailureMode};
use crate::episode::{Ending, fly_failure};
use crate::params::{SimParams, TelemetryParams, WindParams};
use crate::scenario::{ModeWeights, performance_window};
use indicatif::ProgressBar;
use nalgebra::{Point3, Vector3};
use rand::rngs::ChaCha8Rng;
use rand::{Rng, RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use showguard_shared::Show;
use showguard_shared::showgen::{GenerateParams, generate};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The first 8 bytes of a dataset file.
pub const MAGIC: [u8; 8] = *b"SGDATA\0\0";

/// The format version this build writes and reads (also stored in [`Dataset::version`]).
pub const FORMAT_VERSION: u32 = 3;

/// Highest mean wind speed drawn for an episode, m/s (the lowest is 0).
pub const WIND_SPEED_MAX: f64 = 8.0;

/// Range of the gust standard deviation drawn for an episode, m/s.
pub const GUST_SIGMA_RANGE: [f64; 2] = [0.3, 2.0];

/// Minimum altitude of every visible drone that defines the performance (onsets are drawn
/// inside it), m.
pub const PERFORMANCE_MIN_ALT: f64 = 15.0;

/// Steps of healthy tracking flown before the focal window starts.
const LEAD_STEPS: u32 = 30;

/// Extra steps of flight budget beyond the future cap.
const SPARE_STEPS: u32 = 40;

/// Draws per episode before giving up (an episode is redrawn if the drone leaves the stage
/// or lands before the detection step, which the onset altitude makes practically
/// impossible).
const MAX_ATTEMPTS: usize = 16;

/// Largest accepted `window_steps`.
const MAX_WINDOW_STEPS: usize = 100_000;

/// How to build a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetParams {
    /// Number of episodes.
    pub episodes: usize,
    /// Seed of everything random (base shows and episodes).
    pub seed: u64,
    /// Reported poses per window (20 = 2 s at 0.1 s).
    pub window_steps: usize,
    /// Drones whose show position at the detection step is within this distance of the
    /// focal drone's true position are its neighbours, m.
    pub neighbour_radius: f64,
    /// At most this many neighbours (the nearest).
    pub max_neighbours: usize,
    /// Cap on the future, steps.
    pub max_future_steps: u32,
    /// Number of base shows the episodes are drawn from.
    pub shows: usize,
    /// Visible drones per base show (the generator adds its hidden spares, which are used
    /// like any other drone).
    pub show_drones: usize,
    /// Mix of failure modes.
    pub modes: ModeWeights,
    /// Share of episodes whose window ends later in the failure than its detection (a
    /// uniform time in `[detection, onset + late_max_s]`, re-drawn with the episode when
    /// the drone is down by then): the closed loop predicts a fallen drone again from its
    /// newest window when its rollouts no longer describe it (`RolloutSet::is_stale` in
    /// the predictor), and those windows must be in the training data too. 0 gives
    /// windows at detection only (and the datasets of earlier builds).
    pub late_share: f64,
    /// Latest end of a late window after the onset, s.
    pub late_max_s: f64,
    /// Simulator parameters; the wind mean and gust sigma are redrawn per episode (see the
    /// module documentation), the gust correlation time is kept.
    pub sim: SimParams,
    /// Worker threads (at least 1).
    pub threads: usize,
}

impl Default for DatasetParams {
    fn default() -> Self {
        Self {
            episodes: 20_000,
            seed: 1,
            window_steps: 20,
            neighbour_radius: 10.0,
            max_neighbours: 8,
            max_future_steps: 1500,
            shows: 8,
            show_drones: 200,
            modes: ModeWeights::default(),
            late_share: 0.5,
            late_max_s: 30.0,
            sim: SimParams::default(),
            threads: 2,
        }
    }
}

/// One reported (noisy) pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseSample {
    /// Position, ENU m.
    pub p: [f32; 3],
    /// Velocity, m/s.
    pub v: [f32; 3],
}

/// A neighbour's reported poses over the focal window's steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NeighbourWindow {
    /// The neighbour's drone id in its show.
    pub drone: u32,
    /// Its reported poses, at the same steps as [`Episode::window`].
    pub poses: Vec<PoseSample>,
}

/// How an episode's future ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndingKind {
    /// Ground contact: the last future position has `z = 0`.
    Ground,
    /// The drone left the stage: the last future position is outside it.
    LeftStage,
    /// Cut at [`DatasetParams::max_future_steps`], still in the air.
    Timeout,
}

impl EndingKind {
    /// All endings.
    pub const ALL: [EndingKind; 3] = [Self::Ground, Self::LeftStage, Self::Timeout];

    /// Lower-case name (`ground`, `left_stage`, `timeout`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Ground => "ground",
            Self::LeftStage => "left_stage",
            Self::Timeout => "timeout",
        }
    }
}

impl From<Ending> for EndingKind {
    fn from(e: Ending) -> Self {
        match e {
            Ending::Ground => Self::Ground,
            Ending::LeftStage => Self::LeftStage,
            Ending::Timeout => Self::Timeout,
        }
    }
}

/// The failure an episode flew: for evaluation only, never a predictor input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Label {
    /// The class of the failure.
    pub class: FailureClass,
    /// Whether GPS still held the position: `false` only for LAND without GPS.
    pub gps: bool,
}

impl Label {
    /// The label of `mode`.
    pub fn from_mode(mode: FailureMode) -> Self {
        match mode {
            FailureMode::Drop => Self {
                class: FailureClass::Drop,
                gps: true,
            },
            FailureMode::Land { gps } => Self {
                class: FailureClass::Land,
                gps,
            },
            FailureMode::Rtl => Self {
                class: FailureClass::Rtl,
                gps: true,
            },
        }
    }

    /// The failure mode back.
    pub fn mode(self) -> FailureMode {
        match self.class {
            FailureClass::Drop => FailureMode::Drop,
            FailureClass::Land => FailureMode::Land { gps: self.gps },
            FailureClass::Rtl => FailureMode::Rtl,
        }
    }
}

/// One failure of one drone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Index of the episode in the dataset (also the seed of its random stream).
    pub id: u64,
    /// Seed of the base show (regenerate it with [`base_show_params`]).
    pub show_seed: u64,
    /// The failing drone's id in its show.
    pub drone: u32,
    /// Its launch point (the first point of its show trajectory, where a return-to-launch
    /// flies): the base station knows it from the show.
    pub home: [f32; 3],
    /// Time step, s.
    pub dt: f32,
    /// Step of the failure's onset.
    pub onset_step: u32,
    /// Step at which the failure is detected (0.2–0.5 s after the onset by default), or
    /// for a late window ([`DatasetParams::late_share`]) the later step it ends at.
    pub detection_step: u32,
    /// The last `window_steps` reported poses, ending at `detection_step` (inclusive).
    pub window: Vec<PoseSample>,
    /// Neighbours, nearest first.
    pub neighbours: Vec<NeighbourWindow>,
    /// True positions from `detection_step + 1` until the ending (at most
    /// `max_future_steps`).
    pub future: Vec<[f32; 3]>,
    /// How the future ends.
    pub ending: EndingKind,
    /// The mean wind (east, north) as the base station reads it, m/s: the episode's mean
    /// wind plus a reading error (`TelemetryParams::wind_sigma`); the gusts are not in it.
    pub wind: [f32; 2],
    /// The failure: evaluation only.
    pub label: Label,
}

/// A generated dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    /// Format version ([`FORMAT_VERSION`]).
    pub version: u32,
    /// The parameters it was built with.
    pub params: DatasetParams,
    /// Episodes, by id.
    pub episodes: Vec<Episode>,
}

/// Why a dataset cannot be built, written or read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// Invalid parameters.
    #[error("dataset parameters: {0}")]
    Params(String),
    /// A base show cannot be generated or has no performance.
    #[error("base show with seed {seed}: {message}")]
    Show {
        /// Seed of the show.
        seed: u64,
        /// What is wrong.
        message: String,
    },
    /// An episode cannot be built.
    #[error("episode {id}: {message}")]
    Episode {
        /// Id of the episode.
        id: u64,
        /// What is wrong.
        message: String,
    },
    /// A worker thread panicked.
    #[error("dataset generation: a worker thread panicked")]
    Worker,
    /// Reading or writing the file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file does not start with [`MAGIC`].
    #[error("{}: not a ShowGuard dataset (bad magic)", path.display())]
    BadMagic {
        /// The file.
        path: PathBuf,
    },
    /// The file has another format version.
    #[error("{}: format version {found}, this build reads version {FORMAT_VERSION}", path.display())]
    Version {
        /// The file.
        path: PathBuf,
        /// The version found.
        found: u32,
    },
    /// The file ends too early.
    #[error("{}: truncated file: {detail}", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What was being read.
        detail: String,
    },
    /// The file's content cannot be decoded, or is followed by extra bytes.
    #[error("{}: corrupt file: {detail}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The dataset cannot be encoded.
    #[error("{}: cannot encode the dataset: {detail}", path.display())]
    Encode {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

/// Seed of base show `k` of a dataset with seed `seed`.
pub fn show_seed(seed: u64, k: usize) -> u64 {
    seed.wrapping_mul(1000).wrapping_add(k as u64)
}

/// The generator parameters of base show `k` of a dataset (to regenerate the show an
/// episode was drawn from).
pub fn base_show_params(p: &DatasetParams, k: usize) -> GenerateParams {
    GenerateParams {
        drones: p.show_drones,
        spares: None,
        seed: show_seed(p.seed, k),
        ..GenerateParams::default()
    }
}

/// SplitMix64 finaliser.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of the random stream of episode `id` of a dataset with seed `seed`.
pub fn episode_seed(seed: u64, id: u64) -> u64 {
    splitmix64(splitmix64(seed) ^ id)
}

/// A base show and its performance window.
struct BaseShow {
    seed: u64,
    show: Show,
    /// Onsets are drawn in `lo..=hi`.
    onsets: (u32, u32),
}

fn validate(p: &DatasetParams) -> Result<(), DatasetError> {
    let bad = |m: String| Err(DatasetError::Params(m));
    if p.threads == 0 {
        return bad("threads must be at least 1".into());
    }
    if p.shows == 0 {
        return bad("at least one base show is needed".into());
    }
    if p.show_drones == 0 {
        return bad("base shows need at least one drone".into());
    }
    if p.window_steps == 0 || p.window_steps > MAX_WINDOW_STEPS {
        return bad(format!(
            "window_steps {} must be in 1..={MAX_WINDOW_STEPS}",
            p.window_steps
        ));
    }
    if p.max_future_steps == 0 {
        return bad("max_future_steps must be at least 1".into());
    }
    if !(0.0..=1.0).contains(&p.late_share) {
        return bad(format!("late_share {} must be in 0..=1", p.late_share));
    }
    if !(p.late_max_s.is_finite() && p.late_max_s >= 0.0) {
        return bad(format!(
            "late_max_s {} must be finite and non-negative",
            p.late_max_s
        ));
    }
    if !(p.neighbour_radius.is_finite() && p.neighbour_radius >= 0.0) {
        return bad(format!(
            "neighbour_radius {} must be finite and non-negative",
            p.neighbour_radius
        ));
    }
    let m = &p.modes;
    let w = [m.drop, m.land, m.land_no_gps, m.rtl];
    if !w.iter().all(|x| x.is_finite() && *x >= 0.0) || w.iter().sum::<f64>() <= 0.0 {
        return bad(format!(
            "mode weights (drop {}, land {}, land_no_gps {}, rtl {}) must be non-negative with a positive sum",
            m.drop, m.land, m.land_no_gps, m.rtl
        ));
    }
    let [d0, d1] = p.sim.telemetry.detection_delay;
    if !(d0.is_finite() && d1.is_finite() && 0.0 <= d0 && d0 <= d1) {
        return bad(format!(
            "detection delay [{d0}, {d1}] s must satisfy 0 <= min <= max"
        ));
    }
    let t = &p.sim.telemetry;
    if ![t.sigma_xy, t.sigma_z, t.sigma_v]
        .iter()
        .all(|s| s.is_finite() && *s >= 0.0)
    {
        return bad("telemetry noise sigmas must be finite and non-negative".into());
    }
    Ok(())
}

/// Runs `f(0..n)` on `threads` scoped threads (work handed out by an atomic counter) and
/// returns the results in index order, or the error of the lowest failed index.
fn parallel_map<T, F>(
    n: usize,
    threads: usize,
    progress: Option<&ProgressBar>,
    f: F,
) -> Result<Vec<T>, DatasetError>
where
    T: Send,
    F: Fn(usize) -> Result<T, DatasetError> + Sync,
{
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let workers = threads.clamp(1, n.max(1));
    let worker = || {
        let mut out = Vec::new();
        while !failed.load(Ordering::Relaxed) {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                break;
            }
            let r = f(i);
            if r.is_err() {
                failed.store(true, Ordering::Relaxed);
            }
            out.push((i, r));
            if let Some(pb) = progress {
                pb.inc(1);
            }
        }
        out
    };
    let parts = crossbeam::scope(|s| {
        let handles: Vec<_> = (0..workers).map(|_| s.spawn(|_| worker())).collect();
        handles.into_iter().map(|h| h.join()).collect::<Vec<_>>()
    })
    .map_err(|_| DatasetError::Worker)?;
    let mut all = Vec::with_capacity(n);
    for part in parts {
        all.extend(part.map_err(|_| DatasetError::Worker)?);
    }
    all.sort_by_key(|(i, _)| *i);
    all.into_iter().map(|(_, r)| r).collect()
}

fn base_show(p: &DatasetParams, k: usize) -> Result<BaseShow, DatasetError> {
    let gp = base_show_params(p, k);
    let seed = gp.seed;
    let show = generate(&gp).map_err(|e| DatasetError::Show {
        seed,
        message: e.to_string(),
    })?;
    let (a, b) = performance_window(&show, PERFORMANCE_MIN_ALT).ok_or_else(|| DatasetError::Show {
        seed,
        message: format!("no drone-wide performance at or above {PERFORMANCE_MIN_ALT} m"),
    })?;
    let lo = a.saturating_add(p.window_steps as u32).saturating_add(1);
    if lo > b {
        return Err(DatasetError::Show {
            seed,
            message: format!(
                "performance of steps {a}..={b} is too short for a {}-step window",
                p.window_steps
            ),
        });
    }
    Ok(BaseShow {
        seed,
        show,
        onsets: (lo, b),
    })
}

fn gauss<R: Rng + ?Sized>(rng: &mut R, sigma: f64) -> f64 {
    let n: f64 = StandardNormal.sample(rng);
    n * sigma
}

/// A pose as reported: position and velocity with telemetry noise.
fn reported<R: Rng + ?Sized>(
    p: &Point3<f64>,
    v: &Vector3<f64>,
    t: &TelemetryParams,
    rng: &mut R,
) -> PoseSample {
    let px = p.x + gauss(rng, t.sigma_xy);
    let py = p.y + gauss(rng, t.sigma_xy);
    let pz = p.z + gauss(rng, t.sigma_z);
    let vx = v.x + gauss(rng, t.sigma_v);
    let vy = v.y + gauss(rng, t.sigma_v);
    let vz = v.z + gauss(rng, t.sigma_v);
    PoseSample {
        p: [px as f32, py as f32, pz as f32],
        v: [vx as f32, vy as f32, vz as f32],
    }
}

/// One draw of an episode; `None` if the flight ended before the detection step.
fn try_episode(
    p: &DatasetParams,
    shows: &[BaseShow],
    id: u64,
    rng: &mut ChaCha8Rng,
) -> Result<Option<Episode>, DatasetError> {
    let base = &shows[rng.random_range(0..shows.len())];
    let show = &base.show;
    let dt = show.dt();
    let drones = show.drones();
    let i = rng.random_range(0..drones.len());
    let focal = &drones[i];
    let onset = rng.random_range(base.onsets.0..=base.onsets.1);
    let mode = p.modes.draw(rng);
    let [d0, d1] = p.sim.telemetry.detection_delay;
    let delay = if d1 > d0 { rng.random_range(d0..=d1) } else { d0 };
    let detected = onset.saturating_add((delay / dt).round() as u32);
    // A late window: the prediction made again from a later frame of the same failure.
    let late = p.late_share > 0.0 && rng.random_bool(p.late_share);
    let last = onset.saturating_add((p.late_max_s / dt).round() as u32);
    let detection = if late && last > detected {
        rng.random_range(detected..=last)
    } else {
        detected
    };
    let speed = rng.random_range(0.0..=WIND_SPEED_MAX);
    let dir = rng.random_range(0.0..std::f64::consts::TAU);
    let gust_sigma = rng.random_range(GUST_SIGMA_RANGE[0]..=GUST_SIGMA_RANGE[1]);
    let sim = SimParams {
        wind: WindParams {
            mean: [speed * dir.cos(), speed * dir.sin()],
            gust_sigma,
            ..p.sim.wind
        },
        ..p.sim
    };
    let w = p.window_steps as u32;
    // Healthy tracking for the lead steps before the window or the onset, whichever is
    // first (a late window starts after the onset).
    let start = detection
        .saturating_sub(w + LEAD_STEPS)
        .min(onset.saturating_sub(LEAD_STEPS));
    let budget = p
        .max_future_steps
        .saturating_add(detection - onset)
        .saturating_add(w)
        .saturating_add(SPARE_STEPS);
    let flown = fly_failure(
        &focal.trajectory,
        dt,
        show.stage(),
        start,
        onset,
        mode,
        &sim,
        budget,
        rng,
    );
    // Index of the detection step in the flown states (start <= detection - w + 1).
    let det = (detection - flown.start_step) as usize;
    if flown.states.len() <= det + 1 {
        return Ok(None);
    }
    let tel = &p.sim.telemetry;
    let first = det + 1 - p.window_steps;
    let window = flown.states[first..=det]
        .iter()
        .map(|s| reported(&s.p, &s.v, tel, rng))
        .collect();
    // Neighbours: show positions at the detection step near the focal drone's true position.
    let here = flown.states[det].p;
    let r2 = p.neighbour_radius * p.neighbour_radius;
    let mut near: Vec<(f64, usize)> = drones
        .iter()
        .enumerate()
        .filter(|(j, _)| *j != i)
        .map(|(j, d)| ((d.trajectory.at_clamped(detection) - here).norm_squared(), j))
        .filter(|(d2, _)| *d2 <= r2)
        .collect();
    near.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    near.truncate(p.max_neighbours);
    let first_step = detection + 1 - w;
    let neighbours = near
        .iter()
        .map(|&(_, j)| {
            let traj = &drones[j].trajectory;
            let poses = (first_step..=detection)
                .map(|s| {
                    let v = (traj.at_clamped(s + 1) - traj.at_clamped(s.saturating_sub(1)))
                        / (if s == 0 { dt } else { 2.0 * dt });
                    reported(&traj.at_clamped(s), &v, tel, rng)
                })
                .collect();
            NeighbourWindow {
                drone: drones[j].id.0,
                poses,
            }
        })
        .collect();
    let after = &flown.states[det + 1..];
    let cap = p.max_future_steps as usize;
    let ending = if after.len() > cap {
        EndingKind::Timeout
    } else {
        flown.ending.into()
    };
    let future = after
        .iter()
        .take(cap)
        .map(|s| [s.p.x as f32, s.p.y as f32, s.p.z as f32])
        .collect();
    Ok(Some(Episode {
        id,
        show_seed: base.seed,
        drone: focal.id.0,
        home: focal.home().map(|c| c as f32).into(),
        dt: dt as f32,
        onset_step: onset,
        detection_step: detection,
        window,
        neighbours,
        future,
        ending,
        wind: {
            let e = crate::telemetry::wind_error(episode_seed(p.seed, id), sim.telemetry.wind_sigma);
            [(sim.wind.mean[0] + e[0]) as f32, (sim.wind.mean[1] + e[1]) as f32]
        },
        label: Label::from_mode(mode),
    }))
}

fn make_episode(p: &DatasetParams, shows: &[BaseShow], id: u64) -> Result<Episode, DatasetError> {
    let mut rng = ChaCha8Rng::seed_from_u64(episode_seed(p.seed, id));
    for _ in 0..MAX_ATTEMPTS {
        if let Some(ep) = try_episode(p, shows, id, &mut rng)? {
            return Ok(ep);
        }
    }
    Err(DatasetError::Episode {
        id,
        message: format!("every one of {MAX_ATTEMPTS} draws ended before its detection step"),
    })
}

/// Builds a dataset: generates the base shows, then every episode, in parallel on
/// `p.threads` threads. `progress` is incremented once per episode (the caller sets its
/// length). The result depends only on `p`, not on the number of threads.
pub fn generate_dataset(p: &DatasetParams, progress: Option<&ProgressBar>) -> Result<Dataset, DatasetError> {
    validate(p)?;
    let t0 = std::time::Instant::now();
    let shows = parallel_map(p.shows, p.threads, None, |k| base_show(p, k))?;
    tracing::debug!(
        shows = shows.len(),
        elapsed_s = t0.elapsed().as_secs_f64(),
        "base shows generated"
    );
    let episodes = parallel_map(p.episodes, p.threads, progress, |e| {
        make_episode(p, &shows, e as u64)
    })?;
    tracing::info!(
        episodes = episodes.len(),
        threads = p.threads,
        elapsed_s = t0.elapsed().as_secs_f64(),
        "dataset generated"
    );
    Ok(Dataset {
        version: FORMAT_VERSION,
        params: p.clone(),
        episodes,
    })
}

/// The encoded file content of `ds` (header and body), as [`write_dataset`] writes it.
pub fn encode_dataset(ds: &Dataset) -> Result<Vec<u8>, DatasetError> {
    let mut out = Vec::new();
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    let body =
        bincode::serde::encode_to_vec(ds, bincode::config::standard()).map_err(|e| DatasetError::Encode {
            path: PathBuf::from("<memory>"),
            detail: e.to_string(),
        })?;
    out.extend_from_slice(&body);
    Ok(out)
}

/// Writes `ds` to `path` (see the module documentation for the format).
pub fn write_dataset(ds: &Dataset, path: &Path) -> Result<(), DatasetError> {
    let io = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::new(file);
    w.write_all(&MAGIC).map_err(io)?;
    w.write_all(&FORMAT_VERSION.to_le_bytes()).map_err(io)?;
    bincode::serde::encode_into_std_write(ds, &mut w, bincode::config::standard()).map_err(|e| match e {
        bincode::error::EncodeError::Io { inner, .. } => io(inner),
        e => DatasetError::Encode {
            path: path.to_path_buf(),
            detail: e.to_string(),
        },
    })?;
    w.flush().map_err(io)?;
    w.into_inner()
        .map_err(|e| io(e.into_error()))?
        .sync_all()
        .map_err(io)?;
    Ok(())
}

/// Decodes the file content `bytes`; `path` only names the source in errors.
pub fn decode_dataset(bytes: &[u8], path: &Path) -> Result<Dataset, DatasetError> {
    let path_buf = || path.to_path_buf();
    let header = MAGIC.len() + 4;
    if bytes.len() < MAGIC.len() || bytes[..MAGIC.len()] != MAGIC {
        if bytes.len() < MAGIC.len() && MAGIC.starts_with(bytes) {
            return Err(DatasetError::Truncated {
                path: path_buf(),
                detail: format!("{} bytes, shorter than the {header}-byte header", bytes.len()),
            });
        }
        return Err(DatasetError::BadMagic { path: path_buf() });
    }
    let Some(v) = bytes.get(MAGIC.len()..header) else {
        return Err(DatasetError::Truncated {
            path: path_buf(),
            detail: format!("{} bytes, shorter than the {header}-byte header", bytes.len()),
        });
    };
    let found = u32::from_le_bytes([v[0], v[1], v[2], v[3]]);
    if found != FORMAT_VERSION {
        return Err(DatasetError::Version {
            path: path_buf(),
            found,
        });
    }
    let body = &bytes[header..];
    let (ds, used): (Dataset, usize) = bincode::serde::decode_from_slice(body, bincode::config::standard())
        .map_err(|e| match e {
        bincode::error::DecodeError::UnexpectedEnd { .. } => DatasetError::Truncated {
            path: path_buf(),
            detail: format!("the dataset ends early ({} bytes after the header)", body.len()),
        },
        e => DatasetError::Corrupt {
            path: path_buf(),
            detail: e.to_string(),
        },
    })?;
    if used != body.len() {
        return Err(DatasetError::Corrupt {
            path: path_buf(),
            detail: format!("{} trailing bytes after the dataset", body.len() - used),
        });
    }
    if ds.version != FORMAT_VERSION {
        return Err(DatasetError::Corrupt {
            path: path_buf(),
            detail: format!(
                "header says version {FORMAT_VERSION} but the dataset says {}",
                ds.version
            ),
        });
    }
    Ok(ds)
}

/// Reads a dataset written by [`write_dataset`].
pub fn read_dataset(path: &Path) -> Result<Dataset, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_dataset(&bytes, path)
}

/// Episodes per ending.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct EndingCounts {
    /// Ground contact.
    pub ground: usize,
    /// Left the stage.
    pub left_stage: usize,
    /// Cut at the step cap.
    pub timeout: usize,
}

impl EndingCounts {
    /// The count of `e`.
    pub fn get(&self, e: EndingKind) -> usize {
        match e {
            EndingKind::Ground => self.ground,
            EndingKind::LeftStage => self.left_stage,
            EndingKind::Timeout => self.timeout,
        }
    }

    /// Sum over the endings.
    pub fn total(&self) -> usize {
        self.ground + self.left_stage + self.timeout
    }
}

/// Statistics of a group of episodes (every value is 0 for an empty group).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct GroupInfo {
    /// Number of episodes.
    pub episodes: usize,
    /// Mean future duration, s.
    pub mean_future_s: f64,
    /// Shortest future, s.
    pub min_future_s: f64,
    /// Longest future, s.
    pub max_future_s: f64,
    /// Mean altitude lost from the last reported pose to the last future position, m.
    pub mean_fall_height_m: f64,
    /// Mean horizontal distance from the last reported pose to the last future position, m.
    pub mean_horizontal_travel_m: f64,
    /// Mean number of neighbours.
    pub mean_neighbours: f64,
    /// Episodes per ending.
    pub endings: EndingCounts,
}

/// Summary of a dataset, for humans ([`DatasetInfo::table`]) and machines (serde).
///
/// Serialized keys (stable): `version`, `episodes`, `dt`, `window_steps`, then one group
/// object per key `all`, `drop`, `land`, `rtl`, `land_gps`, `land_no_gps` (`drop`, `land`
/// and `rtl` partition `all`; `land_gps` and `land_no_gps` partition `land`). A group has
/// `episodes`, `mean_future_s`, `min_future_s`, `max_future_s`, `mean_fall_height_m`,
/// `mean_horizontal_travel_m`, `mean_neighbours` and `endings` (`ground`, `left_stage`,
/// `timeout`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetInfo {
    /// Format version.
    pub version: u32,
    /// Number of episodes.
    pub episodes: usize,
    /// Time step of the first episode, s (0 if none).
    pub dt: f64,
    /// Poses per window.
    pub window_steps: usize,
    /// Every episode.
    pub all: GroupInfo,
    /// Drop episodes.
    pub drop: GroupInfo,
    /// LAND episodes (with and without GPS).
    pub land: GroupInfo,
    /// RTL episodes.
    pub rtl: GroupInfo,
    /// LAND with GPS.
    pub land_gps: GroupInfo,
    /// LAND without GPS.
    pub land_no_gps: GroupInfo,
}

impl DatasetInfo {
    /// The group of class `c`.
    pub fn class(&self, c: FailureClass) -> &GroupInfo {
        match c {
            FailureClass::Drop => &self.drop,
            FailureClass::Land => &self.land,
            FailureClass::Rtl => &self.rtl,
        }
    }

    /// A human-readable table, one row per group.
    pub fn table(&self) -> String {
        let mut s = format!(
            "dataset v{}: {} episodes, dt {} s, window {} steps\n",
            self.version, self.episodes, self.dt, self.window_steps
        );
        let _ = writeln!(
            s,
            "{:<12} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>6} {:>7} {:>7} {:>8}",
            "group",
            "episodes",
            "fut s",
            "min s",
            "max s",
            "fall m",
            "travel m",
            "neigh",
            "ground",
            "left",
            "timeout"
        );
        let rows = [
            ("all", &self.all),
            ("drop", &self.drop),
            ("land", &self.land),
            ("  gps", &self.land_gps),
            ("  no gps", &self.land_no_gps),
            ("rtl", &self.rtl),
        ];
        for (name, g) in rows {
            let _ = writeln!(
                s,
                "{:<12} {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>6.2} {:>7} {:>7} {:>8}",
                name,
                g.episodes,
                g.mean_future_s,
                g.min_future_s,
                g.max_future_s,
                g.mean_fall_height_m,
                g.mean_horizontal_travel_m,
                g.mean_neighbours,
                g.endings.ground,
                g.endings.left_stage,
                g.endings.timeout
            );
        }
        s
    }
}

/// Accumulates a [`GroupInfo`].
#[derive(Default)]
struct GroupAcc {
    n: usize,
    future: f64,
    min: f64,
    max: f64,
    fall: f64,
    travel: f64,
    neighbours: f64,
    endings: EndingCounts,
}

impl GroupAcc {
    fn add(&mut self, ep: &Episode) {
        let dur = ep.future.len() as f64 * f64::from(ep.dt);
        if self.n == 0 {
            self.min = dur;
            self.max = dur;
        } else {
            self.min = self.min.min(dur);
            self.max = self.max.max(dur);
        }
        self.n += 1;
        self.future += dur;
        if let (Some(a), Some(b)) = (ep.window.last(), ep.future.last()) {
            self.fall += f64::from(a.p[2] - b[2]);
            self.travel += f64::from(a.p[0] - b[0]).hypot(f64::from(a.p[1] - b[1]));
        }
        self.neighbours += ep.neighbours.len() as f64;
        match ep.ending {
            EndingKind::Ground => self.endings.ground += 1,
            EndingKind::LeftStage => self.endings.left_stage += 1,
            EndingKind::Timeout => self.endings.timeout += 1,
        }
    }

    fn finish(&self) -> GroupInfo {
        let n = self.n.max(1) as f64;
        GroupInfo {
            episodes: self.n,
            mean_future_s: self.future / n,
            min_future_s: self.min,
            max_future_s: self.max,
            mean_fall_height_m: self.fall / n,
            mean_horizontal_travel_m: self.travel / n,
            mean_neighbours: self.neighbours / n,
            endings: self.endings,
        }
    }
}

/// Summarises `ds`.
pub fn dataset_info(ds: &Dataset) -> DatasetInfo {
    let mut all = GroupAcc::default();
    let mut drop = GroupAcc::default();
    let mut land = GroupAcc::default();
    let mut rtl = GroupAcc::default();
    let mut land_gps = GroupAcc::default();
    let mut land_no_gps = GroupAcc::default();
    for ep in &ds.episodes {
        all.add(ep);
        match (ep.label.class, ep.label.gps) {
            (FailureClass::Drop, _) => drop.add(ep),
            (FailureClass::Land, gps) => {
                land.add(ep);
                if gps {
                    land_gps.add(ep)
                } else {
                    land_no_gps.add(ep)
                }
            }
            (FailureClass::Rtl, _) => rtl.add(ep),
        }
    }
    DatasetInfo {
        version: ds.version,
        episodes: ds.episodes.len(),
        // Stored as f32: round back to the microsecond the f64 step it came from.
        dt: ds
            .episodes
            .first()
            .map_or(0.0, |e| (f64::from(e.dt) * 1e6).round() / 1e6),
        window_steps: ds.params.window_steps,
        all: all.finish(),
        drop: drop.finish(),
        land: land.finish(),
        rtl: rtl.finish(),
        land_gps: land_gps.finish(),
        land_no_gps: land_no_gps.finish(),
    }
}
