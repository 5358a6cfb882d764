//! The straight-line baseline: every mover flies straight to the nearest free parking cell
//! and hovers there until `t_end`. It ignores the probabilities (a path may cross risky
//! tiles) and other drones' paths; the collision check of the result is reported, not
//! enforced. It is the yardstick of the RRT-DAG planner.

use crate::risk::RiskField;
use crate::{
    MotionLimits, PlanError, PlanOutcome, formation_with_show, parks_at, shell_cells, straight_move,
    who_moves,
};
use nalgebra::Point3;
use showguard_fusion::{Fusion, ParkingSpace};
use showguard_shared::footprint::Body;
use showguard_shared::grid::Grid;
use showguard_shared::plan::{DronePlan, FormationPlan};
use showguard_shared::show::{DroneId, Show};

/// The straight-line-to-nearest-parking baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StraightLine {
    /// Speed and acceleration limits, parking spacing.
    pub limits: MotionLimits,
    /// How far to search for a parking cell, in cells.
    pub search_radius: u32,
}

impl Default for StraightLine {
    fn default() -> Self {
        Self {
            limits: MotionLimits::default(),
            search_radius: 80,
        }
    }
}

impl StraightLine {
    /// The nearest parking cell to `p` whose body footprint is all parking space and that
    /// keeps `limits.parking_spacing` from the cells already taken.
    fn nearest_parking(
        &self,
        grid: &Grid,
        body: &Body,
        parking: &ParkingSpace,
        p: &Point3<f64>,
        taken: &[Point3<f64>],
    ) -> Option<Point3<f64>> {
        let c = grid.cell_of(p).ok()?;
        let mut best: Option<(f64, Point3<f64>)> = None;
        for r in 0..=self.search_radius as i64 {
            // Once a candidate is found, one more shell can still hold a closer one.
            if let Some((d, _)) = best
                && (r as f64 - 1.0) * grid.spec().cell > d
            {
                break;
            }
            for cell in shell_cells(grid, c, r, 1) {
                let Ok(key) = grid.cell_key(cell) else { continue };
                if !parking.contains(grid, key) {
                    continue;
                }
                let centre = grid.cell_center(cell);
                let d = (centre - p).norm();
                if best.is_some_and(|(bd, _)| bd <= d) {
                    continue;
                }
                if taken
                    .iter()
                    .any(|t| (t - centre).norm() < self.limits.parking_spacing)
                {
                    continue;
                }
                if parks_at(grid, body, parking, &centre) {
                    best = Some((d, centre));
                }
            }
        }
        best.map(|(_, p)| p)
    }

    /// Plans every mover of an incident.
    pub fn plan(
        &self,
        show: &Show,
        grid: &Grid,
        body: &Body,
        fusion: &Fusion,
        failed: &[DroneId],
    ) -> Result<PlanOutcome, PlanError> {
        let movers = who_moves(show, grid, body, fusion, failed);
        let widened = fusion.ensure_parking(grid, body, movers.len(), self.limits.parking_spacing);
        let parking = widened.as_ref().unwrap_or(&fusion.parking);
        let mut taken: Vec<Point3<f64>> = Vec::new();
        let mut plans = Vec::new();
        let mut unplaced = Vec::new();
        let dt = grid.spec().dt;
        for &(id, _) in &movers {
            let Some(d) = show.drone(id) else { continue };
            let start = d.trajectory.at_clamped(fusion.t0);
            match self.nearest_parking(grid, body, parking, &start, &taken) {
                Some(goal) => {
                    taken.push(goal);
                    let trajectory =
                        straight_move(id, start, goal, fusion.t0, fusion.t_end, dt, &self.limits)?;
                    plans.push(DronePlan {
                        drone: id,
                        trajectory,
                    });
                }
                None => unplaced.push(id),
            }
        }
        let plan = FormationPlan { plans };
        let end = plan
            .plans
            .iter()
            .map(|p| p.trajectory.end_step())
            .max()
            .unwrap_or(fusion.t_end)
            .max(fusion.t_end);
        let collision =
            formation_with_show(show, &plan, fusion.t0, end, failed).check_collision_free(grid, body);
        let risk = RiskField::new(grid, body, &fusion.combined);
        let psafe: Vec<(DroneId, f64)> = plan
            .plans
            .iter()
            .map(|p| (p.drone, (-risk.trajectory_cost(&p.trajectory, fusion.t0)).exp()))
            .collect();
        let score = psafe.iter().map(|(_, p)| p).sum();
        Ok(PlanOutcome {
            plan,
            movers,
            unplaced,
            kept: Vec::new(),
            outside_parking: Vec::new(),
            collision,
            psafe,
            score,
            parking_fallback: parking.fallback().copied(),
        })
    }
}
