//! `showguard bench predictor`: predict() latency of the learned model against the
//! baselines on the same inputs.

use anyhow::{Context, Result};
use serde::Serialize;
use showguard_predictor::baseline::{Ballistic, ConstantVelocity};
use showguard_predictor::features::episode_input;
use showguard_predictor::learned::Learned;
use showguard_predictor::{FallenInput, Predictor, RolloutSpec};
use showguard_sim::dataset::{DatasetParams, generate_dataset};
use std::path::Path;
use std::time::Instant;

/// One model's timings.
#[derive(Debug, Clone, Serialize)]
pub struct ModelTiming {
    /// Model name.
    pub model: String,
    /// Median predict() time, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Mean, ms.
    pub mean_ms: f64,
    /// Rollout steps (fallen × rollouts × steps) per second at the mean.
    pub rollout_steps_per_s: f64,
    /// Median relative to the first model (the learned one).
    pub ratio_to_learned: f64,
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize)]
pub struct PredictorBench {
    /// Fallen drones per call.
    pub fallen: usize,
    /// Rollouts per drone.
    pub rollouts: usize,
    /// Steps per rollout.
    pub steps: usize,
    /// Timed calls per model (after one warm-up call).
    pub iterations: usize,
    /// Per model, learned first.
    pub models: Vec<ModelTiming>,
}

impl PredictorBench {
    /// A readable table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "predict(): {} fallen × {} rollouts × {} steps, {} calls per model\n\n{:<10} {:>9} {:>9} {:>9} {:>16} {:>8}\n",
            self.fallen,
            self.rollouts,
            self.steps,
            self.iterations,
            "model",
            "p50 ms",
            "p99 ms",
            "mean ms",
            "rollout-steps/s",
            "ratio"
        );
        for m in &self.models {
            s.push_str(&format!(
                "{:<10} {:>9.2} {:>9.2} {:>9.2} {:>16.3e} {:>8.3}\n",
                m.model, m.p50_ms, m.p99_ms, m.mean_ms, m.rollout_steps_per_s, m.ratio_to_learned
            ));
        }
        s
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Times `iterations` predict() calls of each model on `fallen` drones from a small
/// simulated dataset; `model` overrides the built-in weights.
pub fn run(
    fallen: usize,
    rollouts: usize,
    steps: usize,
    iterations: usize,
    model: Option<&Path>,
    bar: &indicatif::ProgressBar,
) -> Result<PredictorBench> {
    let ds = generate_dataset(
        &DatasetParams {
            episodes: fallen.max(1),
            seed: 4242,
            shows: 1,
            show_drones: 200,
            max_future_steps: 10,
            // Windows at detection, as the first prediction of each fallen drone.
            late_share: 0.0,
            ..DatasetParams::default()
        },
        None,
    )
    .context("generating the benchmark's fallen drones")?;
    let inputs: Vec<FallenInput> = ds
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| FallenInput {
            drone: i as u32,
            ..episode_input(e)
        })
        .collect();
    let mut models: Vec<Box<dyn Predictor>> = vec![
        Box::new(Learned::load(model)?),
        Box::new(ConstantVelocity::default()),
        Box::new(Ballistic::default()),
    ];
    bar.set_length((models.len() * (iterations + 1)) as u64);
    let mut out = Vec::new();
    for m in &mut models {
        let mut times = Vec::with_capacity(iterations);
        for it in 0..=iterations {
            let spec = RolloutSpec {
                n: rollouts,
                horizon: steps,
                dt: 0.1,
                seed: it as u64,
            };
            let t0 = Instant::now();
            let sets = m.predict(&inputs, &spec)?;
            let dt = t0.elapsed().as_secs_f64() * 1e3;
            anyhow::ensure!(
                sets.len() == inputs.len(),
                "{} returned {} sets",
                m.name(),
                sets.len()
            );
            if it > 0 {
                times.push(dt);
            }
            bar.inc(1);
        }
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
        out.push(ModelTiming {
            model: m.name().to_string(),
            p50_ms: percentile(&times, 0.5),
            p99_ms: percentile(&times, 0.99),
            mean_ms: mean,
            rollout_steps_per_s: (inputs.len() * rollouts * steps) as f64 / (mean / 1e3),
            ratio_to_learned: 1.0,
        });
    }
    let base = out.first().map_or(1.0, |m| m.p50_ms);
    for m in &mut out {
        m.ratio_to_learned = m.p50_ms / base;
    }
    Ok(PredictorBench {
        fallen: inputs.len(),
        rollouts,
        steps,
        iterations,
        models: out,
    })
}
