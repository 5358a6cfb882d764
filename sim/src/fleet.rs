//! The simulated fleet: every drone of a show flying under the controller, scheduled
//! failures, cascades when a failed drone's body touches an active one, and the contacts
//! the evaluation counts.

use crate::dynamics::{BodyState, FailureMode, Guidance, Reference, Wind, control, integrate};
use crate::params::SimParams;
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use showguard_shared::Trajectory;
use showguard_shared::show::{DroneId, Show};
use std::collections::{HashMap, HashSet};
use std::sync::Arc;

/// Why a drone failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureCause {
    /// Part of the scenario.
    Scheduled,
    /// Hit by a failed drone.
    Cascade,
}

/// The state of a drone in the simulation.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    /// Flying the show (or a plan given by a strategy).
    Active,
    /// Failed at `onset` (s) and still in the air.
    Failed {
        /// The response.
        guidance: Box<Guidance>,
        /// Onset time, s.
        onset: f64,
        /// Why.
        cause: FailureCause,
    },
    /// On the ground (landed or crashed) since `t` (s), or gone from the stage.
    Down {
        /// Time of ground contact, s.
        t: f64,
        /// The mode it failed in, if it failed.
        mode: Option<FailureMode>,
    },
}

/// A scheduled failure: a drone, its onset time and its response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScheduledFailure {
    /// The drone.
    pub drone: DroneId,
    /// Onset, seconds of show time.
    pub onset: f64,
    /// The response.
    pub mode: FailureMode,
}

/// A contact between two bodies during one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    /// The failed drone (or the first active one).
    pub a: DroneId,
    /// The active drone it touched.
    pub b: DroneId,
    /// Time, seconds.
    pub t: f64,
    /// Closest distance between the centres during the step, m.
    pub distance: f64,
}

/// What happened during one step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepEvents {
    /// Drones that failed (scheduled or by cascade) in this step.
    pub failed: Vec<(DroneId, FailureCause)>,
    /// Failed drones that touched an active drone.
    pub secondary_hits: Vec<Contact>,
    /// Pairs of active drones closer than two body radii.
    pub active_conflicts: Vec<Contact>,
}

/// The fleet in flight. Cloning it forks the simulation: the clone's future, flown
/// without interference, is the ground truth an oracle strategy may look at.
pub struct Fleet {
    show: Arc<Show>,
    params: SimParams,
    body_radius: f64,
    /// The wind's gusts.
    rng: ChaCha8Rng,
    /// The scenario's seed: each failing drone draws from its own stream of it.
    seed: u64,
    /// Per drone, from its failure on: its own random stream (the failure's guidance),
    /// so that the wind and every other drone's fall are the same whatever else fails:
    /// strategies are compared on the same wind and the same falls (common random
    /// numbers), not on streams shifted by the cascades one of them let happen.
    failure_rng: Vec<Option<ChaCha8Rng>>,
    wind: Wind,
    step: u32,
    states: Vec<BodyState>,
    status: Vec<Status>,
    /// Per drone, a plan that replaces its show trajectory while it covers the time.
    plans: Vec<Option<Trajectory>>,
    schedule: Vec<ScheduledFailure>,
    next_failure: usize,
    /// Pairs already counted, so that a long contact counts once.
    hit_pairs: HashSet<(u32, u32)>,
    conflict_pairs: HashSet<(u32, u32)>,
}

/// An exact copy of a ChaCha stream at its current position (the generator is not
/// `Clone`): same key, stream and word position.
fn fork_rng(rng: &ChaCha8Rng) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::from_seed(rng.get_seed());
    r.set_stream(rng.get_stream());
    r.set_word_pos(rng.get_word_pos());
    r
}

impl Clone for Fleet {
    fn clone(&self) -> Self {
        Self {
            show: self.show.clone(),
            params: self.params,
            body_radius: self.body_radius,
            rng: fork_rng(&self.rng),
            seed: self.seed,
            failure_rng: self
                .failure_rng
                .iter()
                .map(|r| r.as_ref().map(fork_rng))
                .collect(),
            wind: self.wind.clone(),
            step: self.step,
            states: self.states.clone(),
            status: self.status.clone(),
            plans: self.plans.clone(),
            schedule: self.schedule.clone(),
            next_failure: self.next_failure,
            hit_pairs: self.hit_pairs.clone(),
            conflict_pairs: self.conflict_pairs.clone(),
        }
    }
}

/// Drone `i`'s own stream of `seed` (stream 0 is left to the shared draws: the wind's, or
/// the telemetry's pose noise).
pub(crate) fn drone_stream(seed: u64, i: usize) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(1 + i as u64);
    r
}

/// Drone `i`'s failure stream of the scenario `seed`, started on first use.
fn failure_stream(streams: &mut [Option<ChaCha8Rng>], seed: u64, i: usize) -> &mut ChaCha8Rng {
    streams[i].get_or_insert_with(|| drone_stream(seed, i))
}

