//! Trajectory prediction stage.
//!
//! For every fallen drone of an incident, draws N stochastic rollouts of its future
//! trajectory. Inputs are what the base station knows: the reported (noisy) poses of the
//! fallen drone's recent window and of its neighbours, never its failure mode.
//!
//! * [`baseline`]: the physics baselines the learned model is judged against
//!   ([`baseline::Ballistic`], [`baseline::ConstantVelocity`], after Schöller et al. 2020).
//! * [`model`]: the learned model, a Social LSTM with attention after Vemula, Muelling and
//!   Oh, "Social Attention: Modeling Attention in Human Crowds" (ICRA 2018), adapted to 3-D
//!   drones: per fallen drone a temporal-edge (node) LSTM over its motion, spatial-edge
//!   LSTMs over the relative position and velocity of up to 8 neighbours, scaled
//!   dot-product attention of the node state over the edge states, and a diagonal 3-D
//!   Gaussian of the next displacement; every step also reads the base station's wind
//!   reading ([`FallenInput::wind`], `ModelConfig::wind`). Defaults ([`model::ModelConfig`]): motion embedding
//!   32 (the paper uses 64; 64/64/32 was trained too and is no better on coverage, see
//!   `procs/predictor/model/README.md`, while it costs twice the decoder arithmetic), node
//!   LSTM 48, edge LSTM / attention 16, 10 observed poses, a decoder step of 5 telemetry
//!   steps (0.5 s) for 40 steps (20 s): 25 k parameters, a 102 kB safetensors file, 30
//!   epochs in 20 minutes on 2 shared cores, and a predict() of 40 fallen × 64 rollouts ×
//!   200 steps in about 0.4 s. The neighbours' futures are unknown, so
//!   the edge LSTMs run over the observed window only and the decoder attends over their
//!   final states (see [`model`]).
//! * [`features`]: the normalised inputs and training targets (shared by training,
//!   evaluation and the stage).
//! * [`train`]: NLL training with Adam, gradient clipping, early stopping and safetensors
//!   checkpoints (`showguard train`).
//! * [`weights`]: the model files (TOML manifest + safetensors) and their checks; the
//!   shipped model (`procs/predictor/model/`, how it was trained: its `README.md`) is
//!   embedded in the binary.
//! * [`learned`]: rollouts of the network, batched across rollouts and fallen drones.
//! * [`eval`]: ADE/FDE, best-of-N, NLL, fall-zone coverage and mean Pr per hidden mode
//!   (`showguard eval predictor`).
//! * [`stage`]: the stage process; `pipeline.predictor` picks the model.

pub mod baseline;
pub mod eval;
pub mod features;
pub mod learned;
pub mod model;
pub mod stage;
pub mod train;
pub mod weights;

use nalgebra::{Point3, Vector2, Vector3};

/// One reported pose of a window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowPose {
    /// Step of the pose.
    pub step: u32,
    /// Position, m.
    pub p: Point3<f64>,
    /// Velocity, m/s.
    pub v: Vector3<f64>,
}

/// A fallen drone as the predictor sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct FallenInput {
    /// The drone's id.
    pub drone: u32,
    /// Its launch point in the show (where a return-to-launch flies). The shipped
    /// network does not read it yet (see `procs/predictor/model/README.md`).
    pub home: Point3<f64>,
    /// The mean wind (east, north) the base station reads, m/s.
    pub wind: Vector2<f64>,
    /// Its reported poses, oldest first.
    pub window: Vec<WindowPose>,
    /// Its neighbours' windows (same steps), for models that use them.
    pub neighbours: Vec<Vec<WindowPose>>,
}

impl FallenInput {
    /// Step of the newest pose (0 for an empty window).
    pub fn last_step(&self) -> u32 {
        self.window.last().map_or(0, |p| p.step)
    }
}

/// The rollouts of one fallen drone: `paths[r][k]` is rollout `r`'s position at step
/// `start_step + k` (`k = 0` is the last reported position).
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutSet {
    /// The drone.
    pub drone: u32,
    /// Step of the first point.
    pub start_step: u32,
    /// One path per rollout, all of the same length.
    pub paths: Vec<Vec<Point3<f64>>>,
}

