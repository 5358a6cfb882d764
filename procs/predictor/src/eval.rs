//! Evaluation of predictors on a held-out dataset (`showguard eval predictor`).
//!
//! Every episode is given to each predictor exactly as the stage would give it (its window
//! and neighbours as a [`FallenInput`]; the label only groups the results). Episodes are
//! predicted in chunks of [`EvalParams::chunk`] fallen drones (one incident's worth), with
//! `N` rollouts of `H` steps each. Per episode:
//!
//! * **truth**: the true future over the horizon: `future[0..min(len, H)]`; when the episode
//!   ends on the ground before the horizon the drone lies there, so the truth is padded with
//!   its last position up to `H` steps; when it leaves the stage the truth stops there. Let
//!   `K` be the truth's length; rollout point `k` (step `detection + k`) is compared with
//!   truth point `k − 1`, `k = 1..=K`.
//! * **ADE / FDE**: per rollout the mean (final, at `k = K`) Euclidean error; `ade`/`fde`
//!   average over the rollouts, `min_ade`/`min_fde` take the best rollout (best-of-N).
//! * **NLL**: at every step a diagonal Gaussian is fitted to the N rollout positions (scale
//!   floor [`NLL_SIGMA_FLOOR`]) and the truth's negative log-density is averaged over the
//!   steps (nats); the same sample-based density for every model, learned or not.
//! * **coverage**: the fusion stage's fall zone of the drone (tiles with `Pr > 0`, from
//!   [`showguard_fusion::fall_occupancy_with_margin`] on the shared grid and body
//!   footprints, with the configured rollout margin) on a stage enclosing the truth (5 m
//!   margin); the share of the truth's footprint tiles it contains; **mean_pr**: the mean
//!   `Pr` on the truth's tiles.
//!
//! Overall and per-mode values are means over episodes.

use crate::features::episode_input;
use crate::{FallenInput, Predictor, RolloutSet, RolloutSpec};
use nalgebra::Point3;
use serde::Serialize;
use showguard_fusion::{DroneRollouts, fall_occupancy_with_margin};
use showguard_shared::footprint::{Body, Footprint};
use showguard_shared::grid::{Grid, GridSpec, Stage};
use showguard_shared::trajectory::Trajectory;
use showguard_sim::dataset::{Dataset, EndingKind, Episode, Label};
use showguard_sim::dynamics::FailureClass;
use std::collections::BTreeMap;
use std::time::Instant;

/// Floor of the per-step Gaussian scale of the NLL, m.
pub const NLL_SIGMA_FLOOR: f64 = 0.1;

/// The hidden modes, in report order.
pub const MODES: [&str; 4] = ["drop", "land", "land_no_gps", "rtl"];

/// Name of an episode's hidden mode (`drop`, `land`, `land_no_gps`, `rtl`).
pub fn mode_name(l: &Label) -> &'static str {
    match (l.class, l.gps) {
        (FailureClass::Drop, _) => "drop",
        (FailureClass::Land, true) => "land",
        (FailureClass::Land, false) => "land_no_gps",
        (FailureClass::Rtl, _) => "rtl",
    }
}

/// How to evaluate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalParams {
    /// Rollouts per drone.
    pub n: usize,
    /// Horizon, steps.
    pub horizon: usize,
    /// Seed of the rollouts.
    pub seed: u64,
    /// Fallen drones per predict call.
    pub chunk: usize,
    /// Grid cell and step.
    pub grid: GridSpec,
    /// Drone body.
    pub body: Body,
    /// Margin of the rollouts' footprints in the fall zone (`fusion.rollout_margin`), m.
    pub rollout_margin: f64,
    /// Episodes per mode kept as plot examples (with their rollouts).
    pub examples_per_mode: usize,
}

impl Default for EvalParams {
    fn default() -> Self {
        Self {
            n: 64,
            horizon: 200,
            seed: 1,
            chunk: 40,
            grid: GridSpec::default(),
            body: Body::default(),
            rollout_margin: 0.0,
            examples_per_mode: 1,
        }
    }
}

/// Metrics of a group of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct Metrics {
    /// Episodes.
    pub episodes: usize,
    /// Mean displacement error, m.
    pub ade: f64,
    /// Final displacement error, m.
    pub fde: f64,
    /// Best-of-N ADE, m.
    pub min_ade: f64,
    /// Best-of-N FDE, m.
    pub min_fde: f64,
    /// Sample-based NLL, nats per step.
    pub nll: f64,
    /// Share of the truth's tiles inside the predicted fall zone.
    pub coverage: f64,
    /// Mean Pr on the truth's tiles.
    pub mean_pr: f64,
}

