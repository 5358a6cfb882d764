//! Transits: how a hidden drone flies from where it is to a rendezvous on a slot's
//! trajectory within the speed and acceleration limits.
//!
//! A transit is one cubic Hermite curve (or two joined at a detour waypoint) from the
//! hidden drone's position and velocity at the plan's start to the slot's position **and
//! velocity** at the rendezvous, so the drone arrives already flying the slot: no jump in
//! position or velocity at either end (the same one-action edges as the planner's
//! RRT-DAG). On a cubic Hermite curve the acceleration is linear in time, so its largest
//! norm is at one of the two ends (exact); the speed is a quadratic curve, checked at 17
//! points against 95 % of the limits (the ends are the show's own velocities).

use crate::RecoveryError;
use nalgebra::{Point3, Vector3};
use showguard_planner::MotionLimits;
use showguard_shared::Trajectory;
use showguard_shared::grid::Grid;
use showguard_shared::show::DroneId;

/// Share of the speed limits an interior point of a transit may use.
const SPEED_MARGIN: f64 = 0.95;
/// Share of the acceleration limit a transit may use.
const ACCEL_MARGIN: f64 = 0.9;
/// Speed samples per Hermite piece (τ = 0, 1/16, …, 1).
const SPEED_SAMPLES: u32 = 16;

/// The interior samples `k` (τ = k / [`SPEED_SAMPLES`]) in the order they are checked:
/// the middle first, then the quarters, then the rest. A piece that is too fast is
/// usually too fast in its middle (the speed of a curve from rest to rest peaks there at
/// 1.5× the average), so most rejected pieces cost one sample; every sample is checked
/// before a piece is accepted, so the answer is the same in any order.
const SAMPLE_ORDER: [u32; 15] = [8, 4, 12, 2, 6, 10, 14, 1, 3, 5, 7, 9, 11, 13, 15];

/// One cubic Hermite piece: from `(p, v)` to `(q, u)` in `t` seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hermite {
    /// Start position.
    pub p: Point3<f64>,
    /// Start velocity, m/s.
    pub v: Vector3<f64>,
    /// End position.
    pub q: Point3<f64>,
    /// End velocity, m/s.
    pub u: Vector3<f64>,
    /// Duration, s (> 0).
    pub t: f64,
}

impl Hermite {
    /// Position at time `s ∈ [0, t]`.
    pub fn at(&self, s: f64) -> Point3<f64> {
        let x = (s / self.t).clamp(0.0, 1.0);
        let (x2, x3) = (x * x, x * x * x);
        let h00 = 2.0 * x3 - 3.0 * x2 + 1.0;
        let h10 = x3 - 2.0 * x2 + x;
        let h01 = -2.0 * x3 + 3.0 * x2;
        let h11 = x3 - x2;
        Point3::from(
            self.p.coords * h00 + self.v * (h10 * self.t) + self.q.coords * h01 + self.u * (h11 * self.t),
        )
    }

    /// Velocity at normalised time `x ∈ [0, 1]`, m/s.
    fn velocity(&self, x: f64) -> Vector3<f64> {
        let d = self.q - self.p;
        d * (6.0 * x * (1.0 - x) / self.t)
            + self.v * (3.0 * x * x - 4.0 * x + 1.0)
            + self.u * (3.0 * x * x - 2.0 * x)
    }

    /// The accelerations at the two ends, m/s² (a cubic's acceleration is linear in time,
    /// so the larger of the two is the largest of the piece).
    fn end_accels(&self) -> (Vector3<f64>, Vector3<f64>) {
        let d = self.q - self.p;
        let t = self.t;
        let a0 = (d * (6.0 / t) - self.v * 4.0 - self.u * 2.0) / t;
        let a1 = (d * (-6.0 / t) + self.v * 2.0 + self.u * 4.0) / t;
        (a0, a1)
    }

    /// The larger acceleration norm of the two ends (the largest of the piece), m/s².
    pub fn max_accel(&self) -> f64 {
        let (a0, a1) = self.end_accels();
        a0.norm().max(a1.norm())
    }

