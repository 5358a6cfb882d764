//! The formation as commanded: what each drone was last told to fly.
//!
//! The failures of one incident are detected one after the other (a cascade, a cluster
//! whose members report a few hundred milliseconds apart), and each detection is planned
//! again. A drone sent away by an earlier plan no longer flies its show: the next plan must
//! start it where its plan has it and treat it, if it does not move again, as a drone
//! flying that plan (holding the plan's last point after its end, as the fleet does).
//! [`Commanded`] keeps the latest command of each drone (from the planner or the recovery
//! stage), builds the commanded show the planner plans against, finds the parked drones a
//! new plan must move too, and the planner's whole formation plan to publish.

use crate::reservation::Reservations;
use showguard_shared::Trajectory;
use showguard_shared::footprint::Body;
use showguard_shared::grid::Grid;
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::show::{DroneId, Show, ShowError};
use showguard_shared::trajectory::TrajectoryError;
use std::collections::BTreeMap;

/// Who gave a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum By {
    /// A formation plan (evacuation or detour, then parking).
    Planner,
    /// A recovery plan (a transit, then a show slot).
    Recovery,
}

/// Errors of building the commanded show.
#[derive(Debug, thiserror::Error)]
pub enum CommandedError {
    /// A commanded trajectory could not be built.
    #[error("commanded trajectory of drone {drone}: {source}")]
    Trajectory {
        /// The drone.
        drone: DroneId,
        /// The error.
        source: TrajectoryError,
    },
    /// The commanded show is not a show.
    #[error("commanded show: {0}")]
    Show(#[from] ShowError),
}

/// The latest command of every drone that left its show trajectory.
#[derive(Debug, Clone, Default)]
pub struct Commanded {
    latest: BTreeMap<DroneId, (By, Trajectory)>,
}

impl Commanded {
    /// Nobody commanded: the show as designed.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets every command (a new episode: the show starts again).
    pub fn clear(&mut self) {
        self.latest.clear();
    }

    /// Whether no drone was commanded.
    pub fn is_empty(&self) -> bool {
        self.latest.is_empty()
    }

    /// Records the plans of `plan` as the latest commands of their drones.
    pub fn record(&mut self, by: By, plan: &FormationPlan) {
        for p in &plan.plans {
            self.latest.insert(p.drone, (by, p.trajectory.clone()));
        }
    }

    /// The latest command of `drone`.
    pub fn get(&self, drone: DroneId) -> Option<(By, &Trajectory)> {
        self.latest.get(&drone).map(|(b, t)| (*b, t))
    }

    /// Every command, by drone.
    pub fn iter(&self) -> impl Iterator<Item = (DroneId, By, &Trajectory)> + '_ {
        self.latest.iter().map(|(d, (b, t))| (*d, *b, t))
    }

    /// The show as commanded: each commanded drone flies its show until its command
    /// starts, then the command, then holds the command's last point.
    pub fn show(&self, show: &Show) -> Result<Show, CommandedError> {
        if self.latest.is_empty() {
            return Ok(show.clone());
        }
        let end = show.n_steps().saturating_sub(1) as u32;
        let drones = show
            .drones()
            .iter()
            .map(|d| {
                let Some((_, plan)) = self.latest.get(&d.id) else {
                    return Ok(d.clone());
                };
                let from = plan.start_step();
                let pts = (0..=end.max(plan.end_step()))
                    .map(|s| {
                        if s < from {
                            d.trajectory.at_clamped(s)
                        } else {
                            plan.at_clamped(s)
                        }
                    })
                    .collect();
                let mut d = d.clone();
                d.trajectory = Trajectory::new(0, pts)
                    .map_err(|source| CommandedError::Trajectory { drone: d.id, source })?;
                Ok(d)
            })
            .collect::<Result<Vec<_>, CommandedError>>()?;
        Ok(Show::new(show.name(), show.dt(), *show.stage(), drones)?)
    }

    /// Drones the planner commanded earlier whose commanded path (their plan, then its
    /// last point held) meets another drone's between `t0` and `t_end` (the planners pass
    /// the new incident's hold limit, [`crate::prioritized::RrtDagPlanner::hold_until`]) on `commanded` (the
    /// [`show`](Self::show)): an earlier plan was checked only until its own `t_end`, and
    /// the formation around it changed since, so a new plan must move them too (it checks
    /// only its movers against the rest).
    pub fn held_in_the_way(
        &self,
        commanded: &Show,
        grid: &Grid,
        body: &Body,
        failed: &[DroneId],
        t0: u32,
        t_end: u32,
    ) -> Vec<DroneId> {
        let mine: Vec<DroneId> = self
            .latest
            .iter()
            .filter(|(d, (by, _))| *by == By::Planner && !failed.contains(d))
            .map(|(d, _)| *d)
            .collect();
        if mine.is_empty() {
            return mine;
        }
        let to = t_end.max(t0 + 1);
        let mut table = Reservations::for_plans(grid, body);
        for d in commanded.drones() {
            if !failed.contains(&d.id) {
                table.reserve(d.id, &d.trajectory, t0, to);
            }
        }
        table.seal();
        mine.into_iter()
            .filter(|d| {
                commanded
                    .drone(*d)
                    .and_then(|dr| dr.trajectory.window(t0, to.min(dr.trajectory.end_step())))
                    .is_some_and(|w| table.trajectory_conflicts(*d, &w, t0).is_some())
            })
            .collect()
    }

