//! Failure scenarios: which drones fail, when, and how.
//!
//! A scenario is generated at random from a seed: the failing drones are either spread
//! uniformly over the fleet or a spatial cluster (GPS jamming of a region, as in the 2018
//! Hong Kong, 2020 Taichung and 2024 SeaTac incidents: 46/100, 48/800 and 55/200 drones),
//! with onsets within a few seconds of each other and a mix of responses.

use crate::SimError;
use crate::dynamics::FailureMode;
use crate::fleet::ScheduledFailure;
use crate::params::WindParams;
use rand::rngs::ChaCha8Rng;
use rand::seq::SliceRandom;
use rand::{Rng, RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use showguard_shared::show::{DroneId, Show};
use std::sync::Arc;

/// How the failing drones are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Uniformly over the fleet.
    Uniform,
    /// The drones nearest to a random centre (jamming of a region).
    #[default]
    Clustered,
}

/// Relative weights of the responses of scheduled failures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModeWeights {
    /// Motor stop.
    pub drop: f64,
    /// LAND with GPS position hold.
    pub land: f64,
    /// LAND without GPS (drifts with the wind): the jamming case.
    pub land_no_gps: f64,
    /// Return to launch.
    pub rtl: f64,
}

impl Default for ModeWeights {
    fn default() -> Self {
        Self {
            drop: 0.3,
            land: 0.15,
            land_no_gps: 0.3,
            rtl: 0.25,
        }
    }
}

impl ModeWeights {
    /// Draws a response in proportion to the weights (negative weights count as 0; all
    /// zero gives `Drop`).
    pub fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> FailureMode {
        let w = [self.drop, self.land, self.land_no_gps, self.rtl].map(|x| x.max(0.0));
        let modes = [
            FailureMode::Drop,
            FailureMode::Land { gps: true },
            FailureMode::Land { gps: false },
            FailureMode::Rtl,
        ];
        let total: f64 = w.iter().sum();
        let mut u = rng.random::<f64>() * total;
        for (wi, mode) in w.iter().zip(modes) {
            if u < *wi {
                return mode;
            }
            u -= wi;
        }
        // Rounding left `u` at the total: the last mode with a positive weight.
        w.iter()
            .zip(modes)
            .rev()
            .find(|(wi, _)| **wi > 0.0)
            .map_or(FailureMode::Drop, |(_, m)| m)
    }
}

/// Parameters of the random scenario generator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioParams {
    /// Number of drones that fail.
    pub fallen: usize,
    /// How they are chosen.
    pub layout: Layout,
    /// Onsets spread uniformly over this many seconds after the first.
    pub onset_spread: f64,
    /// Mix of responses.
    pub modes: ModeWeights,
    /// Wind.
    pub wind: WindParams,
}

impl Default for ScenarioParams {
    fn default() -> Self {
        Self {
            fallen: 40,
            layout: Layout::Clustered,
            onset_spread: 2.0,
            modes: ModeWeights::default(),
            wind: WindParams::default(),
        }
    }
}

/// A show, the failures injected into it, the wind and the seed of everything random.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The show.
    pub show: Arc<Show>,
    /// Failures, by onset.
    pub failures: Vec<ScheduledFailure>,
    /// Wind.
    pub wind: WindParams,
    /// Seed of the flight (wind, tumble, noise).
    pub seed: u64,
}

/// The time span in which every visible drone is at or above `min_alt` (the performance,
/// between take-off and landing), as steps.
pub fn performance_window(show: &Show, min_alt: f64) -> Option<(u32, u32)> {
    let n = show.n_steps() as u32;
    let up = |s: u32| {
        show.drones()
            .iter()
            .filter(|d| !d.hidden)
            .all(|d| d.trajectory.at_clamped(s).z >= min_alt)
    };
    let a = (0..n).find(|&s| up(s))?;
    let b = (a..n).rev().find(|&s| up(s))?;
    Some((a, b))
}

impl Scenario {
    /// The fleet about to fly this scenario: `lead_in_s` before its first onset (not
    /// before the show starts), with the scenario's wind and seed and `params` otherwise.
    pub fn fleet(
        &self,
        params: crate::params::SimParams,
        body_radius: f64,
        lead_in_s: f64,
    ) -> crate::fleet::Fleet {
        let params = crate::params::SimParams {
            wind: self.wind,
            ..params
        };
        let t0 = (self.first_onset() - lead_in_s).max(0.0);
        crate::fleet::Fleet::new(
            self.show.clone(),
            params,
            body_radius,
            self.failures.clone(),
            t0,
            self.seed,
        )
    }

    /// A random scenario on `show`.
    pub fn random(show: Arc<Show>, params: &ScenarioParams, seed: u64) -> Result<Self, SimError> {
        let n = show.drones().len();
        if params.fallen == 0 || params.fallen > n {
            return Err(SimError::Scenario(format!(
                "cannot fail {} of {} drones",
                params.fallen, n
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dt = show.dt();
        let (a, b) = performance_window(&show, 15.0)
            .ok_or_else(|| SimError::Scenario("the show never has every drone in the air".into()))?;
        // Leave room after the onsets for the incident to play out.
        let lo = f64::from(a) * dt + 2.0;
        let hi = (f64::from(b) * dt - 20.0).max(lo + 1e-3);
        let t0 = rng.random_range(lo..hi);
        let step0 = (t0 / dt) as u32;
        let mut ids: Vec<usize> = (0..n).collect();
        match params.layout {
            Layout::Uniform => ids.shuffle(&mut rng),
            Layout::Clustered => {
                let visible: Vec<usize> = (0..n).filter(|&i| !show.drones()[i].hidden).collect();
                let c = visible[rng.random_range(0..visible.len())];
                let pc = show.drones()[c].trajectory.at_clamped(step0);
                let dist = |i: usize| (show.drones()[i].trajectory.at_clamped(step0) - pc).norm();
                ids.sort_by(|&x, &y| dist(x).total_cmp(&dist(y)).then(x.cmp(&y)));
            }
        }
        let mut failures: Vec<ScheduledFailure> = ids[..params.fallen]
            .iter()
            .map(|&i| ScheduledFailure {
                drone: DroneId(i as u32),
                onset: t0 + rng.random::<f64>() * params.onset_spread.max(0.0),
                mode: params.modes.draw(&mut rng),
            })
            .collect();
        failures.sort_by(|x, y| x.onset.total_cmp(&y.onset));
        Ok(Self {
            show,
            failures,
            wind: params.wind,
            seed,
        })
    }

    /// First onset, s.
    pub fn first_onset(&self) -> f64 {
        self.failures.first().map_or(0.0, |f| f.onset)
    }
}