    /// Whether the piece keeps within `lim` (speed at the interior samples, acceleration
    /// everywhere) and inside the grid.
    pub fn within(&self, lim: &MotionLimits, grid: &Grid) -> bool {
        // Norms compared squared (no square root per sample: this runs for every pair of
        // the cost table, a few times per rendezvous step tried).
        let amax = ACCEL_MARGIN * lim.max_accel;
        let (a0, a1) = self.end_accels();
        let a2 = a0.norm_squared().max(a1.norm_squared());
        if self.t.is_nan() || self.t <= 0.0 || a2.is_nan() || a2 > amax * amax {
            return false;
        }
        let (vxy, vz) = (SPEED_MARGIN * lim.max_speed_xy, SPEED_MARGIN * lim.max_speed_z);
        for k in SAMPLE_ORDER {
            let x = f64::from(k) / f64::from(SPEED_SAMPLES);
            let w = self.velocity(x);
            if w.xy().norm_squared() > vxy * vxy || w.z.abs() > vz {
                return false;
            }
        }
        // In the grid: on the stage (what `Grid::cell_of` asks first, without the cell).
        let stage = grid.stage();
        (0..=4).all(|k| stage.contains(&self.at(self.t * f64::from(k) / 4.0)))
    }

    /// Necessary condition for [`Hermite::within`], a few flops: the average velocity and
    /// the velocity change fit the limits.
    pub fn may_fit(
        p: &Point3<f64>,
        v: &Vector3<f64>,
        q: &Point3<f64>,
        u: &Vector3<f64>,
        t: f64,
        lim: &MotionLimits,
    ) -> bool {
        let d = q - p;
        let (reach_xy, dv) = (
            SPEED_MARGIN * lim.max_speed_xy * t,
            ACCEL_MARGIN * lim.max_accel * t,
        );
        t > 0.0
            && d.xy().norm_squared() <= reach_xy * reach_xy
            && d.z.abs() <= SPEED_MARGIN * lim.max_speed_z * t
            && (u - v).norm_squared() <= dv * dv
    }

    /// Arc length, m (16 chords).
    pub fn length(&self) -> f64 {
        let mut len = 0.0;
        let mut prev = self.p;
        for k in 1..=16 {
            let q = self.at(self.t * f64::from(k) / 16.0);
            len += (q - prev).norm();
            prev = q;
        }
        len
    }
}

/// A transit: Hermite pieces flown one after the other from the plan's start step.
#[derive(Debug, Clone, PartialEq)]
pub struct Transit {
    /// The pieces (one, or two through a detour waypoint).
    pub pieces: Vec<Hermite>,
}

impl Transit {
    /// Total duration, s.
    pub fn duration(&self) -> f64 {
        self.pieces.iter().map(|h| h.t).sum()
    }

    /// Position `s` seconds after the start.
    pub fn at(&self, mut s: f64) -> Point3<f64> {
        for h in &self.pieces {
            if s <= h.t {
                return h.at(s);
            }
            s -= h.t;
        }
        self.pieces.last().map_or_else(Point3::origin, |h| h.q)
    }

    /// `then`, flown after hovering at `p` for `hold` s (a drone at rest waiting for the
    /// way to clear before it leaves).
    pub fn after_hold(p: Point3<f64>, hold: f64, then: Transit) -> Transit {
        let rest = Hermite {
            p,
            v: Vector3::zeros(),
            q: p,
            u: Vector3::zeros(),
            t: hold,
        };
        Transit {
            pieces: std::iter::once(rest).chain(then.pieces).collect(),
        }
    }

    /// Arc length, m.
    pub fn length(&self) -> f64 {
        self.pieces.iter().map(Hermite::length).sum()
    }

    /// Whether every piece is within the limits and the grid.
    pub fn within(&self, lim: &MotionLimits, grid: &Grid) -> bool {
        self.pieces.iter().all(|h| h.within(lim, grid))
    }
}

/// The state a hidden drone starts its transit from, and the slot it flies to.
#[derive(Debug, Clone, Copy)]
pub struct Leg<'a> {
    /// Position at the plan's start step.
    pub p: Point3<f64>,
    /// Velocity there, m/s.
    pub v: Vector3<f64>,
    /// The slot's trajectory.
    pub slot: &'a Trajectory,
    /// The plan's start step.
    pub start: u32,
}

