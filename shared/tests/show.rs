//! Show model and generator: generated shows validate clean, broken shows are reported
//! with the right drones and times.

#![allow(clippy::unwrap_used)]

use nalgebra::Point3;
use showguard_shared::config::ShowLimits;
use showguard_shared::show::{Drone, DroneId, Rgb, Show, ViolationKind};
use showguard_shared::showgen::{GenerateParams, generate};
use showguard_shared::{Stage, Trajectory};

fn generated(drones: usize, seed: u64) -> Show {
    generate(&GenerateParams {
        drones,
        seed,
        ..GenerateParams::default()
    })
    .unwrap()
}

fn assert_clean(show: &Show) {
    let report = show.validate(&ShowLimits::default(), show.stage());
    let first: Vec<String> = report.violations.iter().take(5).map(|v| v.to_string()).collect();
    assert!(
        report.is_clean(),
        "{} violations, first: {first:#?}",
        report.violations.len()
    );
    let min = report.min_distance.expect("closest pair");
    assert!(min.distance >= 2.0, "{min:?}");
    assert!(report.max_speed_xy.unwrap().value <= 8.0 + 1e-6);
    assert!(report.max_speed_z.unwrap().value <= 2.0 + 1e-6);
    assert!(report.max_accel.unwrap().value <= 4.0 + 1e-6);
    assert!(report.max_altitude.unwrap().value <= 120.0);
}

#[test]
fn generated_100_validates_clean() {
    let show = generated(100, 7);
    assert_eq!(show.drones().len(), 105);
    assert_eq!(show.hidden_count(), 5);
    assert_clean(&show);
}

#[test]
fn generated_500_validates_clean() {
    let show = generated(500, 1);
    assert_eq!(show.drones().len(), 525);
    assert_eq!(show.hidden_count(), 25);
    assert_clean(&show);
}

/// The planner bench's fleet size (a 2,000-drone show also validates clean, but its
/// formation assignments take most of a minute on two cores).
#[test]
fn generated_1000_validates_clean() {
    let show = generated(1000, 3);
    assert_eq!(show.hidden_count(), 50);
    assert_clean(&show);
}

