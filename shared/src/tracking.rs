//! Where a drone flying a trajectory really is: behind it, where the trajectory asks for
//! more than the drone's tilt can give against its drag and the wind.
//!
//! A multicopter accelerates by tilting, and its tilt is bounded (ArduPilot `ANGLE_MAX`);
//! the same tilt holds its drag at speed, so at its top airspeed it has nothing left to
//! accelerate with. A show designed in still air may ask for 6 m/s and 4 m/s² into a
//! headwind: the drone then falls behind its reference, metres at times, and catches up
//! where the show slows down. Its neighbours fall behind alike (the show keeps apart from
//! itself), but a transit planned against the show's nominal positions meets the drone
//! where it really is.
//!
//! [`TrackingModel::follow`] flies a reference with a point-mass model of a multicopter's
//! position loop (a PD on the reference with its acceleration fed forward, the tilt and
//! thrust limits, quadratic drag against the wind read at the base station);
//! [`TrackingModel::lag_traces`] turns where the model falls behind into trajectories from
//! the reference to a little beyond the model's position, for a reservation table: a
//! drone is on one of them or between two, closer than a body to one.

use crate::G;
use crate::show::{DroneId, Show};
use crate::trajectory::Trajectory;
use nalgebra::{Point3, Vector2, Vector3};

/// Most lag traces of one run of lag.
pub const MAX_TRACES: usize = 48;

/// Lags shorter than this, m, make no traces (the body around the reference covers them).
pub const MIN_LAG: f64 = 0.2;

/// How far beyond the model's lag the traces reach (gusts, model error): 1.25 × the lag.
pub const LAG_MARGIN: f64 = 1.25;

/// How far sideways of the line from the reference to the model a drone out of tilt may
/// drift, as a share of its lag (a crosswind gust it cannot hold either).
pub const SIDE_SHARE: f64 = 0.06;

/// The most a drone drifts sideways, m.
pub const MAX_SIDE: f64 = 1.0;

/// How far a wind reading may move before [`ShowLag`]'s traces are made again, m/s.
pub const WIND_TOLERANCE: f64 = 0.25;

/// Integration sub-steps per trajectory step.
const SUBSTEPS: u32 = 2;

/// A point-mass model of a drone flying a reference in the wind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingModel {
    /// Mean wind (east, north), m/s.
    pub wind: Vector2<f64>,
    /// Largest tilt of the thrust from vertical, radians.
    pub max_tilt: f64,
    /// Top level-flight airspeed, m/s (where the drag takes all the tilt).
    pub max_airspeed: f64,
    /// Natural frequency of the position loop, rad/s (critically damped).
    pub bandwidth: f64,
    /// Largest thrust over weight.
    pub thrust_to_weight: f64,
    /// Gust the model assumes against the reference's horizontal direction on top of the
    /// mean wind, m/s: the lag of a drone near its top airspeed hangs on the gusts, and a
    /// model that assumes a headwind gust everywhere falls behind at least as far as the
    /// drone does (the traces reach from the reference to the model).
    pub gust: f64,
}

impl TrackingModel {
    /// Quadratic drag constant, 1/m: the drag at the top airspeed equals what the largest
    /// tilt gives level.
    pub fn drag_k(&self) -> f64 {
        G * self.max_tilt.tan() / (self.max_airspeed * self.max_airspeed).max(1e-6)
    }

