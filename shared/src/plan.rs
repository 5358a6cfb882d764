//! Formation plans: one trajectory per drone, and the check that their footprints never
//! intersect.

use crate::footprint::{Body, step_cells};
use crate::grid::{CellKey, Grid, GridError, Tile};
use crate::show::DroneId;
use crate::trajectory::Trajectory;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// The trajectory one drone is to fly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DronePlan {
    /// The drone.
    pub drone: DroneId,
    /// Its positions, sampled at the grid's time step.
    pub trajectory: Trajectory,
}

/// Why a formation plan is not collision-free.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanConflict {
    /// Two drones' footprints share a tile.
    #[error("drones {a} and {b} collide in cell ({}, {}, {}) at step {}", tile.cell.i, tile.cell.j, tile.cell.k, tile.step)]
    Collision {
        /// The drone planned first.
        a: DroneId,
        /// The other drone.
        b: DroneId,
        /// The earliest shared tile.
        tile: Tile,
    },
    /// A plan leaves the stage.
    #[error("drone {drone} leaves the stage at step {step}: {source}")]
    OutOfStage {
        /// The drone.
        drone: DroneId,
        /// The step.
        step: u32,
        /// The position error.
        source: GridError,
    },
    /// A drone left where it is meets the show path of a vacant slot: whichever drone
    /// takes the slot over would hit it (the recovery's idle parked drones).
    #[error(
        "drone {drone} meets the show path of vacant slot {slot} in cell ({}, {}, {}) at step {}",
        tile.cell.i, tile.cell.j, tile.cell.k, tile.step
    )]
    OnVacantSlot {
        /// The drone in the way.
        drone: DroneId,
        /// The slot (the show drone it belonged to).
        slot: DroneId,
        /// The earliest shared tile.
        tile: Tile,
    },
    /// A drone has two plans.
    #[error("drone {0} has more than one plan")]
    DuplicateDrone(DroneId),
}

/// Plans for a set of drones over a common time span.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FormationPlan {
    /// One plan per drone.
    pub plans: Vec<DronePlan>,
}

impl FormationPlan {
    /// Checks that no two drones' footprints (swept segments included) share a tile.
    /// Returns the earliest conflict: the pair of drones and the tile.
    ///
    /// Works step by step, so memory stays proportional to one step's footprints.
    pub fn check_collision_free(&self, grid: &Grid, body: &Body) -> Result<(), PlanConflict> {
        self.check_pairs(grid, body, |_, _| true)
    }

    /// Like [`check_collision_free`](Self::check_collision_free), but only conflicts that
    /// involve one of `movers` count: the check of a new plan against the formation it
    /// joins (whatever the rest of the formation does among itself is not this plan's).
    pub fn check_collision_free_for(
        &self,
        grid: &Grid,
        body: &Body,
        movers: &std::collections::HashSet<DroneId>,
    ) -> Result<(), PlanConflict> {
        self.check_pairs(grid, body, |a, b| movers.contains(&a) || movers.contains(&b))
    }