impl Leg<'_> {
    /// Slot position and velocity at `step` (velocity of the step ending there when the
    /// slot has no later sample, so the drone arrives as the slot does).
    pub fn target(&self, step: u32, dt: f64) -> (Point3<f64>, Vector3<f64>) {
        let q = self.slot.at_clamped(step);
        let u = if self.slot.at(step.saturating_add(1)).is_some() {
            self.slot.velocity(step, dt)
        } else {
            Vector3::zeros()
        };
        (q, u)
    }

    /// The direct transit arriving at `step`, if it keeps within the limits.
    pub fn direct(&self, step: u32, dt: f64, lim: &MotionLimits, grid: &Grid) -> Option<Transit> {
        if step <= self.start {
            return None;
        }
        let t = f64::from(step - self.start) * dt;
        let (q, u) = self.target(step, dt);
        if !Hermite::may_fit(&self.p, &self.v, &q, &u, t, lim) {
            return None;
        }
        let h = Hermite {
            p: self.p,
            v: self.v,
            q,
            u,
            t,
        };
        h.within(lim, grid).then(|| Transit { pieces: vec![h] })
    }

    /// A transit arriving at `step` through `waypoint` (halfway in time, flown at the
    /// average velocity of the whole transit), if it keeps within the limits.
    pub fn via(
        &self,
        step: u32,
        waypoint: Point3<f64>,
        dt: f64,
        lim: &MotionLimits,
        grid: &Grid,
    ) -> Option<Transit> {
        if step < self.start + 2 {
            return None;
        }
        let t = f64::from(step - self.start) * dt;
        let (q, u) = self.target(step, dt);
        let mid_v = (q - self.p) / t;
        let a = Hermite {
            p: self.p,
            v: self.v,
            q: waypoint,
            u: mid_v,
            t: t / 2.0,
        };
        let b = Hermite {
            p: waypoint,
            v: mid_v,
            q,
            u,
            t: t / 2.0,
        };
        let tr = Transit { pieces: vec![a, b] };
        tr.within(lim, grid).then_some(tr)
    }

    /// The earliest step in `start + 1 ..= last` at which a direct transit reaches the
    /// slot, with the straight-line distance to the rendezvous point.
    ///
    /// Steps are tried [`SCAN_STRIDE`] at a time, then the steps just before the first
    /// feasible one: feasibility grows with the time available except where the slot
    /// turns sharply, so a window shorter than the stride can be missed (the step found
    /// is always feasible).
    /// No rendezvous comes before `not_before` (a slot that a fallen drone still in the
    /// air may cross until then).
    ///
    /// `speed` bounds how fast the slot moves over `not_before ..= last` (see
    /// [`SlotSpeed`]): the scan jumps over the steps the middle of a transit could not
    /// even reach at the speed limits, which are not feasible either, so the step found
    /// is the same as when every step is tried.
    pub fn earliest(
        &self,
        not_before: u32,
        last: u32,
        dt: f64,
        lim: &MotionLimits,
        grid: &Grid,
        speed: &SlotSpeed,
    ) -> Option<(u32, f64)> {
        let first = not_before.max(self.start + 1);
        let last = last.min(self.slot.end_step());
        let feasible = |s: u32| -> Option<f64> {
            let t = f64::from(s - self.start) * dt;
            let (q, u) = self.target(s, dt);
            if !Hermite::may_fit(&self.p, &self.v, &q, &u, t, lim) {
                return None;
            }
            let h = Hermite {
                p: self.p,
                v: self.v,
                q,
                u,
                t,
            };
            h.within(lim, grid).then(|| (q - self.p).norm())
        };
        let mut s = first;
        while s <= last {
            if let Some(d) = feasible(s) {
                let back = s.saturating_sub(SCAN_STRIDE - 1).max(first);
                return (back..s)
                    .find_map(|e| feasible(e).map(|d| (e, d)))
                    .or(Some((s, d)));
            }
            if s == last {
                break;
            }
            let skip = self.unreachable_for(s, dt, lim, speed) / (f64::from(SCAN_STRIDE) * dt);
            // The stride points strictly less than `skip` strides ahead are unreachable.
            let strides = if skip.is_finite() && skip > 1.0 {
                (skip - 1e-6).ceil().min(f64::from(u32::MAX / 2)) as u32
            } else {
                1
            };
            s = s.saturating_add(SCAN_STRIDE.saturating_mul(strides)).min(last);
        }
        None
    }

    /// How long after step `s` (s) every direct transit of this leg is still too fast in
    /// its middle: a necessary condition of [`Hermite::within`] (its middle speed sample,
    /// `1.5 d / t − (v + u) / 4`), with the slot's distance and velocity bounded through
    /// `speed`. 0 when the middle of the transit arriving at `s` is within the limits.
    fn unreachable_for(&self, s: u32, dt: f64, lim: &MotionLimits, speed: &SlotSpeed) -> f64 {
        let t = f64::from(s.saturating_sub(self.start)) * dt;
        let d = self.slot.at_clamped(s) - self.p;
        // Per component (horizontal, vertical): distance D, own speed w, slot speed S and
        // limit V. Arriving τ later, the middle speed is at least
        // 1.5 (D − S τ) / (t + τ) − (w + S) / 4, above V while
        // τ < (1.5 D − K t) / (K + 1.5 S) with K = V + (w + S) / 4.
        let part = |dist: f64, own: f64, slot: f64, limit: f64| -> f64 {
            let k = limit + (own + slot) / 4.0;
            let gap = 1.5 * dist - k * t;
            if gap > 0.0 { gap / (k + 1.5 * slot) } else { 0.0 }
        };
        let xy = part(
            d.xy().norm(),
            self.v.xy().norm(),
            speed.xy,
            SPEED_MARGIN * lim.max_speed_xy,
        );
        let z = part(d.z.abs(), self.v.z.abs(), speed.z, SPEED_MARGIN * lim.max_speed_z);
        xy.max(z)
    }
}

