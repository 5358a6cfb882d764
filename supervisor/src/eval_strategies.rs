//! `showguard eval strategies`: every evacuation strategy flown on the same simulated
//! scenarios, scored on the simulator's ground truth.
//!
//! The seed fully determines the scenarios: scenario `k` has its own seed (mixed from the
//! run's seed and `k`), which draws the number of failing drones in the requested range,
//! the failures and the flight (wind, noise, telemetry). Every strategy of
//! [`crate::strategies`] flies every scenario; the report sums what happened per strategy
//! and checks the acceptance (learned RRT-DAG within 10 % of do-nothing's
//! secondary hits and within the oracle's plus 2 % of do-nothing's).
//!
//! Every flight is appended to `DIR/flights.jsonl` as it lands ([`Checkpoint`]): an
//! evaluation that was stopped resumes with `--resume`, flying only what is missing.

use crate::plot::{BarPanel, bars_png};
use crate::strategies::{self, StrategyParams};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use showguard_shared::config::Config;
use showguard_shared::show::Show;
use showguard_sim::evaluate::{EvalConfig, Outcome, evaluate};
use showguard_sim::scenario::{Layout, Scenario, ScenarioParams};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Bad arguments.
    #[error("{0}")]
    Args(String),
    /// A strategy cannot be built.
    #[error(transparent)]
    Strategy(#[from] strategies::StrategyBuildError),
    /// A scenario cannot be built or flown.
    #[error(transparent)]
    Sim(#[from] showguard_sim::SimError),
    /// Writing the outputs failed.
    #[error("writing {path}: {detail}")]
    Write {
        /// The file.
        path: String,
        /// What failed.
        detail: String,
    },
}

/// Which layouts the scenarios use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "snake_case")]
pub enum Layouts {
    /// Alternately clustered (even scenarios) and uniform (odd).
    #[default]
    Mixed,
    /// Every scenario clustered (a jammed region).
    Clustered,
    /// Every scenario uniform over the fleet.
    Uniform,
}

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunParams {
    /// Scenarios.
    pub scenarios: usize,
    /// Index of the first scenario (scenarios `first..first + scenarios` are flown).
    pub first: usize,
    /// Failing drones per scenario, drawn uniformly in `lo..=hi`.
    pub fallen: (usize, usize),
    /// Seed of everything.
    pub seed: u64,
    /// Layouts.
    pub layouts: Layouts,
    /// Strategy names (see [`strategies::NAMES`]).
    pub strategies: Vec<String>,
    /// Minimum time between a call and a refresh, s
    /// ([`EvalConfig::replan_interval`](showguard_sim::evaluate::EvalConfig::replan_interval)).
    pub replan_interval: f64,
    /// Minimum time between a call and a call for newly detected drones, s
    /// ([`EvalConfig::detection_interval`](showguard_sim::evaluate::EvalConfig::detection_interval)).
    pub detection_interval: f64,
    /// How long after a call its answer takes effect, s
    /// ([`EvalConfig::latency_s`](showguard_sim::evaluate::EvalConfig::latency_s)).
    pub latency_s: f64,
    /// Scenarios flown side by side (each worker has its own strategies; the report does
    /// not depend on it, the timings do: workers share the cores).
    pub jobs: usize,
}

/// Per strategy, summed over the scenarios. JSON keys (stable): `strategy`, `scenarios`,
/// `secondary_hits`, `hits_undetected`, `hits_on_planned`, `hits_within_reaction`, `hits_plan_late`, `cascades`, `hits_vs_do_nothing`, `expected_hits`, `valid_rate`,
/// `collision_free_rate`, `parked_rate`, `conflicts`, `mean_path_m`, `plan_ms_p50`, `plan_ms_p99`,
/// `responses`, `vacancies_refilled_rate`, `vacancies_refilled_rate_qualifying`,
/// `qualifying_scenarios`, `recovery_collision_free_rate`, `recovery_s_p50`,
/// `recovery_s_max`, `max_transit_s`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StrategySummary {
    /// Strategy name.
    pub strategy: String,
    /// Scenarios flown.
    pub scenarios: usize,
    /// Realized secondary hits (a failed drone's body touching an active drone's).
    pub secondary_hits: usize,
    /// Of the secondary hits, those by a failed drone not detected yet (out of any
    /// strategy's reach).
    pub hits_undetected: usize,
    /// Of the secondary hits, those on a drone flying one of the strategy's plans.
    pub hits_on_planned: usize,
    /// Of the secondary hits, those within the reaction time of the hitter's detection
    /// (`showguard_sim::evaluate::reaction_time`: out of any strategy's reach unless the
    /// drone hit was already moving away).
    pub hits_within_reaction: usize,
    /// Of the hits on planned drones, those sooner than the reaction time after the
    /// drone's first plan began (the plan came too late to move it away).
    pub hits_plan_late: usize,
    /// Active drones knocked out by secondary hits.
    pub cascades: usize,
    /// Secondary hits over do-nothing's (`None` without a do-nothing run or hits).
    pub hits_vs_do_nothing: Option<f64>,
    /// Σ of the strategy's own hit-probability estimate of its planned drones
    /// (`1 − Psafe`; `None` for strategies without an occupancy).
    pub expected_hits: Option<f64>,
    /// Share of scenarios whose plans were valid (collision-free with the whole formation
    /// and every planned drone parked at its plan's end); `None` if it never planned.
    pub valid_rate: Option<f64>,
    /// Planned drones the fleet really parked where their plan ended (a drone hit on the
    /// way, or too far from its plan's end, is not).
    pub parked_rate: Option<f64>,
    /// Share of scenarios whose plans were collision-free with the whole formation.
    pub collision_free_rate: Option<f64>,
    /// Realized contacts between two active drones.
    pub conflicts: usize,
    /// Mean commanded path length of a planned drone, m.
    pub mean_path_m: Option<f64>,
    /// Time of one call of the strategy (prediction + fusion + planning), p50 ms.
    pub plan_ms_p50: f64,
    /// Same, p99 ms.
    pub plan_ms_p99: f64,
    /// Calls of the strategy.
    pub responses: usize,
    /// Share of the vacant show slots refilled by recovery (0 without recovery).
    pub vacancies_refilled_rate: Option<f64>,
    /// The same over the scenarios where the hidden drones (spares + parked) were at least
    /// as many as the vacancies (the recovery acceptance's condition).
    pub vacancies_refilled_rate_qualifying: Option<f64>,
    /// Scenarios meeting that condition.
    pub qualifying_scenarios: usize,
    /// Share of scenarios whose recovery plan was collision-free with the formation.
    pub recovery_collision_free_rate: Option<f64>,
    /// Time from `t_end` until the last slot is refilled, p50 over scenarios, s.
    pub recovery_s_p50: Option<f64>,
    /// Same, maximum, s.
    pub recovery_s_max: Option<f64>,
    /// Longest transit of any recovery over the scenarios (recovery step to rendezvous), s.
    pub max_transit_s: Option<f64>,
}

