//! The picture the audience sees against the show's: which drone shows each visible slot
//! and how far from its picture point.
//!
//! A visible slot is shown by its own drone while that drone flies the show (not failed,
//! no ShowGuard plan), or by the drone a recovery plan sent to it once that drone's LEDs
//! are on; a slot shown by nobody is *missing*. A recovery plan lights a drone from the
//! first step from which its plan coincides with a visible slot's show trajectory to the
//! plan's end (the recovery topic's LED convention, see `showguard_recovery::lit_from`).
//! Drones flying an evacuation or detour plan are dark. Used by the telemetry stage for
//! its formation counters and by `showguard demo` on the emulator's ground truth.

use showguard_shared::Trajectory;
use showguard_shared::show::{DroneId, Show};
use showguard_sim::fleet::{Fleet, Status};
use std::collections::BTreeMap;
use std::sync::Arc;

/// A shown slot further than this from its picture point counts in `off`, m.
pub const OFF_M: f64 = 1.0;
/// Tolerance of the recovery topic's LED convention (positions went through `f32`), m.
const LIT_TOL_M: f64 = 1e-3;

/// The step from which `plan` flies a visible slot of `show` sample for sample to its end,
/// with the slot: where a recovery drone lights up and which slot it shows.
pub fn lit_slot(show: &Show, plan: &Trajectory) -> Option<(DroneId, u32)> {
    let end = plan.end_step();
    let last = plan.at(end)?;
    let slot = show.drones().iter().filter(|d| !d.hidden).find(|d| {
        d.trajectory
            .at(end)
            .is_some_and(|q| (q - last).norm() <= LIT_TOL_M)
    })?;
    let same = |s: u32| match (plan.at(s), slot.trajectory.at(s)) {
        (Some(a), Some(b)) => (a - b).norm() <= LIT_TOL_M,
        _ => false,
    };
    let mut s = end;
    while s > plan.start_step() && same(s - 1) {
        s -= 1;
    }
    Some((slot.id, s))
}

/// The formation error at one step.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct FormationError {
    /// The step.
    pub step: u32,
    /// Visible slots of the show.
    pub slots: u64,
    /// Slots shown by nobody.
    pub missing: u64,
    /// Shown slots more than [`OFF_M`] from their picture point.
    pub off: u64,
    /// RMS distance of the showing drones to their picture points, m.
    pub rms_m: f64,
    /// Largest such distance, m.
    pub max_m: f64,
    /// Recovery drones lit.
    pub lit: u64,
}

impl FormationError {
    /// As stage counters: `formation_slots`, `formation_missing`, `formation_off`,
    /// `formation_rms_mm`, `formation_max_mm`, `recovery_lit`, `formation_step`.
    pub fn counters(&self) -> [(&'static str, u64); 7] {
        [
            ("formation_slots", self.slots),
            ("formation_missing", self.missing),
            ("formation_off", self.off),
            ("formation_rms_mm", (self.rms_m * 1e3).round() as u64),
            ("formation_max_mm", (self.max_m * 1e3).round() as u64),
            ("recovery_lit", self.lit),
            ("formation_step", u64::from(self.step)),
        ]
    }
}

/// Follows the plans a fleet was given and tells who shows which slot.
#[derive(Debug, Clone)]
pub struct FormationWatch {
    show: Arc<Show>,
    planned: Vec<bool>,
    /// Recovery drones: drone → (slot it shows, step its LEDs come on).
    lit: BTreeMap<DroneId, (DroneId, u32)>,
}

impl FormationWatch {
    /// Every drone on its show, nobody planned.
    pub fn new(show: Arc<Show>) -> Self {
        let n = show.drones().len();
        Self {
            show,
            planned: vec![false; n],
            lit: BTreeMap::new(),
        }
    }

    /// Forgets every plan (a new episode).
    pub fn reset(&mut self) {
        self.planned.iter_mut().for_each(|x| *x = false);
        self.lit.clear();
    }

    /// `drone` was given `plan`, by the recovery stage (`recovery`) or the planner.
    pub fn on_plan(&mut self, drone: DroneId, plan: &Trajectory, recovery: bool) {
        if let Some(slot) = self.planned.get_mut(drone.0 as usize) {
            *slot = true;
        }
        match recovery.then(|| lit_slot(&self.show, plan)).flatten() {
            Some(x) => {
                self.lit.insert(drone, x);
            }
            None => {
                self.lit.remove(&drone);
            }
        }
    }

    /// Whether `drone` was given a plan.
    pub fn planned(&self, drone: usize) -> bool {
        self.planned.get(drone).copied().unwrap_or(false)
    }

    /// Per visible slot of the show (indexed by drone id; `None` for hidden drones), the
    /// drone showing it at the fleet's current step.
    pub fn shown_by(&self, fleet: &Fleet) -> Vec<Option<usize>> {
        self.shown_by_at(fleet.step_index(), |i| is_active(fleet, i))
    }

    /// [`shown_by`](Self::shown_by) at `step` for a fleet known by whether each drone is
    /// active (flying under control; e.g. from telemetry).
    pub fn shown_by_at(&self, step: u32, active: impl Fn(usize) -> bool) -> Vec<Option<usize>> {
        let mut shown_by: Vec<Option<usize>> = vec![None; self.show.drones().len()];
        for (&drone, &(slot, from)) in &self.lit {
            if step >= from
                && active(drone.0 as usize)
                && let Some(x) = shown_by.get_mut(slot.0 as usize)
            {
                *x = Some(drone.0 as usize);
            }
        }
        for d in self.show.drones() {
            let i = d.id.0 as usize;
            if d.hidden {
                shown_by[i] = None;
            } else if shown_by[i].is_none() && active(i) && !self.planned[i] {
                shown_by[i] = Some(i);
            }
        }
        shown_by
    }

    /// The formation error of the fleet at its current step.
    pub fn error(&self, fleet: &Fleet) -> FormationError {
        self.error_at(
            fleet.step_index(),
            |i| is_active(fleet, i),
            |i| fleet.states()[i].p,
        )
    }

    /// [`error`](Self::error) at `step` for a fleet known by whether each drone is active
    /// and where it is.
    pub fn error_at(
        &self,
        step: u32,
        active: impl Fn(usize) -> bool,
        position: impl Fn(usize) -> nalgebra::Point3<f64>,
    ) -> FormationError {
        let shown_by = self.shown_by_at(step, &active);
        let mut e = FormationError {
            step,
            ..FormationError::default()
        };
        let mut sum2 = 0.0;
        for d in self.show.drones().iter().filter(|d| !d.hidden) {
            let i = d.id.0 as usize;
            e.slots += 1;
            let Some(by) = shown_by[i] else {
                e.missing += 1;
                continue;
            };
            let dist = (position(by) - d.trajectory.at_clamped(step)).norm();
            if dist > OFF_M {
                e.off += 1;
            }
            sum2 += dist * dist;
            e.max_m = e.max_m.max(dist);
        }
        e.lit = self
            .lit
            .iter()
            .filter(|&(d, &(_, from))| step >= from && active(d.0 as usize))
            .count() as u64;
        let shown = e.slots - e.missing;
        if shown > 0 {
            e.rms_m = (sum2 / shown as f64).sqrt();
        }
        e
    }
}

fn is_active(fleet: &Fleet, i: usize) -> bool {
    matches!(fleet.status().get(i), Some(Status::Active))
}
