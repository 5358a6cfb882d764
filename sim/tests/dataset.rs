//! The predictor's training dataset: determinism, file format, window/future semantics and
//! plausible per-class statistics.

#![allow(clippy::unwrap_used)]

use showguard_sim::dataset::{
    Dataset, DatasetError, DatasetParams, EndingKind, FORMAT_VERSION, MAGIC, dataset_info, decode_dataset,
    encode_dataset, generate_dataset, read_dataset, write_dataset,
};
use showguard_sim::dynamics::FailureClass;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A small but representative configuration.
fn small(episodes: usize, seed: u64) -> DatasetParams {
    DatasetParams {
        episodes,
        seed,
        shows: 2,
        show_drones: 60,
        ..DatasetParams::default()
    }
}

/// The 300-episode dataset shared by the statistics tests.
fn ds300() -> &'static Dataset {
    static DS: OnceLock<Dataset> = OnceLock::new();
    DS.get_or_init(|| generate_dataset(&small(300, 7), None).unwrap())
}

fn temp_path(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("showguard-dataset-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn same_params_give_bit_identical_datasets_whatever_the_threads() {
    let one = generate_dataset(
        &DatasetParams {
            threads: 1,
            ..small(40, 3)
        },
        None,
    )
    .unwrap();
    let two = generate_dataset(
        &DatasetParams {
            threads: 2,
            ..small(40, 3)
        },
        None,
    )
    .unwrap();
    let again = generate_dataset(
        &DatasetParams {
            threads: 2,
            ..small(40, 3)
        },
        None,
    )
    .unwrap();
    let bytes = |d: &Dataset| {
        // Thread count is a parameter: compare the episodes and everything else equal.
        let mut d = d.clone();
        d.params.threads = 0;
        encode_dataset(&d).unwrap()
    };
    assert_eq!(encode_dataset(&two).unwrap(), encode_dataset(&again).unwrap());
    assert_eq!(bytes(&one), bytes(&two));
    let ids: Vec<u64> = two.episodes.iter().map(|e| e.id).collect();
    assert_eq!(ids, (0..40).collect::<Vec<u64>>());

    let other = generate_dataset(
        &DatasetParams {
            threads: 2,
            ..small(40, 4)
        },
        None,
    )
    .unwrap();
    assert_ne!(other.episodes, two.episodes);
}

#[test]
fn progress_bar_counts_every_episode() {
    let pb = indicatif::ProgressBar::hidden();
    let ds = generate_dataset(&small(25, 5), Some(&pb)).unwrap();
    assert_eq!(ds.episodes.len(), 25);
    assert_eq!(pb.position(), 25);
}

#[test]
fn round_trip_and_corrupt_files() {
    let ds = generate_dataset(&small(20, 11), None).unwrap();
    let path = temp_path("round_trip.sgds");
    write_dataset(&ds, &path).unwrap();
    let back = read_dataset(&path).unwrap();
    assert_eq!(back, ds);
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(bytes, encode_dataset(&ds).unwrap());
    assert_eq!(bytes[..8], MAGIC);
    assert_eq!(bytes[8..12], FORMAT_VERSION.to_le_bytes());

    // Truncated: cut in the body, and inside the header.
    for cut in [bytes.len() - 1, bytes.len() / 2, 20, 10, 4] {
        let p = temp_path("truncated.sgds");
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let e = read_dataset(&p).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, DatasetError::Truncated { .. }), "cut {cut}: {msg}");
        assert!(msg.contains("truncated"), "{msg}");
        assert!(msg.contains("truncated.sgds"), "{msg}");
    }

    // Another format version.
    let other = FORMAT_VERSION + 1;
    let mut v = bytes.clone();
    v[8..12].copy_from_slice(&other.to_le_bytes());
    let e = decode_dataset(&v, Path::new("x.sgds")).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!("x.sgds: format version {other}, this build reads version {FORMAT_VERSION}")
    );

    // Bad magic.
    let mut m = bytes.clone();
    m[0] = b'X';
    let e = decode_dataset(&m, Path::new("x.sgds")).unwrap_err();
    assert_eq!(e.to_string(), "x.sgds: not a ShowGuard dataset (bad magic)");
    let e = decode_dataset(b"hello, world", Path::new("x.sgds")).unwrap_err();
    assert!(matches!(e, DatasetError::BadMagic { .. }), "{e}");

    // Trailing bytes.
    let mut t = bytes.clone();
    t.push(0);
    let e = decode_dataset(&t, Path::new("x.sgds")).unwrap_err();
    assert!(e.to_string().contains("trailing"), "{e}");

    // Missing file.
    let e = read_dataset(&temp_path("missing.sgds")).unwrap_err();
    assert!(
        matches!(e, DatasetError::Io { .. }) && e.to_string().contains("missing.sgds"),
        "{e}"
    );
}