/// Upper bounds on a slot's speed over a span of steps (m/s): the largest horizontal and
/// vertical distance it covers in one step, over `dt`. [`Leg::earliest`] uses them to
/// bound how near a later rendezvous point can be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlotSpeed {
    /// Horizontal, m/s.
    pub xy: f64,
    /// Vertical, m/s.
    pub z: f64,
}

impl SlotSpeed {
    /// The bounds of `slot` over the steps `from ..= to` (and the one after, whose
    /// velocity a rendezvous at `to` takes), a little widened against rounding.
    pub fn of(slot: &Trajectory, from: u32, to: u32, dt: f64) -> Self {
        let (mut xy, mut z) = (0.0f64, 0.0f64);
        let mut prev = None;
        for s in from..=to.saturating_add(1).min(slot.end_step()) {
            let p = slot.at_clamped(s);
            if let Some(q) = prev {
                let d: Vector3<f64> = p - q;
                xy = xy.max(d.xy().norm());
                z = z.max(d.z.abs());
            }
            prev = Some(p);
        }
        Self {
            xy: xy / dt * (1.0 + 1e-9) + 1e-9,
            z: z / dt * (1.0 + 1e-9) + 1e-9,
        }
    }
}

/// Steps between the rendezvous candidates [`Leg::earliest`] tries first.
pub const SCAN_STRIDE: u32 = 4;

/// A hidden drone's candidate plan: the transit sampled at every step from `start` up
/// to the step before `rendezvous`, then exactly the slot's samples from `rendezvous` to
/// its end. The merge checks candidates through [`PlanProbe::at`], which samples the
/// transit at the steps asked only (most candidates meet someone after a few queries),
/// and builds the [`Trajectory`] (a copy of the slot up to the show's end) of the accepted
/// one only, from the same samples.
#[derive(Debug, Clone)]
pub struct PlanProbe<'a> {
    start: u32,
    rendezvous: u32,
    transit: &'a Transit,
    dt: f64,
    slot: &'a Trajectory,
}