/// One scenario flown by one strategy (a row of `results.csv`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Scenario index.
    pub scenario: usize,
    /// Its seed.
    pub seed: u64,
    /// Its layout.
    pub layout: Layout,
    /// Failures scheduled.
    pub fallen: usize,
    /// What happened.
    pub outcome: Outcome,
}

/// Whether the acceptance holds on this run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Acceptance {
    /// do-nothing's secondary hits.
    pub do_nothing_hits: usize,
    /// rrt-dag-learned's.
    pub learned_hits: usize,
    /// rrt-dag-oracle's.
    pub oracle_hits: usize,
    /// learned ≤ 10 % of do-nothing.
    pub within_10_percent_of_do_nothing: bool,
    /// learned ≤ oracle + 2 % of do-nothing.
    pub within_oracle_plus_2_percent: bool,
    /// Every learned plan valid and collision-free, no active–active conflict.
    pub learned_all_valid_no_conflicts: bool,
}

/// The report. JSON: `{"drones", "scenarios", "seed", "fallen", "layouts", "latency_s",
/// "strategies": [StrategySummary…], "acceptance"}`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Drones in the show.
    pub drones: usize,
    /// Scenarios.
    pub scenarios: usize,
    /// Seed.
    pub seed: u64,
    /// Range of failing drones.
    pub fallen: [usize; 2],
    /// Layouts.
    pub layouts: Layouts,
    /// How long after a call its answer took effect, s.
    pub latency_s: f64,
    /// Per strategy.
    pub strategies: Vec<StrategySummary>,
    /// The acceptance check (when do-nothing, learned and oracle all ran).
    pub acceptance: Option<Acceptance>,
    /// Every row (not in the JSON: it is `results.csv`).
    #[serde(skip)]
    pub rows: Vec<Row>,
}

