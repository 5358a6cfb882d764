//! Each failure response matches its calibration (sim/CALIBRATION.md).

#![allow(clippy::unwrap_used)]

use nalgebra::Point3;
use showguard_shared::show::{Drone, DroneId, Show};
use showguard_shared::{Stage, Trajectory};
use showguard_sim::dynamics::FailureMode;
use showguard_sim::fleet::{Fleet, ScheduledFailure, Status};
use showguard_sim::params::{SimParams, WindParams};
use std::sync::Arc;

const DT: f64 = 0.1;

/// A one-drone show: launched from `home`, hovering at `at` from step 1 on for 200 s.
fn hover_show(home: Point3<f64>, at: Point3<f64>) -> Arc<Show> {
    let mut pts = vec![home];
    pts.extend(std::iter::repeat_n(at, 2000));
    let d = Drone {
        id: DroneId(0),
        name: "d".into(),
        hidden: false,
        trajectory: Trajectory::new(0, pts).unwrap(),
        leds: vec![],
    };
    let stage = Stage::new([-300.0, -300.0, 0.0], [300.0, 300.0, 150.0]).unwrap();
    Arc::new(Show::new("hover", DT, stage, vec![d]).unwrap())
}

/// Flies the failure until ground contact; returns (t, position) per step.
fn fly(
    mode: FailureMode,
    home: Point3<f64>,
    at: Point3<f64>,
    wind: WindParams,
    seed: u64,
) -> Vec<(f64, Point3<f64>)> {
    let show = hover_show(home, at);
    let params = SimParams {
        wind,
        ..SimParams::default()
    };
    let onset = 1.0;
    let f = ScheduledFailure {
        drone: DroneId(0),
        onset,
        mode,
    };
    let mut fleet = Fleet::new(show, params, 0.3, vec![f], onset, seed);
    let mut track = vec![(fleet.time(), fleet.states()[0].p)];
    for _ in 0..3000 {
        fleet.advance();
        track.push((fleet.time(), fleet.states()[0].p));
        if matches!(fleet.status()[0], Status::Down { .. }) {
            return track;
        }
    }
    panic!("no ground contact in 300 s for {mode:?}");
}

fn still() -> WindParams {
    WindParams {
        mean: [0.0, 0.0],
        gust_sigma: 0.0,
        gust_tau: 5.0,
    }
}

/// Mean vertical speed between the first times the track passes `z_hi` and `z_lo`.
fn descent_rate(track: &[(f64, Point3<f64>)], z_hi: f64, z_lo: f64) -> f64 {
    let t_hi = track.iter().find(|(_, p)| p.z <= z_hi).unwrap().0;
    let t_lo = track.iter().find(|(_, p)| p.z <= z_lo).unwrap().0;
    (z_hi - z_lo) / (t_lo - t_hi)
}

#[test]
fn drop_reaches_terminal_speed_and_ends_on_the_ground() {
    let params = SimParams::default();
    let vt = params.airframe.terminal_speed();
    assert!((10.0..=15.0).contains(&vt), "level-flight terminal speed {vt}");
    for seed in 0..8 {
        let track = fly(
            FailureMode::Drop,
            Point3::origin(),
            Point3::new(0.0, 0.0, 100.0),
            still(),
            seed,
        );
        let (t_end, p_end) = *track.last().unwrap();
        assert_eq!(p_end.z, 0.0);
        let fall = t_end - 1.0;
        // 100 m with v_t ≈ 10.6–15.1 m/s (Cd·A ± 30 %): 7.5–11.5 s (vacuum would be 4.5 s).
        assert!((7.5..=11.5).contains(&fall), "fall took {fall} s");
        // Speed just before impact ≈ the tumbling airframe's terminal speed.
        let n = track.len();
        let v = (track[n - 3].1 - track[n - 2].1).norm() / DT;
        assert!((10.0 * 0.8..=15.5).contains(&v), "impact speed {v}");
        // Tumbling drifts sideways a little, not far.
        let lateral = p_end.xy().coords.norm();
        assert!(lateral < 15.0, "lateral drift {lateral} m");
    }
}