    /// The model's positions flying `traj` over `from..=to` (clamped to the trajectory),
    /// from rest on the reference (its position and velocity) at `from`.
    pub fn follow(&self, traj: &Trajectory, dt: f64, from: u32, to: u32) -> Vec<Point3<f64>> {
        let from = from.max(traj.start_step());
        let to = to.min(traj.end_step());
        if from > to || dt.is_nan() || dt <= 0.0 {
            return Vec::new();
        }
        let k = self.drag_k();
        let (kp, kd) = (self.bandwidth * self.bandwidth, 2.0 * self.bandwidth);
        let wind = Vector3::new(self.wind.x, self.wind.y, 0.0);
        let drag = |v: &Vector3<f64>, wind: &Vector3<f64>| {
            let air = v - wind;
            -k * air.norm() * air
        };
        let tan = self.max_tilt.tan();
        let top = self.thrust_to_weight * G;
        let h = dt / f64::from(SUBSTEPS);
        let mut p = traj.at_clamped(from);
        let mut v = traj.velocity(from, dt);
        let mut out = Vec::with_capacity((to - from + 1) as usize);
        for s in from..=to {
            out.push(p);
            for q in 0..SUBSTEPS {
                let (rp, rv, ra) = reference(traj, s, f64::from(q) / f64::from(SUBSTEPS), dt);
                let ahead = Vector3::new(rv.x, rv.y, 0.0);
                let w = match ahead.try_normalize(1e-6) {
                    Some(d) => wind - d * self.gust,
                    None => wind,
                };
                let want = ra + (rp - p) * kp + (rv - v) * kd;
                let mut thrust = want + Vector3::new(0.0, 0.0, G) - drag(&v, &w);
                thrust.z = thrust.z.max(0.0);
                let xy = thrust.xy().norm();
                let max_xy = thrust.z * tan;
                if xy > max_xy && xy > 0.0 {
                    thrust.x *= max_xy / xy;
                    thrust.y *= max_xy / xy;
                }
                let n = thrust.norm();
                if n > top {
                    thrust *= top / n;
                }
                v += (thrust - Vector3::new(0.0, 0.0, G) + drag(&v, &w)) * h;
                p += v * h;
            }
        }
        out
    }

    /// The runs of steps of `from..=to` where the model flying `traj` is [`MIN_LAG`] or
    /// more off it, each with its traces: from the reference to [`LAG_MARGIN`] × the model's
    /// offset, `spacing` m or less apart at the run's largest offset (at most
    /// [`MAX_TRACES`] per run). The model starts `warm_up` steps before `from` (on the
    /// reference there), so a lag already built up at `from` is in it.
    pub fn lag_traces(
        &self,
        traj: &Trajectory,
        dt: f64,
        from: u32,
        to: u32,
        warm_up: u32,
        spacing: f64,
    ) -> Vec<LagRun> {
        let begin = from.saturating_sub(warm_up).max(traj.start_step());
        let model = self.follow(traj, dt, begin, to);
        let first = from.max(begin);
        let off: Vec<(u32, Point3<f64>, Vector3<f64>)> = model
            .iter()
            .enumerate()
            .map(|(i, m)| (begin + i as u32, *m))
            .filter(|&(s, _)| s >= first)
            .map(|(s, m)| {
                let n = traj.at_clamped(s);
                (s, n, (m - n) * LAG_MARGIN)
            })
            .collect();
        let mut out = Vec::new();
        let mut i = 0;
        while i < off.len() {
            if off[i].2.norm() < MIN_LAG * LAG_MARGIN {
                i += 1;
                continue;
            }
            // One run, a step of margin on each side (where the traces meet the reference).
            let a = i.saturating_sub(1);
            let mut b = i;
            while b + 1 < off.len() && off[b + 1].2.norm() >= MIN_LAG * LAG_MARGIN {
                b += 1;
            }
            let b_end = (b + 1).min(off.len() - 1);
            let run = &off[a..=b_end];
            let worst = run.iter().map(|o| o.2.norm()).fold(0.0, f64::max);
            let n = ((worst / spacing.max(1e-3)).ceil() as usize).clamp(1, MAX_TRACES);
            // A drone out of tilt cannot hold a crosswind gust either: it drifts sideways
            // too, by up to SIDE_SHARE of its lag (at most MAX_SIDE), so a run whose lag
            // reaches the side lanes' width gets a lane on either side as well.
            let lanes: &[f64] = if worst * SIDE_SHARE >= MIN_LAG {
                &[0.0, 1.0, -1.0]
            } else {
                &[0.0]
            };
            let traces = lanes
                .iter()
                .flat_map(|&lane| (1..=n).map(move |k| (lane, k as f64 / n as f64)))
                .filter_map(|(lane, f)| {
                    let pts = run
                        .iter()
                        .map(|&(_, p, d)| {
                            let across = Vector3::new(-d.y, d.x, 0.0)
                                .try_normalize(1e-9)
                                .unwrap_or_else(Vector3::zeros);
                            let side = (d.norm() * SIDE_SHARE).min(MAX_SIDE);
                            p + d * f + across * (lane * side * f)
                        })
                        .collect();
                    Trajectory::new(run[0].0, pts).ok()
                })
                .collect();
            if let Some(reference) = traj.window(run[0].0, run[run.len() - 1].0) {
                out.push(LagRun { reference, traces });
            }
            i = b_end + 1;
        }
        out
    }
}