/// When a fallen drone's rollouts no longer describe it ([`RolloutSet::is_stale`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Staleness {
    /// A pose farther than this from every rollout, m, is off its prediction (telemetry
    /// noise is 0.1–0.15 m; the body radius and a grid cell fit in).
    pub tolerance_m: f64,
    /// A drone this close to the stage floor, m, is down: never stale.
    pub ground_m: f64,
}

impl Default for Staleness {
    fn default() -> Self {
        Self {
            tolerance_m: 0.8,
            ground_m: 1.0,
        }
    }
}

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * t)).norm()
}

impl RolloutSet {
    /// Whether these rollouts no longer describe the drone, seen at `pose` at `step`: it
    /// is in the air inside `stage` and farther than `rule.tolerance_m` from every
    /// rollout's path between `step - 1` and `step + 1` (knocked by a collision, a wind
    /// or a mode the predictor did not expect, or still flying after the rollouts end).
    /// Such a drone must be predicted again from its newest window. A drone on the
    /// ground or off the stage is done: never stale.
    pub fn is_stale(
        &self,
        stage: &showguard_shared::Stage,
        pose: &Point3<f64>,
        step: u32,
        rule: &Staleness,
    ) -> bool {
        if !stage.contains(pose) || pose.z < stage.min().z + rule.ground_m {
            return false;
        }
        let Some(k) = step.checked_sub(self.start_step) else {
            // Seen before the rollouts start: they are newer than the pose.
            return false;
        };
        let k = k as usize;
        !self.paths.iter().any(|path| {
            let lo = k.saturating_sub(1);
            let hi = (k + 1).min(path.len().saturating_sub(1));
            if lo > hi {
                return false;
            }
            (lo..=hi).any(|i| {
                let a = &path[i];
                let b = path.get(i + 1).filter(|_| i < hi).unwrap_or(a);
                segment_distance(pose, a, b) <= rule.tolerance_m
            })
        })
    }
}

/// Errors of prediction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PredictError {
    /// A fallen drone without any pose.
    #[error("fallen drone {drone} has an empty pose window")]
    EmptyWindow {
        /// The drone.
        drone: u32,
    },
    /// The learned model failed (a tensor operation).
    #[error("learned predictor: {detail}")]
    Model {
        /// What failed.
        detail: String,
    },
}

/// What to draw: `n` rollouts of `horizon` steps of `dt` seconds, from `seed`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutSpec {
    /// Rollouts per fallen drone.
    pub n: usize,
    /// Steps per rollout after the last reported pose.
    pub horizon: usize,
    /// Step, seconds.
    pub dt: f64,
    /// Seed; the same seed gives the same rollouts.
    pub seed: u64,
}

/// A predictor of fallen-drone trajectories.
pub trait Predictor {
    /// Name in reports (`ballistic`, `cv`, `learned`).
    fn name(&self) -> &'static str;
    /// The rollouts of every fallen drone; deterministic given `spec.seed`, and each
    /// drone's rollouts do not depend on the other inputs.
    fn predict(
        &mut self,
        inputs: &[FallenInput],
        spec: &RolloutSpec,
    ) -> Result<Vec<RolloutSet>, PredictError>;
}

#[cfg(test)]
mod tests {
    use super::baseline::{Ballistic, ConstantVelocity};
    use super::*;

    #[test]
    fn a_drone_seen_off_its_rollouts_is_stale() {
        let stage = showguard_shared::Stage::new([-20.0, -20.0, 0.0], [20.0, 20.0, 60.0]).unwrap();
        // One rollout falls 1 m per step from 40 m for 30 steps (steps 50..=79).
        let set = RolloutSet {
            drone: 1,
            start_step: 50,
            paths: vec![
                (0..30)
                    .map(|k| Point3::new(0.0, 0.0, 40.0 - f64::from(k)))
                    .collect(),
            ],
        };
        let rule = Staleness::default();
        let at = |x: f64, z: f64| Point3::new(x, 0.0, z);
        // On the path at step 55 (35 m), between two samples, or with noise: fine.
        assert!(!set.is_stale(&stage, &at(0.0, 35.0), 55, &rule));
        assert!(!set.is_stale(&stage, &at(0.0, 34.5), 55, &rule));
        assert!(!set.is_stale(&stage, &at(0.4, 35.3), 55, &rule));
        // Three metres off, or where the rollout was five steps earlier: knocked away.
        assert!(set.is_stale(&stage, &at(3.0, 35.0), 55, &rule));
        assert!(set.is_stale(&stage, &at(0.0, 40.0), 55, &rule));
        // After the rollouts end, still in the air: nothing says where it is going.
        assert!(set.is_stale(&stage, &at(0.0, 5.0), 200, &rule));
        // On the ground, off the stage, or seen before the rollouts start: never stale.
        assert!(!set.is_stale(&stage, &at(5.0, 0.2), 95, &rule));
        assert!(!set.is_stale(&stage, &at(50.0, 30.0), 55, &rule));
        assert!(!set.is_stale(&stage, &at(9.0, 30.0), 48, &rule));
    }