#[test]
fn land_descends_at_wpnav_speed_dn_then_land_speed_and_holds_position() {
    let wind = WindParams {
        mean: [3.0, 0.0],
        gust_sigma: 0.5,
        gust_tau: 5.0,
    };
    let track = fly(
        FailureMode::Land { gps: true },
        Point3::origin(),
        Point3::new(10.0, 5.0, 60.0),
        wind,
        1,
    );
    let high = descent_rate(&track, 50.0, 15.0);
    let low = descent_rate(&track, 8.0, 2.0);
    assert!((high - 1.5).abs() < 0.1, "first stage {high} m/s");
    assert!((low - 0.5).abs() < 0.05, "final stage {low} m/s");
    let (t_end, p_end) = *track.last().unwrap();
    // (60 − 10)/1.5 + 10/0.5 ≈ 53 s plus the braking.
    assert!(
        (50.0..=60.0).contains(&(t_end - 1.0)),
        "landing took {} s",
        t_end - 1.0
    );
    let drift = (p_end.xy() - Point3::new(10.0, 5.0, 0.0).xy()).norm();
    assert!(drift < 1.0, "GPS position hold drifted {drift} m");
}

#[test]
fn land_without_gps_drifts_with_the_wind() {
    let wind = WindParams {
        mean: [4.0, -2.0],
        gust_sigma: 0.0,
        gust_tau: 5.0,
    };
    let track = fly(
        FailureMode::Land { gps: false },
        Point3::origin(),
        Point3::new(0.0, 0.0, 40.0),
        wind,
        2,
    );
    let (t_end, p_end) = *track.last().unwrap();
    let dur = t_end - 1.0;
    let expected = nalgebra::Vector2::new(4.0, -2.0) * dur;
    let got = p_end.xy().coords;
    // It starts at rest relative to the ground and needs a few seconds to catch the wind.
    assert!(
        (got - expected).norm() < 0.2 * expected.norm(),
        "drift {got:?}, wind·t {expected:?}"
    );
    assert!((descent_rate(&track, 35.0, 12.0) - 1.5).abs() < 0.1);
}

#[test]
fn rtl_climbs_to_rtl_alt_flies_home_at_wpnav_speed_and_lands() {
    let home = Point3::new(150.0, 0.0, 0.0);
    // Below RTL_ALT: climbs to 15 m first.
    let track = fly(FailureMode::Rtl, home, Point3::new(0.0, 0.0, 8.0), still(), 3);
    let top = track.iter().map(|(_, p)| p.z).fold(0.0, f64::max);
    assert!((top - 15.0).abs() < 0.3, "climbed to {top} m");
    let climb_done = track.iter().find(|(_, p)| p.z >= 14.9).unwrap().0;
    let x_then = track.iter().find(|(t, _)| *t >= climb_done).unwrap().1.x;
    assert!(x_then.abs() < 1.0, "left before reaching RTL_ALT: x = {x_then}");
    // Cruise at 10 m/s.
    let speeds: Vec<f64> = track
        .windows(2)
        .map(|w| (w[1].1 - w[0].1).xy().norm() / DT)
        .collect();
    let vmax = speeds.iter().cloned().fold(0.0, f64::max);
    assert!((vmax - 10.0).abs() < 0.3, "cruise {vmax} m/s");
    let (_, p_end) = *track.last().unwrap();
    assert!(
        (p_end.xy() - home.xy()).norm() < 1.0,
        "landed at {p_end:?}, home {home:?}"
    );
    // Above RTL_ALT: keeps its altitude while returning.
    let track = fly(FailureMode::Rtl, home, Point3::new(0.0, 0.0, 60.0), still(), 4);
    let mid = track.iter().find(|(_, p)| p.x >= 75.0).unwrap().1;
    assert!((mid.z - 60.0).abs() < 0.5, "altitude on the way {}", mid.z);
}

#[test]
fn acceleration_to_cruise_follows_wpnav_accel() {
    let home = Point3::new(200.0, 0.0, 0.0);
    let track = fly(FailureMode::Rtl, home, Point3::new(0.0, 0.0, 50.0), still(), 5);
    let t5 = track.iter().find(|(_, p)| p.x >= 5.0).unwrap().0;
    let t_cruise = track
        .windows(2)
        .find(|w| (w[1].1 - w[0].1).xy().norm() / DT >= 9.5)
        .unwrap()[0]
        .0;
    // 0 → 10 m/s at 2.5 m/s² takes 4 s (+ controller lag).
    assert!(
        (3.5..=5.5).contains(&(t_cruise - 1.0)),
        "reached cruise after {} s",
        t_cruise - 1.0
    );
    assert!(t5 > 1.0);
}