    fn check_pairs(
        &self,
        grid: &Grid,
        body: &Body,
        counts: impl Fn(DroneId, DroneId) -> bool,
    ) -> Result<(), PlanConflict> {
        let mut seen = std::collections::HashSet::new();
        for p in &self.plans {
            if !seen.insert(p.drone) {
                return Err(PlanConflict::DuplicateDrone(p.drone));
            }
        }
        let Some(first) = self.plans.iter().map(|p| p.trajectory.start_step()).min() else {
            return Ok(());
        };
        let last = self
            .plans
            .iter()
            .map(|p| p.trajectory.end_step())
            .max()
            .unwrap_or(first);
        let mut owner: HashMap<CellKey, DroneId> = HashMap::new();
        let mut cells = Vec::new();
        for step in first..=last {
            owner.clear();
            // Conflicts of this step, reported by smallest cell key for determinism.
            let mut conflict: Option<(CellKey, DroneId, DroneId)> = None;
            for p in &self.plans {
                cells.clear();
                step_cells(grid, body, &p.trajectory, step, &mut cells).map_err(|source| {
                    PlanConflict::OutOfStage {
                        drone: p.drone,
                        step,
                        source,
                    }
                })?;
                for &c in &cells {
                    if let Some(&other) = owner.get(&c) {
                        if other != p.drone
                            && counts(other, p.drone)
                            && conflict.is_none_or(|(k, _, _)| c < k)
                        {
                            conflict = Some((c, other, p.drone));
                        }
                    } else {
                        owner.insert(c, p.drone);
                    }
                }
            }
            if let Some((c, a, b)) = conflict {
                return Err(PlanConflict::Collision {
                    a,
                    b,
                    tile: Tile {
                        cell: grid.cell(c),
                        step,
                    },
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn grid() -> Grid {
        crate::grid::test_grid()
    }

    fn line(drone: u32, from: Point3<f64>, to: Point3<f64>, steps: u32) -> DronePlan {
        let pts = (0..=steps)
            .map(|s| from + (to - from) * (f64::from(s) / f64::from(steps)))
            .collect();
        DronePlan {
            drone: DroneId(drone),
            trajectory: Trajectory::new(0, pts).unwrap(),
        }
    }

    #[test]
    fn parallel_drones_are_collision_free() {
        let plan = FormationPlan {
            plans: vec![
                line(0, Point3::new(-5.0, 0.0, 10.0), Point3::new(5.0, 0.0, 10.0), 20),
                line(1, Point3::new(-5.0, 3.0, 10.0), Point3::new(5.0, 3.0, 10.0), 20),
            ],
        };
        assert_eq!(plan.check_collision_free(&grid(), &Body::default()), Ok(()));
    }

    #[test]
    fn swapping_drones_collide_between_samples() {
        // They swap places in one step: the samples never coincide, the sweeps do.
        let a = Point3::new(-1.0, 0.0, 10.0);
        let b = Point3::new(1.0, 0.0, 10.0);
        let plan = FormationPlan {
            plans: vec![line(3, a, b, 1), line(7, b, a, 1)],
        };
        match plan.check_collision_free(&grid(), &Body::default()) {
            Err(PlanConflict::Collision { a, b, tile }) => {
                assert_eq!((a, b), (DroneId(3), DroneId(7)));
                assert_eq!(tile.step, 0);
            }
            other => panic!("expected a collision, got {other:?}"),
        }
    }

    #[test]
    fn only_conflicts_of_the_movers_count_in_the_checked_for_variant() {
        let a = Point3::new(-1.0, 0.0, 10.0);
        let b = Point3::new(1.0, 0.0, 10.0);
        // 3 and 7 swap (a conflict between two drones of the rest of the formation);
        // mover 9 flies clear of both.
        let mut plan = FormationPlan {
            plans: vec![
                line(3, a, b, 1),
                line(7, b, a, 1),
                line(9, Point3::new(-5.0, 5.0, 10.0), Point3::new(5.0, 5.0, 10.0), 1),
            ],
        };
        let movers: std::collections::HashSet<DroneId> = [DroneId(9)].into();
        assert!(plan.check_collision_free(&grid(), &Body::default()).is_err());
        assert_eq!(
            plan.check_collision_free_for(&grid(), &Body::default(), &movers),
            Ok(())
        );
        // Now the mover crosses drone 3's path: that one counts.
        plan.plans[2] = line(9, Point3::new(0.0, -3.0, 10.0), Point3::new(0.0, 3.0, 10.0), 1);
        match plan.check_collision_free_for(&grid(), &Body::default(), &movers) {
            Err(PlanConflict::Collision { a, b, .. }) => assert!(a == DroneId(9) || b == DroneId(9)),
            other => panic!("expected the mover's collision, got {other:?}"),
        }
    }

    #[test]
    fn leaving_the_stage_is_reported() {
        let plan = FormationPlan {
            plans: vec![line(
                0,
                Point3::new(0.0, 0.0, 10.0),
                Point3::new(0.0, 0.0, 50.0),
                4,
            )],
        };
        assert!(matches!(
            plan.check_collision_free(&grid(), &Body::default()),
            Err(PlanConflict::OutOfStage {
                drone: DroneId(0),
                ..
            })
        ));
    }
}