fn min_distance_during_step(a0: &Point3<f64>, a1: &Point3<f64>, b0: &Point3<f64>, b1: &Point3<f64>) -> f64 {
    // Relative position r(τ) = (a0 − b0) + τ((a1 − a0) − (b1 − b0)), τ ∈ [0, 1].
    let r0 = a0 - b0;
    let dr = (a1 - a0) - (b1 - b0);
    let dd = dr.norm_squared();
    let tau = if dd > 0.0 {
        (-r0.dot(&dr) / dd).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (r0 + dr * tau).norm()
}

impl Fleet {
    /// A fleet at show time `t0` (s), every drone on its show trajectory with the show's
    /// velocity; `schedule` is sorted by onset here.
    pub fn new(
        show: Arc<Show>,
        params: SimParams,
        body_radius: f64,
        mut schedule: Vec<ScheduledFailure>,
        t0: f64,
        seed: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let wind = Wind::new(params.wind, &mut rng);
        let dt = show.dt();
        let step = ((t0 / dt).round().max(0.0) as u32).min(show.n_steps() as u32 - 1);
        let states = show
            .drones()
            .iter()
            .map(|d| BodyState {
                p: d.trajectory.at_clamped(step),
                v: d.trajectory.velocity(step, dt),
            })
            .collect();
        schedule.sort_by(|a, b| a.onset.total_cmp(&b.onset));
        let n = show.drones().len();
        Self {
            show,
            params,
            body_radius,
            rng,
            seed,
            failure_rng: (0..n).map(|_| None).collect(),
            wind,
            step,
            states,
            status: vec![Status::Active; n],
            plans: vec![None; n],
            schedule,
            next_failure: 0,
            hit_pairs: HashSet::new(),
            conflict_pairs: HashSet::new(),
        }
    }

    /// The show.
    pub fn show(&self) -> &Arc<Show> {
        &self.show
    }

    /// Current step.
    pub fn step_index(&self) -> u32 {
        self.step
    }

    /// Current time, s.
    pub fn time(&self) -> f64 {
        f64::from(self.step) * self.show.dt()
    }

    /// True states of every drone.
    pub fn states(&self) -> &[BodyState] {
        &self.states
    }

    /// Status of every drone.
    pub fn status(&self) -> &[Status] {
        &self.status
    }

    /// The mean wind (east, north), m/s, without its gusts.
    pub fn mean_wind(&self) -> [f64; 2] {
        self.wind.mean()
    }

    /// Current wind, m/s.
    pub fn wind(&self) -> Vector3<f64> {
        self.wind.velocity()
    }

    /// Gives a drone a plan to fly instead of its show trajectory while the plan covers
    /// the time; after its end the drone holds the plan's last point. A plan that starts
    /// later than the drone's current plan replaces it from its first step only: until
    /// then the drone keeps flying (or holding) what it was told before, as a real drone
    /// keeps its current command until the next one takes over.
    pub fn set_plan(&mut self, drone: DroneId, plan: Trajectory) {
        let Some(slot) = self.plans.get_mut(drone.0 as usize) else {
            return;
        };
        let from = plan.start_step();
        let merged = match slot.take() {
            Some(old) if old.start_step() < from => {
                let mut pts: Vec<Point3<f64>> = (old.start_step()..from).map(|s| old.at_clamped(s)).collect();
                pts.extend_from_slice(plan.points());
                Trajectory::new(old.start_step(), pts).unwrap_or(plan)
            }
            _ => plan,
        };
        *slot = Some(merged);
    }

    /// Whether some failed drone is still in the air or a failure is still to come.
    pub fn incident_in_progress(&self) -> bool {
        self.next_failure < self.schedule.len()
            || self.status.iter().any(|s| matches!(s, Status::Failed { .. }))
    }

    /// Reference of an active drone at fractional step `x`: its plan while the plan
    /// covers the time, else its show trajectory.
    fn reference(&self, i: usize, x: f64) -> Reference {
        let traj = self.plans[i]
            .as_ref()
            .filter(|p| x >= f64::from(p.start_step()))
            .unwrap_or(&self.show.drones()[i].trajectory);
        crate::episode::show_reference(traj, x, self.show.dt())
    }

    /// Advances the fleet by one grid step.
    pub fn advance(&mut self) -> StepEvents {
        let mut ev = StepEvents::default();
        let dt = self.show.dt();
        let t = self.time();
        // Scheduled failures whose onset falls in this step.
        while let Some(f) = self.schedule.get(self.next_failure).copied() {
            if f.onset >= t + dt - 1e-9 {
                break;
            }
            self.next_failure += 1;
            self.fail(
                f.drone.0 as usize,
                f.mode,
                f.onset.max(t),
                FailureCause::Scheduled,
                &mut ev,
            );
        }
        let before: Vec<Point3<f64>> = self.states.iter().map(|s| s.p).collect();
        let sub = self.params.substeps.0.max(1);
        let h = dt / f64::from(sub);
        let k = self.params.airframe.drag_k();
        for q in 0..sub {
            let ts = t + f64::from(q) * h;
            let x = f64::from(self.step) + f64::from(q) / f64::from(sub);
            let w = self.wind.velocity();
            for i in 0..self.states.len() {
                let mut st = self.states[i];
                match &mut self.status[i] {
                    Status::Active => {
                        let r = self.reference(i, x);
                        let thrust =
                            control(&st, &r, &w, &self.params.airframe, &self.params.controller, true);
                        integrate(&mut st, &thrust, &Vector3::zeros(), k, &w, h);
                        if st.p.z < 0.0 {
                            st.p.z = 0.0;
                            st.v.z = st.v.z.max(0.0);
                        }
                    }
                    Status::Failed { guidance, .. } => {
                        let rng = failure_stream(&mut self.failure_rng, self.seed, i);
                        guidance.step(&mut st, &w, &self.params, ts, h, rng);
                        if st.p.z <= 0.0 {
                            st.p.z = 0.0;
                            st.v = Vector3::zeros();
                            let mode = Some(guidance.mode());
                            self.status[i] = Status::Down { t: ts + h, mode };
                        }
                    }
                    Status::Down { .. } => {}
                }
                self.states[i] = st;
            }
            self.wind.advance(h, &mut self.rng);
        }
        self.step += 1;
        self.contacts(&before, &mut ev);
        ev
    }

    fn fail(&mut self, i: usize, mode: FailureMode, onset: f64, cause: FailureCause, ev: &mut StepEvents) {
        if !matches!(self.status[i], Status::Active) {
            return;
        }
        let home = self.show.drones()[i].home();
        let rng = failure_stream(&mut self.failure_rng, self.seed, i);
        let guidance = Guidance::new(mode, &self.states[i], home, &self.params, rng);
        self.status[i] = Status::Failed {
            guidance: Box::new(guidance),
            onset,
            cause,
        };
        ev.failed.push((DroneId(i as u32), cause));
    }

    /// Finds contacts of this step: failed drones touching active ones (cascade) and active
    /// pairs closer than two radii.
    fn contacts(&mut self, before: &[Point3<f64>], ev: &mut StepEvents) {
        let two_r = 2.0 * self.body_radius;
        let max_move = before
            .iter()
            .zip(&self.states)
            .map(|(a, s)| (s.p - a).norm())
            .fold(0.0, f64::max);
        let bucket = two_r + 2.0 * max_move + 1e-6;
        let key = |p: &Point3<f64>| {
            (
                (p.x / bucket).floor() as i64,
                (p.y / bucket).floor() as i64,
                (p.z / bucket).floor() as i64,
            )
        };
        let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        let airborne = |p: &Point3<f64>| p.z > 0.05;
        for (i, s) in self.states.iter().enumerate() {
            if matches!(self.status[i], Status::Active) && airborne(&s.p) {
                grid.entry(key(&s.p)).or_default().push(i as u32);
            }
        }
        let t = self.time();
        let mut newly_hit = Vec::new();
        let mut hitters = Vec::new();
        for i in 0..self.states.len() {
            let failed = matches!(self.status[i], Status::Failed { .. })
                || matches!(self.status[i], Status::Down { t: td, .. } if td > t - self.show.dt() - 1e-9);
            let active = matches!(self.status[i], Status::Active) && airborne(&self.states[i].p);
            if !failed && !active {
                continue;
            }
            let (kx, ky, kz) = key(&self.states[i].p);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let Some(list) = grid.get(&(kx + dx, ky + dy, kz + dz)) else {
                            continue;
                        };
                        for &j in list {
                            let j = j as usize;
                            if j == i || (active && j < i) {
                                continue;
                            }
                            let d = min_distance_during_step(
                                &before[i],
                                &self.states[i].p,
                                &before[j],
                                &self.states[j].p,
                            );
                            if d >= two_r {
                                continue;
                            }
                            let c = Contact {
                                a: DroneId(i as u32),
                                b: DroneId(j as u32),
                                t,
                                distance: d,
                            };
                            if failed {
                                if self.hit_pairs.insert((i as u32, j as u32)) {
                                    ev.secondary_hits.push(c);
                                    newly_hit.push(j);
                                    hitters.push(i);
                                }
                            } else if self.conflict_pairs.insert((i as u32, j as u32)) {
                                ev.active_conflicts.push(c);
                            }
                        }
                    }
                }
            }
        }
        for j in newly_hit {
            self.fail(j, FailureMode::Drop, t, FailureCause::Cascade, ev);
        }
        // A collision knocks the hitter out of its controlled descent too.
        for i in hitters {
            if let Status::Failed { guidance, .. } = &mut self.status[i]
                && guidance.mode() != FailureMode::Drop
            {
                let home = self.show.drones()[i].home();
                let rng = failure_stream(&mut self.failure_rng, self.seed, i);
                **guidance = Guidance::new(FailureMode::Drop, &self.states[i], home, &self.params, rng);
            }
        }
    }
}
