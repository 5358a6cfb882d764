//! The predictor stage process with the learned model answers an incident with rollouts.

#![allow(clippy::unwrap_used)]

use showguard_shared::ipc::{
    Bus, IncidentHeader, RolloutHeader, RolloutPoint, WindowSample, monotonic_ns, topic,
};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn learned_stage_publishes_rollouts_for_an_incident() {
    let dir = tempfile::tempdir().unwrap();
    let ns = format!("sg-pred-{}", std::process::id());
    let cfg = dir.path().join("cfg.toml");
    std::fs::write(
        &cfg,
        "[pipeline]\npredictor = \"learned\"\nrollouts = 16\nhorizon_s = 6.0\n",
    )
    .unwrap();
    let bus = Bus::with_namespace("pred-test", &ns).unwrap();
    let rollouts = bus
        .subscriber::<RolloutHeader, RolloutPoint>(topic::ROLLOUTS)
        .unwrap();
    let incidents = bus
        .publisher::<IncidentHeader, WindowSample>(topic::INCIDENT, 4096)
        .unwrap();
    let log = std::fs::File::create(dir.path().join("predictor.log")).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_showguard"))
        .args(["--config", cfg.to_str().unwrap(), "-v", "stage", "predictor"])
        .env("SHOWGUARD_NAMESPACE", &ns)
        .env("SHOWGUARD_RUNTIME_DIR", dir.path())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    // Two fallen drones, 20 poses each, and a neighbour of the first.
    let mut items = Vec::new();
    for (owner, z0, vz) in [(7u32, 40.0f32, -4.0f32), (9, 50.0, -0.5)] {
        for s in 0..20u32 {
            let t = s as f32 * 0.1;
            items.push(WindowSample {
                owner,
                drone: owner,
                step: 100 + s,
                p: [owner as f32, 0.0, z0 + vz * t],
                v: [0.0, 0.0, vz],
                ..WindowSample::default()
            });
            if owner == 7 {
                items.push(WindowSample {
                    owner,
                    drone: 3,
                    step: 100 + s,
                    p: [owner as f32 + 2.0, 0.0, z0],
                    v: [0.0, 0.0, 0.0],
                    ..WindowSample::default()
                });
            }
        }
    }
    let mut h = IncidentHeader {
        incident_id: 1,
        seq: 1,
        t0_step: 119,
        n_fallen: 2,
        window: 20,
        ..IncidentHeader::default()
    };
    h.fallen[0] = 7;
    h.fallen[1] = 9;
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut got = None;
    while Instant::now() < deadline && got.is_none() {
        h.stamp_ns = monotonic_ns();
        incidents.send(&h, &items).unwrap();
        for _ in 0..25 {
            if let Some(r) = rollouts
                .take_all()
                .unwrap()
                .into_iter()
                .find(|(r, _)| r.incident_id == 1)
            {
                got = Some(r);
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    let log = std::fs::read_to_string(dir.path().join("predictor.log")).unwrap_or_default();
    let (r, points) = got.unwrap_or_else(|| panic!("no rollouts within 20 s: {log}"));
    assert!(log.contains("learned predictor loaded"), "{log}");
    assert_eq!((r.n_fallen, r.n_rollouts, r.n_steps), (2, 16, 61));
    assert_eq!(&r.fallen[..2], &[7, 9]);
    assert_eq!(points.len(), 2 * 16 * 61);
    assert!(
        points
            .iter()
            .all(|q| q.p.iter().all(|c| c.is_finite()) && q.p[2] >= 0.0)
    );
    // Rollout 0 of drone 7 starts at its last reported position.
    assert!(
        (points[0].p[2] - (40.0 - 4.0 * 1.9)).abs() < 1e-3,
        "{:?}",
        points[0]
    );
}