/// FNV-style mix of the run seed and the scenario index.
fn scenario_seed(seed: u64, k: usize) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed;
    h = (h ^ k as u64).wrapping_mul(0x100_0000_01b3);
    h ^ (h >> 31)
}

/// The `k`-th scenario of a run and its layout.
pub fn scenario(show: &Arc<Show>, run: &RunParams, k: usize) -> Result<(Scenario, Layout), EvalError> {
    let seed = scenario_seed(run.seed, k);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (lo, hi) = run.fallen;
    let fallen = rng.random_range(lo..=hi);
    let layout = match run.layouts {
        Layouts::Clustered => Layout::Clustered,
        Layouts::Uniform => Layout::Uniform,
        Layouts::Mixed if k.is_multiple_of(2) => Layout::Clustered,
        Layouts::Mixed => Layout::Uniform,
    };
    let params = ScenarioParams {
        fallen,
        layout,
        ..ScenarioParams::default()
    };
    Ok((Scenario::random(show.clone(), &params, seed)?, layout))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// What a run's flights depend on besides the scenario index and the strategy: a
/// checkpoint written under another identity cannot be resumed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    /// Digest of the running executable (another build may fly differently).
    pub build: String,
    /// The show's name, drones and a digest of its trajectories and hidden flags.
    pub show: String,
    /// Digest of the whole configuration.
    pub config: String,
    /// Seed of the scenarios.
    pub seed: u64,
    /// Range of failing drones.
    pub fallen: [usize; 2],
    /// Layouts.
    pub layouts: Layouts,
    /// Minimum time between a call and a refresh, s.
    pub replan_interval: f64,
    /// Minimum time before a call for new detections, s (absent in the files of builds
    /// before it: the replan interval).
    #[serde(default)]
    pub detection_interval: Option<f64>,
    /// Answer latency, s (absent in the files of builds before it: 0).
    #[serde(default)]
    pub latency_s: f64,
    /// FNV-1a 64 hash of the learned predictor's weights when `pipeline.model` names a
    /// file (retrained weights under the same path fly differently); absent for the
    /// shipped model, which `build` covers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
}

/// 64-bit FNV-1a over `words`.
fn fnv(words: impl IntoIterator<Item = u64>) -> u64 {
    words.into_iter().fold(0xcbf2_9ce4_8422_2325u64, |h, w| {
        (h ^ w).wrapping_mul(0x100_0000_01b3)
    })
}

impl RunIdentity {
    /// The identity of `run` on `show` with `cfg`, flown by this executable.
    pub fn of(show: &Show, cfg: &Config, run: &RunParams) -> Result<Self, EvalError> {
        let exe = std::env::current_exe().and_then(std::fs::read).map_err(|e| {
            EvalError::Args(format!(
                "reading the running executable (for the checkpoint): {e}"
            ))
        })?;
        let build = fnv(exe.chunks(8).map(|c| {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            u64::from_le_bytes(w)
        }));
        let traj = fnv(show.drones().iter().flat_map(|d| {
            std::iter::once(u64::from(d.hidden)).chain(
                d.trajectory
                    .points()
                    .iter()
                    .flat_map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()]),
            )
        }));
        let config = serde_json::to_vec(cfg).map_err(|e| EvalError::Args(format!("configuration: {e}")))?;
        let model = cfg
            .pipeline
            .model_path()
            .map(|p| {
                showguard_predictor::learned::Learned::load(Some(p)).map(|m| m.weights_fnv1a64().to_string())
            })
            .transpose()
            .map_err(|e| EvalError::Args(format!("pipeline.model: {e}")))?;
        Ok(Self {
            build: format!("{build:016x}"),
            show: format!("{} ({} drones) {traj:016x}", show.name(), show.drones().len()),
            config: format!("{:016x}", fnv(config.iter().map(|&b| u64::from(b)))),
            seed: run.seed,
            fallen: [run.fallen.0, run.fallen.1],
            layouts: run.layouts,
            replan_interval: run.replan_interval,
            detection_interval: Some(run.detection_interval),
            latency_s: run.latency_s,
            model,
        })
    }

    /// The first field in which `self` and `other` differ.
    fn differs(&self, other: &Self) -> Option<&'static str> {
        [
            ("build (the executable)", self.build != other.build),
            ("show", self.show != other.show),
            ("configuration", self.config != other.config),
            ("seed", self.seed != other.seed),
            ("fallen", self.fallen != other.fallen),
            ("layouts", self.layouts != other.layouts),
            (
                "replan interval",
                self.replan_interval.to_bits() != other.replan_interval.to_bits(),
            ),
            (
                "detection interval",
                self.detection_interval.unwrap_or(self.replan_interval).to_bits()
                    != other
                        .detection_interval
                        .unwrap_or(other.replan_interval)
                        .to_bits(),
            ),
            ("latency", self.latency_s.to_bits() != other.latency_s.to_bits()),
            (
                "model (the learned predictor's weights)",
                self.model != other.model,
            ),
        ]
        .into_iter()
        .find_map(|(name, d)| d.then_some(name))
    }
}