impl<'a> PlanProbe<'a> {
    /// `transit` flown from `start`, joining `slot` at `rendezvous` (≥ `start`; the slot
    /// must be defined from there on).
    pub fn new(transit: &'a Transit, start: u32, rendezvous: u32, slot: &'a Trajectory, dt: f64) -> Self {
        Self {
            start,
            rendezvous: rendezvous.max(start),
            transit,
            dt,
            slot,
        }
    }

    /// Position at `step`: `None` before `start` and after the slot's end.
    pub fn at(&self, step: u32) -> Option<Point3<f64>> {
        let k = step.checked_sub(self.start)?;
        if step < self.rendezvous {
            Some(self.transit.at(f64::from(k) * self.dt))
        } else {
            self.slot.at(step)
        }
    }

    /// The transit's samples, from `start` up to the step before the rendezvous.
    pub fn transit_samples(&self) -> impl Iterator<Item = Point3<f64>> + '_ {
        (self.start..self.rendezvous).map(|s| self.transit.at(f64::from(s - self.start) * self.dt))
    }

    /// The plan as a trajectory of `drone`.
    pub fn assemble(self, drone: DroneId) -> Result<Trajectory, RecoveryError> {
        let mut pts: Vec<Point3<f64>> = self.transit_samples().collect();
        pts.extend((self.rendezvous..=self.slot.end_step()).filter_map(|s| self.slot.at(s)));
        Trajectory::new(self.start, pts).map_err(|source| RecoveryError::Trajectory { drone, source })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use showguard_shared::grid::{GridSpec, Stage};

    /// A 100 × 100 × 40 m stage around the origin, default cells.
    pub(crate) fn grid() -> Grid {
        Grid::new(
            Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 40.0]).unwrap(),
            GridSpec::default(),
        )
        .unwrap()
    }

    #[test]
    fn a_probe_is_the_transit_then_the_slot_and_assembles_to_the_same_samples() {
        let slot = Trajectory::new(
            20,
            (0..40)
                .map(|i| Point3::new(10.0 + f64::from(i) * 0.1, 0.0, 10.0))
                .collect(),
        )
        .unwrap();
        let go = Transit {
            pieces: vec![Hermite {
                p: Point3::new(0.0, 0.0, 10.0),
                v: Vector3::zeros(),
                q: slot.at(30).unwrap(),
                u: Vector3::new(1.0, 0.0, 0.0),
                t: 2.0,
            }],
        };
        let probe = PlanProbe::new(&go, 10, 30, &slot, 0.1);
        assert_eq!(probe.transit_samples().count(), 20);
        let traj = probe.clone().assemble(DroneId(7)).unwrap();
        assert_eq!((traj.start_step(), traj.end_step()), (10, 59));
        for s in 0..70 {
            assert_eq!(probe.at(s), traj.at(s), "step {s}");
        }
        assert_eq!(probe.at(10), Some(go.at(0.0)));
        assert_eq!(probe.at(29), Some(go.at(f64::from(19) * 0.1)));
        assert_eq!(probe.at(30), slot.at(30));
        assert_eq!(probe.at(9), None);
        assert_eq!(probe.at(60), None);
    }

    #[test]
    fn a_transit_after_a_hold_hovers_then_flies_the_transit() {
        let p = Point3::new(1.0, 2.0, 10.0);
        let go = Transit {
            pieces: vec![Hermite {
                p,
                v: Vector3::zeros(),
                q: Point3::new(5.0, 2.0, 10.0),
                u: Vector3::zeros(),
                t: 4.0,
            }],
        };
        let late = Transit::after_hold(p, 1.5, go.clone());
        assert!((late.duration() - 5.5).abs() < 1e-12);
        assert!((late.length() - go.length()).abs() < 1e-12);
        for s in [0.0, 0.7, 1.5] {
            assert!((late.at(s) - p).norm() < 1e-12, "moved at {s} s");
        }
        for s in [0.5, 2.0, 4.0] {
            assert!((late.at(1.5 + s) - go.at(s)).norm() < 1e-12);
        }
        assert!(late.within(&MotionLimits::default(), &grid()));
    }

    #[test]
    fn hermite_meets_both_ends_and_its_acceleration_peaks_at_an_end() {
        let h = Hermite {
            p: Point3::new(0.0, 0.0, 10.0),
            v: Vector3::new(1.0, 0.0, 0.0),
            q: Point3::new(10.0, 5.0, 12.0),
            u: Vector3::new(0.0, 1.0, 0.0),
            t: 6.0,
        };
        assert!((h.at(0.0) - h.p).norm() < 1e-12);
        assert!((h.at(6.0) - h.q).norm() < 1e-12);
        // Second differences inside never exceed the end value (acceleration is linear).
        let dt = 0.01;
        let peak = (1..599)
            .map(|k| {
                let s = f64::from(k) * dt;
                ((h.at(s + dt).coords - h.at(s).coords * 2.0 + h.at(s - dt).coords) / (dt * dt)).norm()
            })
            .fold(0.0, f64::max);
        assert!(peak <= h.max_accel() + 1e-3, "{peak} > {}", h.max_accel());
        assert!(h.length() >= (h.q - h.p).norm());
    }

    #[test]
    fn every_interior_speed_sample_is_checked_once() {
        let mut k = SAMPLE_ORDER.to_vec();
        k.sort_unstable();
        assert_eq!(k, (1..SPEED_SAMPLES).collect::<Vec<_>>());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 200, .. Default::default() })]

        /// The scan that jumps over unreachable steps finds the step the scan of every
        /// stride point finds (infinite slot speeds: no jump), on slots that circle,
        /// climb and speed up.
        #[test]
        fn the_jumping_scan_finds_the_step_every_stride_point_finds(
            x in -40.0f64..40.0, y in -40.0f64..40.0, z in 0.5f64..39.0,
            vx in -3.0f64..3.0, vz in -1.0f64..1.0,
            radius in 0.0f64..30.0, omega in 0.0f64..0.6, climb in -0.5f64..0.5,
            from in 0u32..40, span in 1u32..400,
        ) {
            let g = grid();
            let dt = 0.1;
            let points: Vec<Point3<f64>> = (0..600)
                .map(|k| {
                    let t = f64::from(k) * dt;
                    let a = omega * t * (1.0 + 0.02 * t);
                    Point3::new(
                        radius * a.cos(),
                        radius * a.sin(),
                        (20.0 + climb * t).clamp(1.0, 39.0),
                    )
                })
                .collect();
            let slot = Trajectory::new(0, points).unwrap();
            let leg = Leg {
                p: Point3::new(x, y, z),
                v: Vector3::new(vx, 0.0, vz),
                slot: &slot,
                start: 0,
            };
            let lim = MotionLimits::default();
            let last = from + span;
            let every = SlotSpeed { xy: f64::INFINITY, z: f64::INFINITY };
            let bounded = SlotSpeed::of(&slot, from, last, dt);
            proptest::prop_assert_eq!(
                leg.earliest(from, last, dt, &lim, &g, &bounded),
                leg.earliest(from, last, dt, &lim, &g, &every)
            );
        }
    }

    #[test]
    fn earliest_rendezvous_of_a_hovering_slot_respects_the_speed_limit() {
        let g = grid();
        let slot = Trajectory::hover(0, Point3::new(20.0, 0.0, 10.0), 400).unwrap();
        let leg = Leg {
            p: Point3::new(0.0, 0.0, 10.0),
            v: Vector3::zeros(),
            slot: &slot,
            start: 0,
        };
        let lim = MotionLimits::default();
        let speed = SlotSpeed::of(&slot, 0, 399, 0.1);
        let (s, d) = leg.earliest(0, 399, 0.1, &lim, &g, &speed).unwrap();
        assert!((d - 20.0).abs() < 1e-9);
        // 20 m at ≤ 8 m/s takes ≥ 2.5 s; a Hermite curve peaks at 1.5× its average speed.
        let t = f64::from(s) * 0.1;
        assert!(t >= 20.0 * 1.5 / (0.95 * 8.0) - 0.1, "{t}");
        assert!(leg.direct(s - 1, 0.1, &lim, &g).is_none());
        // Out of reach before the slot ends.
        assert!(leg.earliest(0, 20, 0.1, &lim, &g, &speed).is_none());
    }
}