    /// The planner's whole formation plan: every drone whose latest command is the
    /// planner's and that has not failed, its command held at its last point until
    /// `until` (so that it covers the newest incident's `t_end`).
    pub fn planner_formation(&self, failed: &[DroneId], until: u32) -> Result<FormationPlan, CommandedError> {
        let plans = self
            .latest
            .iter()
            .filter(|(d, (by, _))| *by == By::Planner && !failed.contains(d))
            .map(|(d, (_, t))| {
                let trajectory = if t.end_step() >= until {
                    t.clone()
                } else {
                    let mut pts = t.points().to_vec();
                    let last = *pts.last().unwrap_or(&nalgebra::Point3::origin());
                    pts.extend(std::iter::repeat_n(last, (until - t.end_step()) as usize));
                    Trajectory::new(t.start_step(), pts)
                        .map_err(|source| CommandedError::Trajectory { drone: *d, source })?
                };
                Ok(DronePlan {
                    drone: *d,
                    trajectory,
                })
            })
            .collect::<Result<Vec<_>, CommandedError>>()?;
        Ok(FormationPlan { plans })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use showguard_shared::grid::Stage;
    use showguard_shared::show::Drone;

    fn show() -> Show {
        let stage = Stage::new([-20.0, -20.0, 0.0], [20.0, 20.0, 30.0]).unwrap();
        let drones = (0..3)
            .map(|i| Drone {
                id: DroneId(i),
                name: format!("d{i}"),
                hidden: false,
                trajectory: Trajectory::hover(0, Point3::new(f64::from(i) * 4.0, 0.0, 10.0), 50).unwrap(),
                leds: Vec::new(),
            })
            .collect();
        Show::new("t", 0.1, stage, drones).unwrap()
    }

    fn plan(d: u32, from: u32, p: Point3<f64>, len: usize) -> FormationPlan {
        FormationPlan {
            plans: vec![DronePlan {
                drone: DroneId(d),
                trajectory: Trajectory::hover(from, p, len).unwrap(),
            }],
        }
    }

    #[test]
    fn commanded_show_flies_the_show_then_the_plan_then_holds() {
        let s = show();
        let mut c = Commanded::new();
        c.record(By::Planner, &plan(1, 10, Point3::new(4.0, 5.0, 10.0), 5));
        let cs = c.show(&s).unwrap();
        let t = &cs.drone(DroneId(1)).unwrap().trajectory;
        assert_eq!(t.at(9).unwrap(), Point3::new(4.0, 0.0, 10.0));
        assert_eq!(t.at(12).unwrap(), Point3::new(4.0, 5.0, 10.0));
        assert_eq!(t.at(40).unwrap(), Point3::new(4.0, 5.0, 10.0));
        assert_eq!(
            cs.drone(DroneId(0)).unwrap().trajectory,
            s.drone(DroneId(0)).unwrap().trajectory
        );
    }

    #[test]
    fn planner_formation_holds_until_and_skips_failed_and_recovered() {
        let mut c = Commanded::new();
        c.record(By::Planner, &plan(0, 10, Point3::new(0.0, 5.0, 10.0), 5));
        c.record(By::Planner, &plan(1, 10, Point3::new(4.0, 5.0, 10.0), 5));
        c.record(By::Planner, &plan(2, 10, Point3::new(8.0, 5.0, 10.0), 5));
        c.record(By::Recovery, &plan(2, 20, Point3::new(8.0, 0.0, 10.0), 5));
        let f = c.planner_formation(&[DroneId(1)], 30).unwrap();
        assert_eq!(f.plans.len(), 1);
        assert_eq!(f.plans[0].drone, DroneId(0));
        assert_eq!(f.plans[0].trajectory.start_step(), 10);
        assert_eq!(f.plans[0].trajectory.end_step(), 30);
        assert_eq!(f.plans[0].trajectory.at(30).unwrap(), Point3::new(0.0, 5.0, 10.0));
    }

    #[test]
    fn a_parked_drone_on_a_flying_drones_path_is_held_in_the_way() {
        let s = show();
        let mut c = Commanded::new();
        // Drone 0 parks on drone 1's spot; drone 2 parks out of the way.
        c.record(By::Planner, &plan(0, 0, Point3::new(4.0, 0.0, 10.0), 5));
        c.record(By::Planner, &plan(2, 0, Point3::new(8.0, 8.0, 10.0), 5));
        let cs = c.show(&s).unwrap();
        let grid = Grid::new(*s.stage(), showguard_shared::grid::GridSpec::default()).unwrap();
        let held = c.held_in_the_way(&cs, &grid, &Body::default(), &[], 10, 30);
        assert_eq!(held, vec![DroneId(0)]);
    }
}