/// Seven drones 3 m apart at 40 m: hover 2 s, fly west at 6 m/s (4 m/s² up and down) for
/// 8 s, hover 2 s, fly back east the same way, hover 4 s.
fn dash_show() -> Arc<Show> {
    let mut speeds = vec![0.0; 20];
    for dir in [-1.0, 1.0] {
        let mut v = 0.0f64;
        while v < 6.0 {
            v = (v + 0.4).min(6.0);
            speeds.push(dir * v);
        }
        speeds.extend(std::iter::repeat_n(dir * 6.0, 80));
        while v > 0.0 {
            v = (v - 0.4).max(0.0);
            speeds.push(dir * v);
        }
        speeds.extend(std::iter::repeat_n(0.0, 20));
    }
    speeds.extend(std::iter::repeat_n(0.0, 20));
    let drones = (0..7u32)
        .map(|i| {
            let mut x = 60.0;
            let pts = speeds
                .iter()
                .map(|v| {
                    x += v * DT;
                    Point3::new(x, 3.0 * f64::from(i), 40.0)
                })
                .collect();
            Drone {
                id: DroneId(i),
                name: format!("d{i}"),
                hidden: false,
                trajectory: Trajectory::new(0, pts).unwrap(),
                leds: vec![],
            }
        })
        .collect();
    let stage = Stage::new([-300.0, -300.0, 0.0], [300.0, 300.0, 150.0]).unwrap();
    Arc::new(Show::new("dash", DT, stage, drones).unwrap())
}

#[test]
fn drones_that_fall_behind_the_show_in_a_headwind_stay_near_its_lag_traces() {
    use showguard_shared::config::TrackingConfig;
    use showguard_shared::tracking::ShowLag;
    let show = dash_show();
    // A 4 m/s wind from the west with 1 m/s gusts: 6 m/s westwards asks for the
    // airframe's top airspeed (10.6 m/s) and more in a gust.
    let wind = WindParams {
        mean: [4.0, 0.0],
        gust_sigma: 1.0,
        gust_tau: 5.0,
    };
    // The product's defaults, with the wind reading as the base station has it, and the
    // body radius the stages use as the spacing.
    let model = TrackingConfig::default().model(wind.mean).unwrap();
    let lag = ShowLag::new(&show, &model, 0.3, 1);
    let traces: Vec<Vec<Trajectory>> = show
        .drones()
        .iter()
        .map(|d| {
            lag.traces(d.id, &d.trajectory, 0, d.trajectory.end_step())
                .collect()
        })
        .collect();
    let planning_radius = showguard_shared::Body::default().planning_radius();
    let (mut lagging, mut outside, mut worst_lag, mut worst_off) = (0usize, 0usize, 0.0f64, 0.0f64);
    for seed in 1..=3 {
        let params = SimParams {
            wind,
            ..SimParams::default()
        };
        let mut fleet = Fleet::new(show.clone(), params, 0.3, vec![], 0.0, seed);
        while fleet.step_index() + 1 < show.n_steps() as u32 {
            fleet.advance();
            let s = fleet.step_index();
            for (i, d) in show.drones().iter().enumerate() {
                let p = fleet.states()[i].p;
                let nominal = d.trajectory.at_clamped(s);
                let lag = (p - nominal).norm();
                worst_lag = worst_lag.max(lag);
                if lag <= planning_radius {
                    continue;
                }
                lagging += 1;
                // How far the drone is from the nearest body the tables hold for it.
                let off = traces[i]
                    .iter()
                    .filter_map(|t| t.at(s))
                    .map(|q| (q - p).norm())
                    .fold(lag, f64::min);
                worst_off = worst_off.max(off);
                outside += usize::from(off > planning_radius);
            }
        }
    }
    assert!(
        worst_lag > 2.0,
        "the drones do fall behind: at most {worst_lag:.2} m"
    );
    assert!(
        lagging > 100,
        "{lagging} samples behind by more than a planning radius"
    );
    // Within a planning radius of a reserved body, so that a transit kept a planning
    // radius from it does not touch the drone (contact: two body radii).
    let contact = 2.0 * showguard_shared::Body::default().radius;
    assert!(
        (outside as f64) <= 0.01 * lagging as f64 && worst_off < contact,
        "{outside} of {lagging} lagging samples more than {planning_radius} m off every lag trace (worst {worst_off:.2} m)"
    );
}