#[test]
fn generator_is_deterministic_and_seed_dependent() {
    let a = generated(60, 11);
    let b = generated(60, 11);
    let c = generated(60, 12);
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn hidden_spares_stay_dark_and_visible_drones_light_up() {
    let show = generated(80, 5);
    for d in show.drones() {
        let lit = d.leds.iter().any(|&c| c != Rgb::BLACK);
        assert_eq!(lit, !d.hidden, "{}", d.name);
    }
}

fn hover_track(p: Point3<f64>, steps: usize) -> Vec<Point3<f64>> {
    vec![p; steps]
}

fn drone(name: &str, track: Vec<Point3<f64>>) -> Drone {
    Drone {
        id: DroneId(0),
        name: name.into(),
        hidden: false,
        trajectory: Trajectory::new(0, track).unwrap(),
        leds: Vec::new(),
    }
}

#[test]
fn broken_show_names_drones_and_times() {
    let dt = 0.1;
    let steps = 100;
    // Three drones hovering at 50 m; "b" comes within 1 m of "a" from t = 3.0 s to 4.0 s;
    // "c" jumps 2 m sideways in one step at t = 6.0 s (20 m/s).
    let a = hover_track(Point3::new(0.0, 0.0, 50.0), steps);
    let mut b = hover_track(Point3::new(5.0, 0.0, 50.0), steps);
    for p in &mut b[30..=40] {
        *p = Point3::new(1.0, 0.0, 50.0);
    }
    let mut c = hover_track(Point3::new(-20.0, 0.0, 50.0), steps);
    for p in &mut c[61..] {
        *p = Point3::new(-22.0, 0.0, 50.0);
    }
    let stage = Stage::new([-50.0, -50.0, 0.0], [50.0, 50.0, 100.0]).unwrap();
    let show = Show::new(
        "broken",
        dt,
        stage,
        vec![drone("a", a), drone("b", b), drone("c", c)],
    )
    .unwrap();
    let report = show.validate(&ShowLimits::default(), &stage);
    assert!(!report.is_clean());

    let close: Vec<_> = report
        .violations
        .iter()
        .filter(|v| v.kind == ViolationKind::TooClose)
        .collect();
    assert_eq!(close.len(), 1, "{close:?}");
    assert_eq!(close[0].names, vec!["a", "b"]);
    assert!((close[0].t_start - 3.0).abs() < 1e-9 && (close[0].t_end - 4.0).abs() < 1e-9);
    assert!((close[0].worst - 1.0).abs() < 1e-9);

    let fast: Vec<_> = report
        .violations
        .iter()
        .filter(|v| v.kind == ViolationKind::HorizontalSpeed)
        .collect();
    // "b" also jumps (4 m in a step) when it moves in and out; "c" jumps once.
    let c_fast: Vec<_> = fast.iter().filter(|v| v.names == vec!["c"]).collect();
    assert_eq!(c_fast.len(), 1);
    assert!((c_fast[0].t_start - 6.0).abs() < 1e-9);
    assert!((c_fast[0].worst - 20.0).abs() < 1e-6);
    assert!(
        report
            .violations
            .iter()
            .any(|v| v.kind == ViolationKind::Acceleration && v.names == vec!["c"])
    );
    assert!(
        !report.violations.iter().any(|v| v.names == vec!["a"]),
        "a breaks nothing alone"
    );
    let min = report.min_distance.unwrap();
    assert_eq!((min.a, min.b), (DroneId(0), DroneId(1)));
    assert!((min.distance - 1.0).abs() < 1e-9);
    // Messages name the drones and the time.
    let text = close[0].to_string();
    assert!(
        text.contains("\"a\"") && text.contains("\"b\"") && text.contains("3.00"),
        "{text}"
    );
}

#[test]
fn leaving_the_stage_and_altitude_are_reported() {
    let dt = 0.1;
    let mut track: Vec<Point3<f64>> = (0..=300)
        .map(|s| Point3::new(0.0, 0.0, (f64::from(s) * 0.2).min(50.0)))
        .collect();
    // Dips to 15 m mid-show, then climbs out of the stage.
    for p in &mut track[260..270] {
        p.z = 49.0;
    }
    let stage = Stage::new([-10.0, -10.0, 0.0], [10.0, 10.0, 60.0]).unwrap();
    let mut up = track.clone();
    for (i, p) in up.iter_mut().enumerate().skip(280) {
        p.z = 50.0 + (i - 280) as f64 * 0.2 * 10.0;
    }
    let mut dip = track;
    for p in &mut dip[270..275] {
        p.z = 15.0;
    }
    for p in &mut dip[275..] {
        p.z = 30.0;
    }
    let show = Show::new("alt", dt, stage, vec![drone("up", up), drone("dip", dip)]).unwrap();
    let report = show.validate(
        &ShowLimits {
            min_spacing: 0.5,
            ..ShowLimits::default()
        },
        &stage,
    );
    let kinds = |name: &str| -> Vec<ViolationKind> {
        report
            .violations
            .iter()
            .filter(|v| v.names == vec![name.to_string()])
            .map(|v| v.kind)
            .collect()
    };
    assert!(kinds("up").contains(&ViolationKind::OutOfStage));
    let low: Vec<_> = report
        .violations
        .iter()
        .filter(|v| v.kind == ViolationKind::TooLow)
        .collect();
    assert_eq!(low.len(), 1);
    assert_eq!(low[0].names, vec!["dip"]);
    assert!((low[0].t_start - 27.0).abs() < 1e-9, "{:?}", low[0]);
}

#[test]
fn a_stage_stretched_by_a_broken_keyframe_names_the_drone_that_stretches_it() {
    let good = generated(100, 3);
    let spec = showguard_shared::grid::GridSpec::default();
    assert!(good.grid(spec).is_ok());
    // Drone 17 is reported 1,000 km east for one sample at t = 5 s; the stage is the box
    // of every trajectory, as a .skyc import without a configured stage makes it.
    let mut drones = good.drones().to_vec();
    let mut pts = drones[17].trajectory.points().to_vec();
    pts[50].x += 1.0e6;
    drones[17].trajectory = Trajectory::new(0, pts).unwrap();
    let all = drones.iter().flat_map(|d| d.trajectory.points().iter().copied());
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in all {
        for ax in 0..3 {
            lo[ax] = lo[ax].min(p[ax]);
            hi[ax] = hi[ax].max(p[ax]);
        }
    }
    let name = drones[17].name.clone();
    let broken = Show::new("broken", good.dt(), Stage::new(lo, hi).unwrap(), drones).unwrap();
    let far = broken.farthest_sample().unwrap();
    assert_eq!((far.drone, far.name.as_str()), (DroneId(17), name.as_str()));
    assert!((far.t - 5.0).abs() < 1e-9 && far.distance > 9.9e5, "{far:?}");
    let e = broken.grid(spec).unwrap_err().to_string();
    assert!(e.contains("too large for 32-bit cell keys"), "{e}");
    assert!(
        e.contains(&format!("drone '{name}' (#17)")) && e.contains("t = 5.0 s"),
        "{e}"
    );
}