impl Metrics {
    fn add(&mut self, o: &Metrics) {
        self.episodes += 1;
        self.ade += o.ade;
        self.fde += o.fde;
        self.min_ade += o.min_ade;
        self.min_fde += o.min_fde;
        self.nll += o.nll;
        self.coverage += o.coverage;
        self.mean_pr += o.mean_pr;
    }

    fn mean(mut self) -> Self {
        let n = self.episodes.max(1) as f64;
        self.ade /= n;
        self.fde /= n;
        self.min_ade /= n;
        self.min_fde /= n;
        self.nll /= n;
        self.coverage /= n;
        self.mean_pr /= n;
        self
    }
}

/// One model's results.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelReport {
    /// Model name.
    pub model: String,
    /// Overall, flattened into the model's JSON object.
    #[serde(flatten)]
    pub overall: Metrics,
    /// Per hidden mode.
    pub per_mode: BTreeMap<String, Metrics>,
    /// Total predict() time, seconds.
    pub predict_s: f64,
}

/// An example episode with every model's first rollouts, for plots.
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    /// Its hidden mode.
    pub mode: &'static str,
    /// The window (reported positions).
    pub window: Vec<Point3<f64>>,
    /// The truth over the horizon (from the step after detection).
    pub truth: Vec<Point3<f64>>,
    /// Per model (same order as the reports): some rollouts.
    pub rollouts: Vec<Vec<Vec<Point3<f64>>>>,
}

/// The whole evaluation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// Per model.
    pub models: Vec<ModelReport>,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Rollouts per drone.
    pub rollouts: usize,
    /// Horizon, s.
    pub horizon_s: f64,
    /// Plot examples.
    #[serde(skip)]
    pub examples: Vec<Example>,
}

/// Why evaluation fails.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A predictor failed.
    #[error("predictor {model}: {source}")]
    Predict {
        /// The model.
        model: String,
        /// Its error.
        source: crate::PredictError,
    },
    /// The dataset has no usable episode.
    #[error("evaluation: {0}")]
    Invalid(String),
}

/// The truth of an episode over `horizon` steps (see the module documentation).
pub fn truth_of(ep: &Episode, horizon: usize) -> Vec<Point3<f64>> {
    let mut t: Vec<Point3<f64>> = ep
        .future
        .iter()
        .take(horizon)
        .map(|q| Point3::from(q.map(f64::from)))
        .collect();
    if ep.ending == EndingKind::Ground
        && let Some(&last) = t.last()
    {
        t.resize(horizon, last);
    }
    t
}

fn gaussian_nll(paths: &[Vec<Point3<f64>>], truth: &[Point3<f64>]) -> f64 {
    let n = paths.len() as f64;
    let mut total = 0.0;
    for (k, q) in truth.iter().enumerate() {
        let step = k + 1;
        for a in 0..3 {
            let mean = paths.iter().map(|p| p[step][a]).sum::<f64>() / n;
            let var = paths.iter().map(|p| (p[step][a] - mean).powi(2)).sum::<f64>() / n;
            let var = var.max(NLL_SIGMA_FLOOR * NLL_SIGMA_FLOOR);
            total += 0.5 * ((q[a] - mean).powi(2) / var + (2.0 * std::f64::consts::PI * var).ln());
        }
    }
    total / truth.len().max(1) as f64
}

/// Metrics of one episode's rollouts against its truth; the fall zone of the coverage is
/// drawn with the rollouts' footprints `margin` metres wider than `body`.
pub fn episode_metrics(
    set: &RolloutSet,
    truth: &[Point3<f64>],
    grid: &GridSpec,
    body: &Body,
    margin: f64,
) -> Metrics {
    let k_max = truth
        .len()
        .min(set.paths.first().map_or(0, |p| p.len().saturating_sub(1)));
    let truth = &truth[..k_max];
    let n = set.paths.len().max(1) as f64;
    let (mut ade, mut fde, mut min_ade, mut min_fde) = (0.0, 0.0, f64::INFINITY, f64::INFINITY);
    for p in &set.paths {
        let a = truth
            .iter()
            .enumerate()
            .map(|(k, q)| (p[k + 1] - q).norm())
            .sum::<f64>()
            / k_max.max(1) as f64;
        let f = truth.last().map_or(0.0, |q| (p[k_max] - q).norm());
        ade += a;
        fde += f;
        min_ade = min_ade.min(a);
        min_fde = min_fde.min(f);
    }
    let nll = gaussian_nll(&set.paths, truth);
    let (coverage, mean_pr) = coverage(set, truth, grid, body, margin);
    Metrics {
        episodes: 1,
        ade: ade / n,
        fde: fde / n,
        min_ade,
        min_fde,
        nll,
        coverage,
        mean_pr,
    }
}