#[test]
fn windows_end_at_detection_or_later_in_the_failure() {
    // At detection only: 0.2–0.5 s after the onset.
    let det = generate_dataset(
        &DatasetParams {
            late_share: 0.0,
            ..small(100, 7)
        },
        None,
    )
    .unwrap();
    for ep in &det.episodes {
        let delay = ep.detection_step - ep.onset_step;
        assert!((2..=5).contains(&delay), "episode {}: {delay} steps", ep.id);
    }
    // The default mix: about half the windows end later, none after `late_max_s`.
    let ds = ds300();
    let last = (ds.params.late_max_s / 0.1).round() as u32;
    let mut late = 0;
    for ep in &ds.episodes {
        let delay = ep.detection_step - ep.onset_step;
        assert!((2..=last).contains(&delay), "episode {}: {delay} steps", ep.id);
        late += usize::from(delay > 5);
    }
    let share = late as f64 / ds.episodes.len() as f64;
    assert!((0.2..=0.6).contains(&share), "late share {share}");
}

#[test]
fn window_ends_at_detection_and_future_follows() {
    let ds = ds300();
    let w = ds.params.window_steps;
    for ep in &ds.episodes {
        assert!((ep.dt - 0.1).abs() < 1e-6);
        // A late window may end close to the ground (a LAND about to touch down).
        let late = ep.detection_step - ep.onset_step > 5;
        assert_eq!(ep.window.len(), w);
        assert!(!ep.future.is_empty(), "episode {}", ep.id);
        assert!(ep.future.len() <= ds.params.max_future_steps as usize);
        assert!(ep.neighbours.len() <= ds.params.max_neighbours);
        for n in &ep.neighbours {
            assert_eq!(n.poses.len(), w);
            assert_ne!(n.drone, ep.drone);
        }
        // Nearest first: compare the last reported poses (noise is small against 10 m).
        let last = ep.window[w - 1].p;
        let d = |p: [f32; 3]| {
            ((p[0] - last[0]).powi(2) + (p[1] - last[1]).powi(2) + (p[2] - last[2]).powi(2)).sqrt()
        };
        for n in &ep.neighbours {
            assert!(d(n.poses[w - 1].p) < ds.params.neighbour_radius as f32 + 2.0);
        }
        // Continuity: the first future position is one step after the last reported pose.
        let f0 = ep.future[0];
        assert!(
            d(f0) < 3.0,
            "episode {}: jump of {} m into the future",
            ep.id,
            d(f0)
        );
        match ep.ending {
            EndingKind::Ground => assert_eq!(ep.future.last().unwrap()[2], 0.0),
            EndingKind::Timeout => assert_eq!(ep.future.len(), ds.params.max_future_steps as usize),
            EndingKind::LeftStage => {}
        }
        // Only the last future point may touch the ground.
        for p in &ep.future[..ep.future.len() - 1] {
            assert!(p[2] > 0.0, "episode {}", ep.id);
        }
        // The onset is inside the performance: the drone is airborne at detection.
        let floor = if late { 0.0 } else { 5.0 };
        assert!(last[2] > floor, "episode {}: detected at {} m", ep.id, last[2]);
    }
}

#[test]
fn every_class_appears_and_statistics_are_plausible() {
    let ds = ds300();
    let info = dataset_info(ds);
    for c in FailureClass::ALL {
        assert!(info.class(c).episodes > 0, "no {} episode", c.name());
    }
    assert!(info.land_gps.episodes > 0 && info.land_no_gps.episodes > 0);
    // A drop falls at ~12 m/s, a LAND descends at 1.5 m/s.
    assert!(
        info.drop.mean_future_s < info.land.mean_future_s,
        "drop {} s vs land {} s",
        info.drop.mean_future_s,
        info.land.mean_future_s
    );
    // RTL flies home; LAND with GPS comes down where it was.
    assert!(
        info.rtl.mean_horizontal_travel_m > info.land_gps.mean_horizontal_travel_m,
        "rtl {} m vs land_gps {} m",
        info.rtl.mean_horizontal_travel_m,
        info.land_gps.mean_horizontal_travel_m
    );
    // Without GPS a LAND drifts with the wind.
    assert!(info.land_no_gps.mean_horizontal_travel_m > info.land_gps.mean_horizontal_travel_m);
    // Drops and LANDs end on the ground or off the stage, well below the cap.
    assert!(info.drop.endings.ground > 0 && info.drop.endings.timeout == 0);
    assert!(info.drop.mean_fall_height_m > 15.0);
    assert!(info.drop.max_future_s < 20.0, "{}", info.drop.max_future_s);
    assert!(info.all.mean_neighbours > 0.0);
    assert!(info.all.min_future_s > 0.0 && info.all.min_future_s <= info.all.mean_future_s);
    assert!(info.all.mean_future_s <= info.all.max_future_s);
}