/// The first line of `flights.jsonl`.
#[derive(Debug, Serialize, Deserialize)]
struct CheckpointHeader {
    identity: RunIdentity,
}

/// The flights of a run on disk, `DIR/flights.jsonl`: a header line with the
/// [`RunIdentity`], then one [`Row`] per line, appended (and flushed) as each flight
/// lands. Resuming keeps the rows of the same identity and flies only the missing
/// (scenario, strategy) pairs; the rows are the same as an uninterrupted run's because a
/// flight depends only on the identity, the scenario and the strategy.
#[derive(Debug)]
pub struct Checkpoint {
    path: PathBuf,
    done: HashMap<(usize, String), Row>,
    file: Mutex<std::fs::File>,
}

impl Checkpoint {
    /// The file name inside the output directory.
    pub const FILE: &'static str = "flights.jsonl";

    /// Opens `dir/flights.jsonl` for `identity`. With `resume`, the flights already there
    /// are kept (an error if the file was written under another identity or a line other
    /// than the last is malformed; a last line cut short by the interruption is dropped);
    /// without, or when there is no file, it starts empty.
    pub fn open(dir: &Path, identity: &RunIdentity, resume: bool) -> Result<Self, EvalError> {
        let path = dir.join(Self::FILE);
        let w = |detail: String| EvalError::Write {
            path: path.display().to_string(),
            detail,
        };
        std::fs::create_dir_all(dir).map_err(|e| EvalError::Write {
            path: dir.display().to_string(),
            detail: e.to_string(),
        })?;
        let mut done = HashMap::new();
        let existing = if resume && path.exists() {
            Some(std::fs::read_to_string(&path).map_err(|e| w(e.to_string()))?)
        } else {
            None
        };
        let mut keep_bytes = 0usize;
        if let Some(text) = &existing {
            let bad = |line: usize, what: String| {
                EvalError::Args(format!("--resume: {} line {line}: {what}", path.display()))
            };
            let mut lines = text.split_inclusive('\n').enumerate().peekable();
            let line = lines.next().map(|(_, l)| l).unwrap_or_default();
            let header: CheckpointHeader = serde_json::from_str(line.trim_end())
                .ok()
                .filter(|_| line.ends_with('\n'))
                .ok_or_else(|| bad(1, "not a checkpoint header".into()))?;
            if let Some(field) = identity.differs(&header.identity) {
                return Err(EvalError::Args(format!(
                    "--resume: {} was written by another run: its {field} differs (start afresh without --resume, or use another --out)",
                    path.display()
                )));
            }
            keep_bytes = line.len();
            while let Some((i, line)) = lines.next() {
                let last = lines.peek().is_none();
                match (serde_json::from_str::<Row>(line.trim_end()), line.ends_with('\n')) {
                    (Ok(row), true) => {
                        done.insert((row.scenario, row.outcome.strategy.clone()), row);
                        keep_bytes += line.len();
                    }
                    // The interruption came while the last flight was being written.
                    _ if last => {
                        tracing::warn!(
                            line = i + 1,
                            "checkpoint: the last flight was cut short; flying it again"
                        );
                    }
                    (Err(e), _) => return Err(bad(i + 1, e.to_string())),
                    (Ok(_), false) => return Err(bad(i + 1, "a flight without its line end".into())),
                }
            }
        }
        let file = if existing.is_some() {
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .map_err(|e| w(e.to_string()))?;
            // Drop a cut-short last line, then append after the kept ones.
            f.set_len(keep_bytes as u64).map_err(|e| w(e.to_string()))?;
            let mut f = f;
            std::io::Seek::seek(&mut f, std::io::SeekFrom::End(0)).map_err(|e| w(e.to_string()))?;
            f
        } else {
            let mut f = std::fs::File::create(&path).map_err(|e| w(e.to_string()))?;
            let header = serde_json::to_string(&CheckpointHeader {
                identity: identity.clone(),
            })
            .map_err(|e| w(e.to_string()))?;
            writeln!(f, "{header}").map_err(|e| w(e.to_string()))?;
            f
        };
        Ok(Self {
            path,
            done,
            file: Mutex::new(file),
        })
    }