/// Fall-zone coverage and mean Pr of the truth's tiles.
fn coverage(
    set: &RolloutSet,
    truth: &[Point3<f64>],
    spec: &GridSpec,
    body: &Body,
    margin: f64,
) -> (f64, f64) {
    let start = set.paths.first().and_then(|p| p.first()).copied();
    let pts: Vec<Point3<f64>> = truth.iter().copied().chain(start).collect();
    let Some(stage) = Stage::enclosing(&pts, 5.0) else {
        return (0.0, 0.0);
    };
    let Ok(grid) = Grid::new(stage, *spec) else {
        return (0.0, 0.0);
    };
    let Ok(traj) = Trajectory::new(set.start_step + 1, truth.to_vec()) else {
        return (0.0, 0.0);
    };
    let Ok(fp) = Footprint::of_trajectory(&grid, body, &traj) else {
        return (0.0, 0.0);
    };
    let r = DroneRollouts {
        drone: set.drone,
        start_step: set.start_step,
        paths: &set.paths,
    };
    let Ok(occ) = fall_occupancy_with_margin(&grid, body, margin, &r) else {
        return (0.0, 0.0);
    };
    if fp.is_empty() {
        return (0.0, 0.0);
    }
    let (mut inside, mut pr) = (0usize, 0.0);
    for &t in fp.tiles() {
        let p = occ.get(t);
        if p > 0.0 {
            inside += 1;
        }
        pr += p;
    }
    let m = fp.len() as f64;
    (inside as f64 / m, pr / m)
}

/// Evaluates `models` on `ds`; `progress` is called with the episodes done.
pub fn evaluate(
    ds: &Dataset,
    models: &mut [Box<dyn Predictor>],
    p: &EvalParams,
    progress: &mut dyn FnMut(usize),
) -> Result<EvalReport, EvalError> {
    let episodes: Vec<&Episode> = ds
        .episodes
        .iter()
        .filter(|e| !e.window.is_empty() && !e.future.is_empty())
        .collect();
    if episodes.is_empty() {
        return Err(EvalError::Invalid(
            "the dataset has no episode with a window and a future".into(),
        ));
    }
    let mut sums: Vec<(Metrics, BTreeMap<String, Metrics>, f64)> =
        models.iter().map(|_| Default::default()).collect();
    let mut examples: Vec<Example> = Vec::new();
    let mut per_mode_examples: BTreeMap<&str, usize> = BTreeMap::new();
    let mut done = 0usize;
    for (ci, chunk) in episodes.chunks(p.chunk.max(1)).enumerate() {
        let inputs: Vec<FallenInput> = chunk.iter().map(|e| episode_input(e)).collect();
        let truths: Vec<Vec<Point3<f64>>> = chunk.iter().map(|e| truth_of(e, p.horizon)).collect();
        let spec = RolloutSpec {
            n: p.n,
            horizon: p.horizon,
            dt: p.grid.dt,
            seed: p.seed.wrapping_add(ci as u64),
        };
        let mut chunk_sets: Vec<Vec<RolloutSet>> = Vec::with_capacity(models.len());
        for (mi, m) in models.iter_mut().enumerate() {
            let t0 = Instant::now();
            let sets = m.predict(&inputs, &spec).map_err(|source| EvalError::Predict {
                model: m.name().to_string(),
                source,
            })?;
            sums[mi].2 += t0.elapsed().as_secs_f64();
            for ((set, truth), ep) in sets.iter().zip(&truths).zip(chunk) {
                let em = episode_metrics(set, truth, &p.grid, &p.body, p.rollout_margin);
                sums[mi].0.add(&em);
                sums[mi]
                    .1
                    .entry(mode_name(&ep.label).to_string())
                    .or_default()
                    .add(&em);
            }
            chunk_sets.push(sets);
        }
        for (i, ep) in chunk.iter().enumerate() {
            let mode = mode_name(&ep.label);
            let c = per_mode_examples.entry(mode).or_default();
            if *c < p.examples_per_mode {
                *c += 1;
                examples.push(Example {
                    mode,
                    window: inputs[i].window.iter().map(|w| w.p).collect(),
                    truth: truths[i].clone(),
                    rollouts: chunk_sets
                        .iter()
                        .map(|s| s[i].paths.iter().take(16).cloned().collect())
                        .collect(),
                });
            }
        }
        done += chunk.len();
        progress(done);
    }
    examples.sort_by_key(|e| MODES.iter().position(|m| *m == e.mode));
    let reports = models
        .iter()
        .zip(sums)
        .map(|(m, (all, modes, secs))| ModelReport {
            model: m.name().to_string(),
            overall: all.mean(),
            per_mode: modes.into_iter().map(|(k, v)| (k, v.mean())).collect(),
            predict_s: secs,
        })
        .collect();
    Ok(EvalReport {
        models: reports,
        episodes: done,
        rollouts: p.n,
        horizon_s: p.horizon as f64 * p.grid.dt,
        examples,
    })
}