#[test]
fn the_wind_reading_is_the_wind_a_gpsless_land_drifts_with() {
    let ds = ds300();
    let (mut with, mut n) = (0, 0);
    for ep in ds
        .episodes
        .iter()
        .filter(|e| e.label.class == FailureClass::Land && !e.label.gps)
    {
        let w = ep.wind;
        let speed = (w[0] * w[0] + w[1] * w[1]).sqrt();
        assert!(
            speed.is_finite() && speed < 8.0 + 4.0 * 0.5 * 2f32.sqrt(),
            "{w:?}"
        );
        let (Some(a), Some(b)) = (ep.window.last(), ep.future.last()) else {
            continue;
        };
        let drift = [b[0] - a.p[0], b[1] - a.p[1]];
        if speed < 3.0 || (drift[0] * drift[0] + drift[1] * drift[1]).sqrt() < 2.0 {
            continue;
        }
        n += 1;
        if drift[0] * w[0] + drift[1] * w[1] > 0.0 {
            with += 1;
        }
    }
    assert!(n >= 10, "{n} windy GPS-less LANDs");
    assert!(with * 10 >= n * 9, "{with} of {n} drift with the reading");
}

#[test]
fn info_counts_add_up() {
    let ds = ds300();
    let info = dataset_info(ds);
    let n = ds.episodes.len();
    assert_eq!(info.episodes, n);
    assert_eq!(info.all.episodes, n);
    assert_eq!(info.drop.episodes + info.land.episodes + info.rtl.episodes, n);
    assert_eq!(
        info.land_gps.episodes + info.land_no_gps.episodes,
        info.land.episodes
    );
    for g in [
        &info.all,
        &info.drop,
        &info.land,
        &info.rtl,
        &info.land_gps,
        &info.land_no_gps,
    ] {
        assert_eq!(g.endings.total(), g.episodes);
    }
    for e in EndingKind::ALL {
        let sum: usize = FailureClass::ALL
            .iter()
            .map(|&c| info.class(c).endings.get(e))
            .sum();
        assert_eq!(sum, info.all.endings.get(e), "{}", e.name());
    }
    let table = info.table();
    for key in ["all", "drop", "land", "rtl", "no gps"] {
        assert!(table.contains(key), "{table}");
    }
    assert!(table.contains(&format!("{n} episodes")), "{table}");
}

#[test]
fn bad_params_are_rejected() {
    let cases = [
        DatasetParams {
            threads: 0,
            ..small(1, 1)
        },
        DatasetParams {
            shows: 0,
            ..small(1, 1)
        },
        DatasetParams {
            window_steps: 0,
            ..small(1, 1)
        },
        DatasetParams {
            neighbour_radius: f64::NAN,
            ..small(1, 1)
        },
        DatasetParams {
            late_share: 1.5,
            ..small(1, 1)
        },
        DatasetParams {
            late_max_s: f64::INFINITY,
            ..small(1, 1)
        },
        DatasetParams {
            modes: showguard_sim::scenario::ModeWeights {
                drop: 0.0,
                land: 0.0,
                land_no_gps: 0.0,
                rtl: 0.0,
            },
            ..small(1, 1)
        },
    ];
    for p in cases {
        let e = generate_dataset(&p, None).unwrap_err();
        assert!(matches!(e, DatasetError::Params(_)), "{e}");
    }
}

#[test]
fn modes_follow_the_weights() {
    let p = DatasetParams {
        modes: showguard_sim::scenario::ModeWeights {
            drop: 0.0,
            land: 0.0,
            land_no_gps: 1.0,
            rtl: 0.0,
        },
        ..small(30, 2)
    };
    let ds = generate_dataset(&p, None).unwrap();
    assert!(
        ds.episodes
            .iter()
            .all(|e| e.label.class == FailureClass::Land && !e.label.gps)
    );
}

/// Generation speed at full size: 20,000 episodes on 2 threads (run with `--ignored`).
#[test]
#[ignore = "timing run: cargo test --release -p showguard-sim --test dataset -- --ignored --nocapture"]
fn timing_20000_episodes() {
    let p = DatasetParams::default();
    let t0 = std::time::Instant::now();
    let ds = generate_dataset(&p, None).unwrap();
    let gen_s = t0.elapsed().as_secs_f64();
    let path = temp_path("timing.sgds");
    let t1 = std::time::Instant::now();
    write_dataset(&ds, &path).unwrap();
    let write_s = t1.elapsed().as_secs_f64();
    let size = std::fs::metadata(&path).unwrap().len();
    let t2 = std::time::Instant::now();
    let back = read_dataset(&path).unwrap();
    let read_s = t2.elapsed().as_secs_f64();
    assert_eq!(back.episodes.len(), p.episodes);
    println!(
        "{} episodes, {} threads: generate {gen_s:.1} s, write {write_s:.2} s, read {read_s:.2} s, {:.1} MB",
        p.episodes,
        p.threads,
        size as f64 / 1e6
    );
    println!("{}", dataset_info(&ds).table());
    std::fs::remove_file(&path).unwrap();
}