    /// Flights kept from an earlier run.
    pub fn resumed(&self) -> usize {
        self.done.len()
    }

    /// The kept flight of `scenario` by `strategy`, if any.
    fn get(&self, scenario: usize, strategy: &str) -> Option<&Row> {
        self.done.get(&(scenario, strategy.to_string()))
    }

    /// Appends a flight (one line, flushed).
    fn record(&self, row: &Row) -> Result<(), EvalError> {
        let w = |detail: String| EvalError::Write {
            path: self.path.display().to_string(),
            detail,
        };
        let line = serde_json::to_string(row).map_err(|e| w(e.to_string()))?;
        let mut f = self
            .file
            .lock()
            .map_err(|_| w("the checkpoint lock is poisoned".into()))?;
        writeln!(f, "{line}")
            .and_then(|()| f.flush())
            .map_err(|e| w(e.to_string()))
    }
}

/// Flies every scenario with every strategy; `progress` is told after each flight. With a
/// `checkpoint`, its kept flights are taken as they are and every new one is recorded.
pub fn run(
    show: Arc<Show>,
    cfg: &Config,
    run: &RunParams,
    checkpoint: Option<&Checkpoint>,
    progress: &indicatif::ProgressBar,
) -> Result<Report, EvalError> {
    let (lo, hi) = run.fallen;
    if lo == 0 || lo > hi || hi > show.drones().len() {
        return Err(EvalError::Args(format!(
            "--fallen {lo}-{hi}: need 1 ≤ lo ≤ hi ≤ {} (the show's drones)",
            show.drones().len()
        )));
    }
    if run.scenarios == 0 {
        return Err(EvalError::Args("--scenarios must be at least 1".into()));
    }
    let params = StrategyParams::from_config(cfg);
    let eval = EvalConfig {
        grid: cfg.grid,
        body: cfg.drone,
        replan_interval: run.replan_interval,
        detection_interval: run.detection_interval,
        latency_s: run.latency_s,
        reaction_s: showguard_sim::evaluate::reaction_time(&cfg.drone, cfg.limits.max_accel),
        ..EvalConfig::default()
    };
    let jobs = run.jobs.clamp(1, run.scenarios);
    // Each worker takes the next scenario and flies it with every strategy; rows are put
    // back in (scenario, strategy) order, so the report is the same for any `jobs`.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let worker = || -> Result<Vec<(usize, usize, Row)>, EvalError> {
        let mut built = run
            .strategies
            .iter()
            .map(|n| strategies::build(n, &params))
            .collect::<Result<Vec<_>, _>>()?;
        let mut rows = Vec::new();
        loop {
            let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if k >= run.scenarios {
                return Ok(rows);
            }
            let index = run.first + k;
            let (sc, layout) = scenario(&show, run, index)?;
            for (i, s) in built.iter_mut().enumerate() {
                if let Some(r) = checkpoint.and_then(|c| c.get(index, s.name())) {
                    if r.seed != sc.seed {
                        return Err(EvalError::Args(format!(
                            "checkpoint: scenario {index} has seed {} there, {} here",
                            r.seed, sc.seed
                        )));
                    }
                    rows.push((k, i, r.clone()));
                    progress.inc(1);
                    continue;
                }
                progress.set_message(format!("scenario {index}: {}", s.name()));
                let outcome = evaluate::<std::io::Sink>(&sc, s.as_mut(), &eval, None)?;
                let row = Row {
                    scenario: index,
                    seed: sc.seed,
                    layout,
                    fallen: sc.failures.len(),
                    outcome,
                };
                if let Some(c) = checkpoint {
                    c.record(&row)?;
                }
                rows.push((k, i, row));
                progress.inc(1);
            }
        }
    };
    let parts = crossbeam::thread::scope(|scope| {
        let handles: Vec<_> = (0..jobs).map(|_| scope.spawn(|_| worker())).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| EvalError::Args("an evaluation worker panicked".into()))
            })
            .collect::<Vec<_>>()
    })
    .map_err(|_| EvalError::Args("an evaluation worker panicked".into()))?;
    let mut rows = Vec::new();
    for part in parts {
        rows.extend(part??);
    }
    rows.sort_by_key(|(k, i, _)| (*k, *i));
    Ok(summarize(
        &show,
        run,
        rows.into_iter().map(|(_, _, r)| r).collect(),
    ))
}