impl EvalReport {
    /// The report as markdown tables: overall, then one per mode.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "Predictor evaluation: {} episodes, {} rollouts, horizon {:.0} s\n\n",
            self.episodes, self.rollouts, self.horizon_s
        );
        let header = "| model | episodes | ADE m | FDE m | minADE m | minFDE m | NLL | coverage | mean Pr |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n";
        let row = |name: &str, m: &Metrics| {
            format!(
                "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.3} |\n",
                name, m.episodes, m.ade, m.fde, m.min_ade, m.min_fde, m.nll, m.coverage, m.mean_pr
            )
        };
        s.push_str("### overall\n\n");
        s.push_str(header);
        for m in &self.models {
            s.push_str(&row(&m.model, &m.overall));
        }
        for mode in MODES {
            if self.models.iter().all(|m| !m.per_mode.contains_key(mode)) {
                continue;
            }
            s.push_str(&format!("\n### {mode}\n\n"));
            s.push_str(header);
            for m in &self.models {
                if let Some(x) = m.per_mode.get(mode) {
                    s.push_str(&row(&m.model, x));
                }
            }
        }
        s.push_str("\npredict() time: ");
        s.push_str(
            &self
                .models
                .iter()
                .map(|m| format!("{} {:.2} s", m.model, m.predict_s))
                .collect::<Vec<_>>()
                .join(", "),
        );
        s.push('\n');
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baseline::{Ballistic, ConstantVelocity};
    use crate::learned::Learned;
    use showguard_sim::dataset::{DatasetParams, generate_dataset};

    #[test]
    fn perfect_rollouts_score_perfectly() {
        let truth: Vec<Point3<f64>> = (1..=30)
            .map(|k| Point3::new(0.3 * f64::from(k), 0.0, 30.0 - 0.5 * f64::from(k)))
            .collect();
        let mut path = vec![Point3::new(0.0, 0.0, 30.0)];
        path.extend(truth.iter().copied());
        let set = RolloutSet {
            drone: 1,
            start_step: 100,
            paths: vec![path.clone(); 4],
        };
        let m = episode_metrics(&set, &truth, &GridSpec::default(), &Body::default(), 0.0);
        assert!(m.ade < 1e-12 && m.fde < 1e-12 && m.min_ade < 1e-12);
        assert!((m.coverage - 1.0).abs() < 1e-12 && (m.mean_pr - 1.0).abs() < 1e-12);
        // Shifted 5 m: errors 5 m, no coverage.
        let shifted: Vec<Point3<f64>> = path
            .iter()
            .map(|q| q + nalgebra::Vector3::new(0.0, 5.0, 0.0))
            .collect();
        let set = RolloutSet {
            paths: vec![shifted],
            ..set
        };
        let m = episode_metrics(&set, &truth, &GridSpec::default(), &Body::default(), 0.0);
        assert!((m.ade - 5.0).abs() < 1e-9 && (m.min_fde - 5.0).abs() < 1e-9);
        assert_eq!(m.coverage, 0.0);
    }

    #[test]
    fn evaluates_three_models_per_mode() {
        let ds = generate_dataset(
            &DatasetParams {
                episodes: 24,
                seed: 77,
                shows: 1,
                show_drones: 60,
                max_future_steps: 300,
                ..DatasetParams::default()
            },
            None,
        )
        .unwrap();
        let mut models: Vec<Box<dyn Predictor>> = vec![
            Box::new(Learned::builtin().unwrap()),
            Box::new(ConstantVelocity::default()),
            Box::new(Ballistic::default()),
        ];
        let p = EvalParams {
            n: 8,
            horizon: 60,
            chunk: 10,
            ..EvalParams::default()
        };
        let r = evaluate(&ds, &mut models, &p, &mut |_| {}).unwrap();
        assert_eq!(r.episodes, 24);
        assert_eq!(r.models.len(), 3);
        for m in &r.models {
            assert_eq!(m.overall.episodes, 24);
            assert_eq!(m.per_mode.values().map(|x| x.episodes).sum::<usize>(), 24);
            assert!(m.overall.min_ade <= m.overall.ade + 1e-9);
            assert!((0.0..=1.0).contains(&m.overall.coverage));
        }
        assert!(!r.examples.is_empty());
        let md = r.markdown();
        assert!(
            md.contains("| learned |") && md.contains("| cv |") && md.contains("| ballistic |"),
            "{md}"
        );
    }
}