/// A run of steps where a drone falls behind its reference, and the traces between.
#[derive(Debug, Clone, PartialEq)]
pub struct LagRun {
    /// The reference over the run (a plan that differs from it is not this run's).
    pub reference: Trajectory,
    /// The traces, from next to the reference to beyond the model.
    pub traces: Vec<Trajectory>,
}

/// The lag traces of every drone of a show over the whole show in one wind: made once per
/// show and wind reading (a few tens of milliseconds for 500 drones), cut per plan.
#[derive(Debug, Clone, PartialEq)]
pub struct ShowLag {
    wind: Vector2<f64>,
    /// Per drone (by index), its runs.
    runs: Vec<Vec<LagRun>>,
}

impl ShowLag {
    /// The traces of every drone of `show` flown by `model`, `spacing` m apart or less,
    /// on up to `threads` threads.
    pub fn new(show: &Show, model: &TrackingModel, spacing: f64, threads: usize) -> Self {
        let dt = show.dt();
        let drones = show.drones();
        let per = drones.len().div_ceil(threads.max(1)).max(1);
        let runs = std::thread::scope(|sc| {
            let handles: Vec<_> = drones
                .chunks(per)
                .map(|chunk| {
                    sc.spawn(move || {
                        chunk
                            .iter()
                            .map(|d| {
                                let t = &d.trajectory;
                                model.lag_traces(t, dt, t.start_step(), t.end_step(), 0, spacing)
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        });
        Self {
            wind: model.wind,
            runs,
        }
    }

    /// The traces of `show` in the wind reading `wind` (east, north, m/s) by the model of
    /// `config`: `cache` when it holds for the reading ([`holds_for`](Self::holds_for)),
    /// else made again into it; `None` when `config` switches the model off. `spacing` and
    /// `threads` as for [`new`](Self::new).
    pub fn cached<'c>(
        cache: &'c mut Option<ShowLag>,
        show: &Show,
        config: &crate::config::TrackingConfig,
        wind: [f64; 2],
        spacing: f64,
        threads: usize,
    ) -> Option<&'c ShowLag> {
        let model = config.model(wind)?;
        if !cache.as_ref().is_some_and(|l| l.holds_for(model.wind)) {
            let clock = std::time::Instant::now();
            let lag = ShowLag::new(show, &model, spacing, threads);
            tracing::debug!(
                traces = lag.len(),
                ?wind,
                ms = clock.elapsed().as_secs_f64() * 1e3,
                "lag traces made"
            );
            *cache = Some(lag);
        }
        cache.as_ref()
    }

    /// The wind the traces were made for.
    pub fn wind(&self) -> Vector2<f64> {
        self.wind
    }

    /// Whether the traces hold for the wind reading `wind`: within [`WIND_TOLERANCE`] of
    /// theirs (a new reading that differs more asks for new traces).
    pub fn holds_for(&self, wind: Vector2<f64>) -> bool {
        (self.wind - wind).norm() <= WIND_TOLERANCE
    }

    /// Number of traces over the whole show.
    pub fn len(&self) -> usize {
        self.runs.iter().flatten().map(|r| r.traces.len()).sum()
    }

    /// Whether no drone ever falls behind.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The traces of `drone` flying `traj` over `from..=to`, cut to it: those of the runs
    /// where `traj` is the reference the traces were made for (a drone sent elsewhere by a
    /// plan has none there).
    pub fn traces<'s>(
        &'s self,
        drone: DroneId,
        traj: &'s Trajectory,
        from: u32,
        to: u32,
    ) -> impl Iterator<Item = Trajectory> + 's {
        self.runs
            .get(drone.0 as usize)
            .into_iter()
            .flatten()
            .filter(move |r| {
                let (a, b) = (from.max(r.reference.start_step()), to.min(r.reference.end_step()));
                a <= b && (a..=b).all(|s| traj.at(s).is_some_and(|p| Some(p) == r.reference.at(s)))
            })
            .flat_map(move |r| r.traces.iter())
            .filter_map(move |t| t.window(from.max(t.start_step()), to.min(t.end_step())))
    }
}

/// The reference at step `s` plus fraction `f`: position (linear), velocity of the step,
/// acceleration (second differences, blended).
fn reference(traj: &Trajectory, s: u32, f: f64, dt: f64) -> (Point3<f64>, Vector3<f64>, Vector3<f64>) {
    if s >= traj.end_step() {
        return (traj.at_clamped(s), Vector3::zeros(), Vector3::zeros());
    }
    let pm = traj.at_clamped(s.saturating_sub(1).max(traj.start_step()));
    let p0 = traj.at_clamped(s);
    let p1 = traj.at_clamped(s + 1);
    let p2 = traj.at_clamped(s + 2);
    let a0 = (p1 - p0 - (p0 - pm)) / (dt * dt);
    let a1 = (p2 - p1 - (p1 - p0)) / (dt * dt);
    (p0 + (p1 - p0) * f, (p1 - p0) / dt, a0 * (1.0 - f) + a1 * f)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hovers 2 s, flies east at `v` m/s (reached at 4 m/s²) for `n` steps of 0.1 s,
    /// stops at 4 m/s² and hovers 6 s.
    fn dash(v: f64, n: u32) -> Trajectory {
        let mut x = 0.0;
        let mut speed = 0.0f64;
        let mut pts = vec![Point3::new(0.0, 0.0, 50.0); 20];
        for _ in 0..n {
            speed = (speed + 0.4).min(v);
            x += speed * 0.1;
            pts.push(Point3::new(x, 0.0, 50.0));
        }
        while speed > 0.0 {
            speed = (speed - 0.4).max(0.0);
            x += speed * 0.1;
            pts.push(Point3::new(x, 0.0, 50.0));
        }
        pts.extend(std::iter::repeat_n(Point3::new(x, 0.0, 50.0), 60));
        Trajectory::new(0, pts).unwrap()
    }

    fn model(wind_x: f64) -> TrackingModel {
        TrackingModel {
            wind: Vector2::new(wind_x, 0.0),
            max_tilt: 35f64.to_radians(),
            max_airspeed: 10.0,
            bandwidth: 2.0,
            thrust_to_weight: 2.0,
            gust: 0.0,
        }
    }

    fn behind(t: &Trajectory, m: &[Point3<f64>]) -> Vec<f64> {
        m.iter()
            .enumerate()
            .map(|(s, p)| t.at_clamped(s as u32).x - p.x)
            .collect()
    }

    #[test]
    fn the_drag_at_the_top_airspeed_takes_all_of_the_largest_tilt() {
        let m = model(0.0);
        let drag = m.drag_k() * m.max_airspeed * m.max_airspeed;
        assert!((drag - G * m.max_tilt.tan()).abs() < 1e-9);
    }

    #[test]
    fn a_dash_into_a_headwind_falls_behind_and_catches_up_where_the_show_stops() {
        let t = dash(8.0, 60);
        // Headwind 5 m/s, top airspeed 10 m/s: at most 5 m/s over ground while the show
        // asks for 8.
        let head = behind(&t, &model(-5.0).follow(&t, 0.1, 0, t.end_step()));
        let worst = head.iter().copied().fold(0.0, f64::max);
        assert!(worst > 8.0, "falls far behind: {worst} m");
        assert!(
            head[..19].iter().all(|d| d.abs() < 0.05),
            "on the reference while hovering"
        );
        let last = *head.last().unwrap();
        assert!(last.abs() < 0.3, "caught up after the dash: {last} m");
        // Still air: the same dash is flown within a few decimetres.
        let calm = behind(&t, &model(0.0).follow(&t, 0.1, 0, t.end_step()));
        assert!(
            calm.iter().all(|d| d.abs() < 0.5),
            "{:?}",
            calm.iter().copied().fold(0.0, f64::max)
        );
        // A tailwind: not behind either.
        let tail = behind(&t, &model(5.0).follow(&t, 0.1, 0, t.end_step()));
        assert!(tail.iter().all(|d| *d < 0.5));
        // An assumed headwind gust makes the model fall behind further.
        let gusty = TrackingModel {
            gust: 2.0,
            ..model(-3.0)
        };
        let g = behind(&t, &gusty.follow(&t, 0.1, 0, t.end_step()));
        let plain = behind(&t, &model(-3.0).follow(&t, 0.1, 0, t.end_step()));
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        assert!(max(&g) > max(&plain) + 0.5, "{} vs {}", max(&g), max(&plain));
    }

    #[test]
    fn a_shows_traces_are_those_of_the_drones_still_flying_it() {
        let dashing = dash(8.0, 60);
        let hover = Trajectory::hover(0, Point3::new(0.0, 20.0, 50.0), dashing.len()).unwrap();
        let drone = |i: u32, t: &Trajectory| crate::show::Drone {
            id: DroneId(i),
            name: format!("d{i}"),
            hidden: false,
            trajectory: t.clone(),
            leds: vec![],
        };
        let stage = crate::grid::Stage::new([-100.0, -100.0, 0.0], [100.0, 100.0, 100.0]).unwrap();
        let show = Show::new("dash", 0.1, stage, vec![drone(0, &dashing), drone(1, &hover)]).unwrap();
        let lag = ShowLag::new(&show, &model(-5.0), 0.5, 2);
        assert!(lag.holds_for(Vector2::new(-5.1, 0.1)) && !lag.holds_for(Vector2::new(-4.0, 0.0)));
        let end = dashing.end_step();
        let made: usize = model(-5.0)
            .lag_traces(&dashing, 0.1, 0, end, 0, 0.5)
            .iter()
            .map(|r| r.traces.len())
            .sum();
        assert!(made > 0);
        assert_eq!(lag.traces(DroneId(0), &dashing, 0, end).count(), made);
        assert_eq!(lag.len(), made);
        assert_eq!(
            lag.traces(DroneId(1), &hover, 0, end).count(),
            0,
            "a hover never lags"
        );
        // Sent elsewhere by a plan over the dash: not the show's lag.
        let elsewhere = Trajectory::hover(0, Point3::new(50.0, 0.0, 50.0), dashing.len()).unwrap();
        assert_eq!(lag.traces(DroneId(0), &elsewhere, 0, end).count(), 0);
        // Cut to the steps asked.
        let cut: Vec<Trajectory> = lag.traces(DroneId(0), &dashing, 40, 45).collect();
        assert!(cut.iter().all(|t| t.start_step() >= 40 && t.end_step() <= 45));
        assert!(
            lag.traces(DroneId(0), &dashing, end + 1, end + 10)
                .next()
                .is_none()
        );
    }

    #[test]
    fn lag_traces_fill_the_gap_between_the_reference_and_beyond_the_model() {
        let t = dash(8.0, 60);
        let m = model(-5.0);
        let runs = m.lag_traces(&t, 0.1, 40, t.end_step(), 40, 0.5);
        assert_eq!(runs.len(), 1, "one dash, one run");
        let traces = &runs[0].traces;
        // A lag of metres: a lane of traces on the line and one on either side of it.
        assert!(
            traces.len() >= 3 * 8 && traces.len().is_multiple_of(3),
            "{} traces",
            traces.len()
        );
        let n = traces.len() / 3;
        assert_eq!(
            runs[0].reference,
            t.window(runs[0].reference.start_step(), runs[0].reference.end_step())
                .unwrap()
        );
        let follow = m.follow(&t, 0.1, 0, t.end_step());
        for s in 40..=t.end_step() {
            let nominal = t.at_clamped(s);
            let far = nominal + (follow[s as usize] - nominal) * LAG_MARGIN;
            let gap = (far - nominal).norm();
            for i in 0..=10 {
                let p = nominal + (far - nominal) * (f64::from(i) / 10.0);
                let near = traces[..n]
                    .iter()
                    .filter_map(|tr| tr.at(s))
                    .chain([nominal])
                    .map(|q| (q - p).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    near <= (gap / n as f64).max(MIN_LAG * LAG_MARGIN) + 1e-9,
                    "step {s}: {near} m from a trace"
                );
            }
            // The side lanes: beside the line by up to SIDE_SHARE of the lag.
            let side = (gap * SIDE_SHARE).min(MAX_SIDE);
            if let (Some(a), Some(b)) = (traces[2 * n - 1].at(s), traces[3 * n - 1].at(s)) {
                assert!(((a - b).norm() - 2.0 * side).abs() < 1e-6, "step {s}");
            }
        }
        // Still air at a walking pace: no traces.
        let slow = dash(2.0, 60);
        assert!(
            model(0.0)
                .lag_traces(&slow, 0.1, 0, slow.end_step(), 0, 0.5)
                .is_empty()
        );
    }
}
