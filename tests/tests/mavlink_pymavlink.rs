//! An independent MAVLink implementation (pymavlink, `tests/python/mavlink_peer.py`)
//! talks to the real telemetry stage: 50 drones' HEARTBEAT and GLOBAL_POSITION_INT /
//! LOCAL_POSITION_NED streams land in the fleet snapshot within the conversion tolerance,
//! and a scripted switch to LAND yields an incident with reason `mode`.
//!
//! Needs `python3` with `pymavlink` (`.ci/run` installs the pinned version).

#![allow(clippy::unwrap_used)]

use showguard_shared::ipc::{
    Bus, DroneSample, FleetHeader, IncidentHeader, WindowSample, reason, status, topic,
};
use showguard_tests::workspace_bin;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

struct Kill(std::process::Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn pymavlink_peer_positions_and_land_switch() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let ns = format!("sg-pymav-{}", std::process::id());
    let origin = [47.397742, 8.545594, 488.0];
    let cfg = dir.path().join("cfg.toml");
    // The peer hovers on a grid, not on the show: the deviation detector is off.
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nsource = \"mavlink\"\ndrones = 50\n[telemetry]\nlisten = [\"udp:127.0.0.1:{port}\"]\n\
             origin = {{ lat_deg = {}, lon_deg = {}, alt_m = {} }}\n[telemetry.detect]\ndeviation_m = 0.0\n",
            origin[0], origin[1], origin[2]
        ),
    )
    .unwrap();
    let bus = Bus::with_namespace("pymav-observer", &ns).unwrap();
    let fleet = bus.subscriber::<FleetHeader, DroneSample>(topic::FLEET).unwrap();
    let incidents = bus
        .subscriber::<IncidentHeader, WindowSample>(topic::INCIDENT)
        .unwrap();
    let log = std::fs::File::create(dir.path().join("telemetry.log")).unwrap();
    let _stage = Kill(
        Command::new(workspace_bin("showguard"))
            .args(["--config", cfg.to_str().unwrap(), "stage", "telemetry"])
            .env("SHOWGUARD_NAMESPACE", &ns)
            .env("SHOWGUARD_RUNTIME_DIR", dir.path())
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap(),
    );
    // The stage is up once it publishes snapshots.
    let t0 = Instant::now();
    while fleet.take_all().unwrap().is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no fleet snapshot from the stage"
        );
        fleet.wait(Duration::from_millis(100)).unwrap();
    }
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("python/mavlink_peer.py");
    let sent = dir.path().join("sent.json");
    let peer = Command::new("python3")
        .arg(&script)
        .args(["--port", &port.to_string(), "--drones", "50", "--duration", "3.0"])
        .args(["--land-drone", "7", "--land-at", "1.5", "--origin"])
        .args(origin.map(|x| x.to_string()))
        .arg("--out")
        .arg(&sent)
        .output()
        .unwrap();
    assert!(
        peer.status.success(),
        "the pymavlink peer failed (is pymavlink installed? .ci/run installs it): {}",
        String::from_utf8_lossy(&peer.stderr)
    );
    std::thread::sleep(Duration::from_millis(300));
    let snap = fleet.take_all().unwrap();
    let (_h, items) = snap.last().expect("fleet snapshots while the peer ran");
    let want: serde_json::Value = serde_json::from_slice(&std::fs::read(&sent).unwrap()).unwrap();
    let want = want["drones"].as_array().unwrap();
    assert_eq!(want.len(), 50);
    let mut worst: f64 = 0.0;
    for (i, w) in want.iter().enumerate() {
        let w: Vec<f64> = w
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let p = items[i].p;
        let err = ((f64::from(p[0]) - w[0]).powi(2)
            + (f64::from(p[1]) - w[1]).powi(2)
            + (f64::from(p[2]) - w[2]).powi(2))
        .sqrt();
        worst = worst.max(err);
        // 1e-7° of latitude is 1.1 cm, altitudes are in mm; f32 on top.
        assert!(err < 0.02, "drone {i}: reported {p:?}, sent {w:?} ({err:.4} m)");
        let expect = if i == 7 { status::FAILED } else { status::ACTIVE };
        assert_eq!(items[i].status, expect, "drone {i}");
    }
    eprintln!("worst position error {worst:.4} m");
    let mut found = None;
    for (h, _) in incidents.take_all().unwrap() {
        for k in 0..h.n_fallen as usize {
            assert_eq!(h.fallen[k], 7, "only drone 7 failed");
            found = Some(h.reasons[k]);
        }
    }
    assert_eq!(
        found,
        Some(reason::MODE),
        "an incident for drone 7 with reason mode"
    );
}
