//! A trajectory sampled at the grid's time step.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Positions of one drone at consecutive grid steps `start_step, start_step + 1, …`.
///
/// Invariant: at least one point; every point finite (checked by [`Trajectory::new`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    start_step: u32,
    points: Vec<Point3<f64>>,
}

/// A trajectory that breaks the invariant.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// No points at all.
    #[error("trajectory has no points")]
    Empty,
    /// A NaN or infinite coordinate.
    #[error("trajectory point at step {step} is not finite")]
    NotFinite {
        /// Step of the bad point.
        step: u32,
    },
    /// More points than steps addressable by `u32`.
    #[error("trajectory is too long")]
    TooLong,
}

impl Trajectory {
    /// A trajectory starting at `start_step`.
    pub fn new(start_step: u32, points: Vec<Point3<f64>>) -> Result<Self, TrajectoryError> {
        if points.is_empty() {
            return Err(TrajectoryError::Empty);
        }
        if u32::try_from(points.len())
            .ok()
            .and_then(|n| start_step.checked_add(n))
            .is_none()
        {
            return Err(TrajectoryError::TooLong);
        }
        if let Some(i) = points
            .iter()
            .position(|p| !p.coords.iter().all(|c| c.is_finite()))
        {
            return Err(TrajectoryError::NotFinite {
                step: start_step + i as u32,
            });
        }
        Ok(Self { start_step, points })
    }

    /// A drone standing still at `p` from `start_step` for `len` steps (at least one).
    pub fn hover(start_step: u32, p: Point3<f64>, len: usize) -> Result<Self, TrajectoryError> {
        Self::new(start_step, vec![p; len.max(1)])
    }

    /// First step.
    pub fn start_step(&self) -> u32 {
        self.start_step
    }

    /// Last step (inclusive).
    pub fn end_step(&self) -> u32 {
        // Fits: checked in `new`.
        self.start_step + self.points.len() as u32 - 1
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a trajectory has at least one point.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The first step from which the trajectory stays where it ends (its end step when
    /// it still moves there).
    pub fn at_rest_from(&self) -> u32 {
        let Some(last) = self.points.last() else {
            return self.start_step;
        };
        let moving = self.points.iter().rposition(|p| (p - last).norm() > 1e-6);
        self.start_step + moving.map_or(0, |i| i as u32 + 1)
    }

    /// The samples.
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// Position at `step`, if the trajectory covers it.
    pub fn at(&self, step: u32) -> Option<Point3<f64>> {
        let i = step.checked_sub(self.start_step)? as usize;
        self.points.get(i).copied()
    }

    /// Position at `step`, holding the first point before the start and the last after
    /// the end (a drone waits on its pad and stays where it landed).
    pub fn at_clamped(&self, step: u32) -> Point3<f64> {
        let i = step.saturating_sub(self.start_step) as usize;
        self.points[i.min(self.points.len() - 1)]
    }

    /// Velocity over the step `[step, step+1)` (m/s), zero outside the trajectory.
    pub fn velocity(&self, step: u32, dt: f64) -> Vector3<f64> {
        match (self.at(step), self.at(step.saturating_add(1))) {
            (Some(a), Some(b)) => (b - a) / dt,
            _ => Vector3::zeros(),
        }
    }

    /// The trajectory standing still at its last point until `until` (unchanged when it
    /// already reaches `until`): a drone that stays where its plan leaves it.
    pub fn held_until(&self, until: u32) -> Self {
        let mut points = self.points.clone();
        let last = points[points.len() - 1];
        points.extend(std::iter::repeat_n(
            last,
            until.saturating_sub(self.end_step()) as usize,
        ));
        Self {
            start_step: self.start_step,
            points,
        }
    }

    /// The part of the trajectory from `from` to `to` (inclusive), if it covers both.
    pub fn window(&self, from: u32, to: u32) -> Option<Self> {
        if from < self.start_step || to > self.end_step() || from > to {
            return None;
        }
        let a = (from - self.start_step) as usize;
        let b = (to - self.start_step) as usize;
        Some(Self {
            start_step: from,
            points: self.points[a..=b].to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_trajectory_stays_at_its_last_point_until_the_step_asked() {
        let t = Trajectory::new(10, vec![Point3::new(0.0, 0.0, 1.0), Point3::new(1.0, 0.0, 1.0)]).unwrap();
        let h = t.held_until(14);
        assert_eq!((h.start_step(), h.end_step()), (10, 14));
        assert_eq!(h.at(11), t.at(11));
        assert_eq!(h.at(14), Some(Point3::new(1.0, 0.0, 1.0)));
        assert_eq!(h.at_rest_from(), 11);
        // Already long enough: unchanged.
        assert_eq!(t.held_until(11), t);
        assert_eq!(t.held_until(3), t);
    }
}
