//! What the base station hears: noisy, delayed poses and the failures it has detected.
//!
//! A pose measured at time `t` arrives `delay` seconds later with GPS-like noise. A failure
//! is detected a random 0.2–0.5 s (configurable) after its onset; the detection never says
//! which mode the drone is in.

use crate::dynamics::BodyState;
use crate::fleet::{Fleet, Status};
use crate::params::TelemetryParams;
use nalgebra::{Point3, Vector3};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use showguard_shared::show::DroneId;
use std::collections::VecDeque;

/// One drone's pose as reported.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReportedPose {
    /// Position, m.
    pub p: Point3<f64>,
    /// Velocity, m/s.
    pub v: Vector3<f64>,
}

/// Everything the base station knows at one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryFrame {
    /// Step at which the frame arrives.
    pub step: u32,
    /// Time at which the poses were measured, s (arrival time minus the delay).
    pub measured_t: f64,
    /// Pose of every drone.
    pub poses: Vec<ReportedPose>,
    /// Whether each drone is known to have failed.
    pub failed: Vec<bool>,
    /// The base station's reading of the mean wind (east, north), m/s.
    pub wind: [f64; 2],
}

/// The error of a flight's wind reading: `sigma` per axis, from a stream of its own (the
/// noise of the poses does not depend on it).
pub fn wind_error(seed: u64, sigma: f64) -> [f64; 2] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5749_4e44_5245_4144);
    [(); 2].map(|()| {
        let g: f64 = StandardNormal.sample(&mut rng);
        g * sigma
    })
}

/// Turns the fleet's true state into telemetry frames.
pub struct Telemetry {
    params: TelemetryParams,
    delay_steps: usize,
    /// The error of this flight's wind reading, m/s.
    wind_error: [f64; 2],
    history: VecDeque<Vec<BodyState>>,
    detect_at: Vec<Option<f64>>,
    detected: Vec<bool>,
    /// Pose noise (the same number of draws every frame).
    rng: ChaCha8Rng,
    /// Seed of the per-drone detection-delay streams.
    seed: u64,
    dt: f64,
}

impl Telemetry {
    /// A telemetry stream for `n` drones at step `dt`.
    pub fn new(params: TelemetryParams, n: usize, dt: f64, seed: u64) -> Self {
        let delay_steps = (params.delay / dt).round().max(0.0) as usize;
        Self {
            params,
            delay_steps,
            history: VecDeque::new(),
            detect_at: vec![None; n],
            detected: vec![false; n],
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7e1e_3e7f),
            wind_error: wind_error(seed, params.wind_sigma),
            seed: seed ^ 0x0de1_a7ed,
            dt,
        }
    }

    /// Observes the fleet after a step; returns the frame that arrives now and the drones
    /// detected as failed in this step.
    pub fn observe(&mut self, fleet: &Fleet) -> (TelemetryFrame, Vec<DroneId>) {
        self.history.push_back(fleet.states().to_vec());
        while self.history.len() > self.delay_steps + 1 {
            self.history.pop_front();
        }
        let t = fleet.time();
        let [lo, hi] = self.params.detection_delay;
        let mut newly = Vec::new();
        for (i, st) in fleet.status().iter().enumerate() {
            let onset = match st {
                Status::Failed { onset, .. } => Some(*onset),
                // A drone that hit the ground within a step still gets detected.
                Status::Down { t, mode: Some(_) } => Some(*t),
                _ => None,
            };
            if let (Some(onset), None) = (onset, self.detect_at[i]) {
                // Each drone's delay from its own stream: the pose noise of every frame
                // stays the same however many drones fail (see `Fleet`'s streams).
                let d = if hi > lo {
                    crate::fleet::drone_stream(self.seed, i).random_range(lo..hi)
                } else {
                    lo
                };
                self.detect_at[i] = Some(onset + d);
            }
            if let Some(at) = self.detect_at[i]
                && !self.detected[i]
                && t + 1e-9 >= at
            {
                self.detected[i] = true;
                newly.push(DroneId(i as u32));
            }
        }
        let (sxy, sz, sv) = (self.params.sigma_xy, self.params.sigma_z, self.params.sigma_v);
        let rng = &mut self.rng;
        let mut n = move |sigma: f64| -> f64 {
            let g: f64 = StandardNormal.sample(&mut *rng);
            g * sigma
        };
        let poses = self.history[0]
            .iter()
            .map(|s| ReportedPose {
                p: s.p + Vector3::new(n(sxy), n(sxy), n(sz)),
                v: s.v + Vector3::new(n(sv), n(sv), n(sv)),
            })
            .collect();
        let measured_t = t - (self.history.len() - 1) as f64 * self.dt;
        (
            TelemetryFrame {
                step: fleet.step_index(),
                measured_t,
                poses,
                failed: self.detected.clone(),
                wind: {
                    let m = fleet.mean_wind();
                    [m[0] + self.wind_error[0], m[1] + self.wind_error[1]]
                },
            },
            newly,
        )
    }
}