fn summarize(show: &Show, run: &RunParams, rows: Vec<Row>) -> Report {
    let mut out: Vec<StrategySummary> = run
        .strategies
        .iter()
        .map(|name| {
            let mine: Vec<&Outcome> = rows
                .iter()
                .filter(|r| &r.outcome.strategy == name)
                .map(|r| &r.outcome)
                .collect();
            let rate = |f: &dyn Fn(&Outcome) -> Option<bool>| {
                let v: Vec<bool> = mine.iter().filter_map(|o| f(o)).collect();
                (!v.is_empty()).then(|| v.iter().filter(|b| **b).count() as f64 / v.len() as f64)
            };
            let mut ms: Vec<f64> = mine.iter().flat_map(|o| o.response_ms.iter().copied()).collect();
            ms.sort_by(f64::total_cmp);
            let paths: Vec<f64> = mine.iter().flat_map(|o| o.path_m.iter().copied()).collect();
            let expected: Vec<f64> = mine.iter().filter_map(|o| o.expected_hits).collect();
            let vacancies: usize = mine.iter().map(|o| o.vacancies).sum();
            let qualifying: Vec<&&Outcome> = mine
                .iter()
                .filter(|o| o.vacancies > 0 && o.hidden >= o.vacancies)
                .collect();
            let q_vac: usize = qualifying.iter().map(|o| o.vacancies).sum();
            let mut rec_s: Vec<f64> = mine.iter().filter_map(|o| o.recovery_s).collect();
            rec_s.sort_by(f64::total_cmp);
            StrategySummary {
                strategy: name.clone(),
                scenarios: mine.len(),
                secondary_hits: mine.iter().map(|o| o.secondary_hits).sum(),
                hits_undetected: mine.iter().map(|o| o.hits_undetected).sum(),
                hits_on_planned: mine.iter().map(|o| o.hits_on_planned).sum(),
                hits_within_reaction: mine.iter().map(|o| o.hits_within_reaction).sum(),
                hits_plan_late: mine.iter().map(|o| o.hits_plan_late).sum(),
                cascades: mine.iter().map(|o| o.cascade_failures).sum(),
                hits_vs_do_nothing: None,
                expected_hits: (!expected.is_empty()).then(|| expected.iter().sum()),
                valid_rate: rate(&|o| o.plan_valid),
                collision_free_rate: rate(&|o| o.plan_collision_free),
                parked_rate: {
                    let planned: usize = mine.iter().map(|o| o.planned_drones).sum();
                    (planned > 0)
                        .then(|| mine.iter().map(|o| o.parked).sum::<usize>() as f64 / planned as f64)
                },
                conflicts: mine.iter().map(|o| o.active_conflicts).sum(),
                mean_path_m: (!paths.is_empty()).then(|| paths.iter().sum::<f64>() / paths.len() as f64),
                plan_ms_p50: percentile(&ms, 0.5),
                plan_ms_p99: percentile(&ms, 0.99),
                responses: ms.len(),
                vacancies_refilled_rate: (vacancies > 0)
                    .then(|| mine.iter().map(|o| o.refilled).sum::<usize>() as f64 / vacancies as f64),
                vacancies_refilled_rate_qualifying: (q_vac > 0)
                    .then(|| qualifying.iter().map(|o| o.refilled).sum::<usize>() as f64 / q_vac as f64),
                qualifying_scenarios: qualifying.len(),
                recovery_collision_free_rate: rate(&|o| o.recovery_collision_free),
                recovery_s_p50: (!rec_s.is_empty()).then(|| percentile(&rec_s, 0.5)),
                recovery_s_max: rec_s.last().copied(),
                max_transit_s: mine.iter().filter_map(|o| o.max_transit_s).max_by(f64::total_cmp),
            }
        })
        .collect();
    let hits_of = |out: &[StrategySummary], name: &str| {
        out.iter().find(|s| s.strategy == name).map(|s| s.secondary_hits)
    };
    if let Some(base) = hits_of(&out, "do-nothing").filter(|h| *h > 0) {
        for s in &mut out {
            s.hits_vs_do_nothing = Some(s.secondary_hits as f64 / base as f64);
        }
    }
    let hits = |name: &str| hits_of(&out, name);
    let acceptance = match (
        hits("do-nothing"),
        hits("rrt-dag-learned"),
        hits("rrt-dag-oracle"),
    ) {
        (Some(d), Some(l), Some(o)) => {
            let learned = out.iter().find(|s| s.strategy == "rrt-dag-learned");
            let clean = learned.is_some_and(|s| {
                s.valid_rate.unwrap_or(1.0) == 1.0
                    && s.collision_free_rate.unwrap_or(1.0) == 1.0
                    && s.conflicts == 0
            });
            Some(Acceptance {
                do_nothing_hits: d,
                learned_hits: l,
                oracle_hits: o,
                within_10_percent_of_do_nothing: l as f64 <= 0.10 * d as f64,
                within_oracle_plus_2_percent: l as f64 <= o as f64 + 0.02 * d as f64,
                learned_all_valid_no_conflicts: clean,
            })
        }
        _ => None,
    };
    Report {
        drones: show.drones().len(),
        scenarios: run.scenarios,
        seed: run.seed,
        fallen: [run.fallen.0, run.fallen.1],
        layouts: run.layouts,
        latency_s: run.latency_s,
        strategies: out,
        acceptance,
        rows,
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "—".into(), |x| format!("{x:.digits$}"))
}