    fn spec(n: usize, horizon: usize, seed: u64) -> RolloutSpec {
        RolloutSpec {
            n,
            horizon,
            dt: 0.1,
            seed,
        }
    }

    fn falling(drone: u32, z: f64, vx: f64) -> FallenInput {
        let window = (0..10)
            .map(|s| WindowPose {
                step: 100 + s,
                p: Point3::new(vx * 0.1 * f64::from(s), 0.0, z - 0.05 * f64::from(s)),
                v: Vector3::new(vx, 0.0, -0.5),
            })
            .collect();
        FallenInput {
            drone,
            home: Point3::origin(),
            wind: nalgebra::Vector2::zeros(),
            window,
            neighbours: vec![],
        }
    }

    #[test]
    fn ballistic_rollouts_fall_to_the_ground_within_the_terminal_speed() {
        let mut p = Ballistic::default();
        let sets = p.predict(&[falling(3, 60.0, 4.0)], &spec(16, 150, 7)).unwrap();
        assert_eq!(sets.len(), 1);
        let set = &sets[0];
        assert_eq!(set.start_step, 109);
        assert_eq!(set.paths.len(), 16);
        for path in &set.paths {
            assert_eq!(path.len(), 151);
            assert_eq!(path.last().unwrap().z, 0.0, "60 m fall ends within 15 s");
            for w in path.windows(2) {
                let v = (w[1] - w[0]).norm() / 0.1;
                assert!(v < 12.6 * 1.3 + 4.0, "speed {v}");
            }
        }
        // Stochastic: rollouts differ.
        assert_ne!(set.paths[0], set.paths[1]);
    }

    #[test]
    fn rollouts_are_deterministic_per_seed_and_per_drone() {
        let inputs = [falling(1, 50.0, 2.0), falling(2, 40.0, -3.0)];
        let a = Ballistic::default().predict(&inputs, &spec(8, 50, 5)).unwrap();
        let b = Ballistic::default().predict(&inputs, &spec(8, 50, 5)).unwrap();
        let c = Ballistic::default()
            .predict(&inputs[1..], &spec(8, 50, 5))
            .unwrap();
        assert_eq!(a, b);
        assert_eq!(
            a[1], c[0],
            "a drone's rollouts do not depend on the other fallen drones"
        );
        let d = Ballistic::default().predict(&inputs, &spec(8, 50, 6)).unwrap();
        assert_ne!(a, d);
    }

    #[test]
    fn constant_velocity_keeps_the_mean_velocity() {
        let mut p = ConstantVelocity { accel_sigma: 0.0 };
        let sets = p.predict(&[falling(0, 80.0, 5.0)], &spec(2, 20, 1)).unwrap();
        let path = &sets[0].paths[0];
        let v = (path[20] - path[0]) / 2.0;
        assert!((v.x - 5.0).abs() < 1e-9 && (v.z + 0.5).abs() < 1e-9, "{v:?}");
    }

    #[test]
    fn empty_window_is_an_error() {
        let input = FallenInput {
            drone: 9,
            home: Point3::origin(),
            wind: nalgebra::Vector2::zeros(),
            window: vec![],
            neighbours: vec![],
        };
        let err = Ballistic::default()
            .predict(&[input], &spec(4, 10, 0))
            .unwrap_err();
        assert_eq!(err.to_string(), "fallen drone 9 has an empty pose window");
    }
}
