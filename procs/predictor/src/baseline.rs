//! Baseline predictors: simple physics that really works, kept to judge the learned model.
//!
//! * [`Ballistic`]: the fallen drone has lost thrust; it falls under gravity and quadratic
//!   drag from its last reported velocity, with a random drag coefficient and a random
//!   lateral (tumble, wind) acceleration per rollout.
//! * [`ConstantVelocity`]: the drone keeps its last reported velocity, plus a random-walk
//!   acceleration per rollout (Schöller et al. 2020: "What the constant velocity model can
//!   teach us about pedestrian motion prediction").
//!
//! Both stop a rollout at ground contact (z = 0, then the drone stays there) or at the end of
//! the horizon.

use crate::{FallenInput, PredictError, Predictor, RolloutSet, RolloutSpec};
use nalgebra::{Point3, Vector3};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use showguard_shared::G;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// Per-drone RNG so that each fallen drone's rollouts do not depend on the others.
fn drone_rng(seed: u64, drone: u32) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ (u64::from(drone).wrapping_mul(0x9E37_79B9_7F4A_7C15)))
}

/// Ballistic fall with drag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ballistic {
    /// Terminal speed of the level airframe, m/s (sets the drag constant `g / v_t²`).
    pub terminal_speed: f64,
    /// Relative spread of the drag (uniform ±).
    pub drag_spread: f64,
    /// Standard deviation of the lateral acceleration, m/s² (constant per rollout).
    pub lateral_sigma: f64,
}

impl Default for Ballistic {
    fn default() -> Self {
        Self {
            terminal_speed: 12.6,
            drag_spread: 0.3,
            lateral_sigma: 1.0,
        }
    }
}

/// Constant velocity with a random-walk acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantVelocity {
    /// Standard deviation of the acceleration noise per √s, m/s^(5/2).
    pub accel_sigma: f64,
}

impl Default for ConstantVelocity {
    fn default() -> Self {
        Self { accel_sigma: 1.0 }
    }
}

/// Last reported position and a velocity estimate from the window (least noisy: the mean
/// velocity over the last few samples).
fn last_state(input: &FallenInput, dt: f64) -> Result<(Point3<f64>, Vector3<f64>), PredictError> {
    let w = &input.window;
    let Some(last) = w.last() else {
        return Err(PredictError::EmptyWindow { drone: input.drone });
    };
    let k = w.len().min(5);
    let v = if k >= 2 {
        (last.p - w[w.len() - k].p) / ((k - 1) as f64 * dt)
    } else {
        last.v
    };
    Ok((last.p, v))
}

/// Integrates `spec.n` rollouts per input under `accel(v, drag, lateral)`, where `init`
/// draws each rollout's drag and lateral acceleration and `walk_sigma` adds a random walk
/// to the lateral acceleration every step.
fn rollouts(
    inputs: &[FallenInput],
    spec: &RolloutSpec,
    mut init: impl FnMut(&mut ChaCha8Rng) -> (f64, Vector3<f64>),
    accel: impl Fn(&Vector3<f64>, f64, &Vector3<f64>) -> Vector3<f64>,
    walk_sigma: f64,
) -> Result<Vec<RolloutSet>, PredictError> {
    let RolloutSpec { n, horizon, dt, seed } = *spec;
    let sub = 5;
    let h = dt / f64::from(sub);
    inputs
        .iter()
        .map(|input| {
            let (p0, v0) = last_state(input, dt)?;
            let mut rng = drone_rng(seed, input.drone);
            let mut paths = Vec::with_capacity(n);
            for _ in 0..n {
                let (drag, lateral) = init(&mut rng);
                let mut lat = lateral;
                let (mut p, mut v) = (p0, v0);
                let mut path = Vec::with_capacity(horizon + 1);
                path.push(p);
                for _ in 0..horizon {
                    if p.z <= 0.0 {
                        path.push(p);
                        continue;
                    }
                    if walk_sigma > 0.0 {
                        let s = walk_sigma * dt.sqrt();
                        lat += Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng)) * s;
                    }
                    for _ in 0..sub {
                        v += accel(&v, drag, &lat) * h;
                        p += v * h;
                    }
                    if p.z <= 0.0 {
                        p.z = 0.0;
                    }
                    path.push(p);
                }
                paths.push(path);
            }
            Ok(RolloutSet {
                drone: input.drone,
                start_step: input.last_step(),
                paths,
            })
        })
        .collect()
}

impl Predictor for Ballistic {
    fn name(&self) -> &'static str {
        "ballistic"
    }

    fn predict(
        &mut self,
        inputs: &[FallenInput],
        spec: &RolloutSpec,
    ) -> Result<Vec<RolloutSet>, PredictError> {
        let k = G / (self.terminal_speed * self.terminal_speed);
        let spread = self.drag_spread;
        let sigma = self.lateral_sigma;
        rollouts(
            inputs,
            spec,
            |rng| {
                let drag = k * (1.0 + spread * (2.0 * rng.random::<f64>() - 1.0));
                (drag, Vector3::new(normal(rng) * sigma, normal(rng) * sigma, 0.0))
            },
            |v, drag, lat| lat + Vector3::new(0.0, 0.0, -G) - v * (drag * v.norm()),
            0.0,
        )
    }
}

impl Predictor for ConstantVelocity {
    fn name(&self) -> &'static str {
        "cv"
    }

    fn predict(
        &mut self,
        inputs: &[FallenInput],
        spec: &RolloutSpec,
    ) -> Result<Vec<RolloutSet>, PredictError> {
        rollouts(
            inputs,
            spec,
            |_| (0.0, Vector3::zeros()),
            |_, _, a| *a,
            self.accel_sigma,
        )
    }
}