impl Report {
    /// The markdown table (also the readable output).
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Strategies: {} scenarios, {} drones, {}–{} failing ({:?} layouts), seed {}, answers taking effect {} s after each call\n\n",
            self.scenarios,
            self.drones,
            self.fallen[0],
            self.fallen[1],
            self.layouts,
            self.seed,
            self.latency_s
        );
        s.push_str(
            "| strategy | secondary hits | vs do-nothing | by undetected drones | on planned drones | within reaction time | plan too late | cascades | expected hits | valid | parked | collision-free | active conflicts | mean path m | plan ms p50 | plan ms p99 | refilled | refilled where hidden ≥ vacancies | recovery collision-free | recovery s p50 | recovery s max | max transit s |\n\
             |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        );
        for r in &self.strategies {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {} | {} | {} | {} | {} | {} |",
                r.strategy,
                r.secondary_hits,
                r.hits_vs_do_nothing
                    .map_or_else(|| "—".into(), |x| format!("{:.1} %", 100.0 * x)),
                r.hits_undetected,
                r.hits_on_planned,
                r.hits_within_reaction,
                r.hits_plan_late,
                r.cascades,
                opt(r.expected_hits, 1),
                opt(r.valid_rate, 3),
                opt(r.parked_rate, 3),
                opt(r.collision_free_rate, 3),
                r.conflicts,
                opt(r.mean_path_m, 1),
                r.plan_ms_p50,
                r.plan_ms_p99,
                r.vacancies_refilled_rate
                    .map_or_else(|| "—".into(), |x| format!("{:.1} %", 100.0 * x)),
                r.vacancies_refilled_rate_qualifying.map_or_else(
                    || "—".into(),
                    |x| format!("{:.1} % ({} sc.)", 100.0 * x, r.qualifying_scenarios)
                ),
                opt(r.recovery_collision_free_rate, 3),
                opt(r.recovery_s_p50, 1),
                opt(r.recovery_s_max, 1),
                opt(r.max_transit_s, 1)
            );
        }
        if let Some(a) = &self.acceptance {
            let mark = |b: bool| if b { "yes" } else { "NO" };
            let _ = write!(
                s,
                "\nAcceptance: rrt-dag-learned {} hits vs do-nothing {} (≤ 10 %: {}), oracle {} (≤ oracle + 2 % of do-nothing: {}); all learned plans valid, collision-free, no active conflicts: {}\n",
                a.learned_hits,
                a.do_nothing_hits,
                mark(a.within_10_percent_of_do_nothing),
                a.oracle_hits,
                mark(a.within_oracle_plus_2_percent),
                mark(a.learned_all_valid_no_conflicts)
            );
        }
        s
    }

    /// `results.csv`: one row per scenario and strategy.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "scenario,seed,layout,fallen,strategy,detected,secondary_hits,hits_undetected,hits_on_planned,hits_within_reaction,hits_plan_late,cascade_failures,active_conflicts,down,planned_drones,parked,plan_collision_free,plan_valid,responses,plan_ms_max,expected_hits,mean_path_m,vacancies,refilled,hidden,recovery_collision_free,recovery_s,max_transit_s\n",
        );
        let b = |v: Option<bool>| v.map_or(String::new(), |x| x.to_string());
        for r in &self.rows {
            let o = &r.outcome;
            let max_ms = o.response_ms.iter().copied().fold(0.0, f64::max);
            let path = (!o.path_m.is_empty()).then(|| o.path_m.iter().sum::<f64>() / o.path_m.len() as f64);
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.1},{},{},{},{},{},{},{},{}",
                r.scenario,
                r.seed,
                match r.layout {
                    Layout::Clustered => "clustered",
                    Layout::Uniform => "uniform",
                },
                r.fallen,
                o.strategy,
                o.detected,
                o.secondary_hits,
                o.hits_undetected,
                o.hits_on_planned,
                o.hits_within_reaction,
                o.hits_plan_late,
                o.cascade_failures,
                o.active_conflicts,
                o.down,
                o.planned_drones,
                o.parked,
                b(o.plan_collision_free),
                b(o.plan_valid),
                o.responses,
                max_ms,
                o.expected_hits.map_or(String::new(), |x| format!("{x:.3}")),
                path.map_or(String::new(), |x| format!("{x:.2}")),
                o.vacancies,
                o.refilled,
                o.hidden,
                b(o.recovery_collision_free),
                o.recovery_s.map_or(String::new(), |x| format!("{x:.2}")),
                o.max_transit_s.map_or(String::new(), |x| format!("{x:.2}"))
            );
        }
        s
    }

    /// Writes `results.csv`, `strategies.md` and `strategies.png` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), EvalError> {
        let w = |path: &Path, detail: String| EvalError::Write {
            path: path.display().to_string(),
            detail,
        };
        std::fs::create_dir_all(dir).map_err(|e| w(dir, e.to_string()))?;
        for (name, text) in [("results.csv", self.csv()), ("strategies.md", self.markdown())] {
            let p = dir.join(name);
            std::fs::write(&p, text).map_err(|e| w(&p, e.to_string()))?;
        }
        let png = dir.join("strategies.png");
        let names: Vec<String> = self.strategies.iter().map(|s| s.strategy.clone()).collect();
        let per = |f: &dyn Fn(&StrategySummary) -> f64| self.strategies.iter().map(f).collect::<Vec<f64>>();
        let k = self.scenarios.max(1) as f64;
        bars_png(
            &png,
            &format!(
                "Evacuation strategies on {} scenarios ({} drones, {}–{} failing, seed {})",
                self.scenarios, self.drones, self.fallen[0], self.fallen[1], self.seed
            ),
            "strategy",
            &names,
            &[
                BarPanel {
                    title: "Realized secondary hits per scenario (lower is better)".into(),
                    y_label: "secondary hits / scenario".into(),
                    values: per(&|s| s.secondary_hits as f64 / k),
                },
                BarPanel {
                    title: "Cascade failures per scenario".into(),
                    y_label: "drones knocked out / scenario".into(),
                    values: per(&|s| s.cascades as f64 / k),
                },
                BarPanel {
                    title: "Planning time per call, p50".into(),
                    y_label: "ms".into(),
                    values: per(&|s| s.plan_ms_p50),
                },
            ],
            (1400, 1200),
        )
        .map_err(|e| w(&png, e.to_string()))?;
        Ok(())
    }
}
