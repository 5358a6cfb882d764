//! The MAVLink path end to end: `showguard sim fleet` (the emulator) sends a failing fleet
//! to the telemetry stage under the supervisor; every failed drone reaches an incident with
//! the reason its failure mode shows on the wire (motor stop → `disarm`, LAND/RTL →
//! `mode`), and hostile datagrams sent alongside are counted per kind in `showguard status`.

#![allow(clippy::unwrap_used)]

use showguard_shared::ipc::{Bus, IncidentHeader, WindowSample, reason, topic};
use showguard_tests::workspace_bin;
use std::collections::HashMap;
use std::process::Command;
use std::time::Duration;

fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

struct Down(Vec<String>);

impl Drop for Down {
    fn drop(&mut self) {
        let _ = Command::new(workspace_bin("showguard"))
            .args(&self.0)
            .arg("down")
            .output();
    }
}

#[test]
fn emulated_failures_reach_incidents_and_status_counts_hostile_input() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let ns = format!("sg-mavlink-{}", std::process::id());
    let cfg = dir.path().join("cfg.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nsource = \"mavlink\"\ndrones = 60\n[telemetry]\nlisten = [\"udp:127.0.0.1:{port}\"]\n\
             [telemetry.detect]\nsilence_s = 5.0\n[[supervisor.stage]]\nname = \"telemetry\"\n"
        ),
    )
    .unwrap();
    let rt = dir.path().join("rt");
    let base: Vec<String> = vec![
        "--runtime-dir".into(),
        rt.to_str().unwrap().into(),
        "--config".into(),
        cfg.to_str().unwrap().into(),
    ];
    let sg = |args: &[&str]| {
        Command::new(workspace_bin("showguard"))
            .args(&base)
            .args(args)
            .env("SHOWGUARD_NAMESPACE", &ns)
            .env_remove("SHOWGUARD_CONFIG")
            .env_remove("SHOWGUARD_RUNTIME_DIR")
            .output()
            .unwrap()
    };
    let bus = Bus::with_namespace("mavlink-observer", &ns).unwrap();
    let incidents = bus
        .subscriber::<IncidentHeader, WindowSample>(topic::INCIDENT)
        .unwrap();
    let up = sg(&["up"]);
    let _down = Down(base.clone());
    assert!(up.status.success(), "up: {}", String::from_utf8_lossy(&up.stderr));
    // Hostile datagrams: 5 garbage, 3 truncated, 2 with a bad CRC (a HEARTBEAT-sized frame).
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = ("127.0.0.1", port);
    for _ in 0..5 {
        s.send_to(b"not mavlink at all", to).unwrap();
    }
    for _ in 0..3 {
        s.send_to(&[0xFD, 9, 0, 0, 0, 1, 1, 0], to).unwrap();
    }
    let mut bad = vec![0xFD, 9, 0, 0, 0, 1, 1, 0, 0, 0];
    bad.extend([4, 0, 0, 0, 2, 3, 0x81, 4, 3, 0xAA, 0xBB]);
    for _ in 0..2 {
        s.send_to(&bad, to).unwrap();
    }
    let fleet = Command::new(workspace_bin("showguard"))
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "sim",
            "fleet",
            "--fallen",
            "6",
            "--seed",
            "3",
        ])
        .args(["--duration", "7", "--lead-in", "2", "--format", "json"])
        .output()
        .unwrap();
    assert!(
        fleet.status.success(),
        "sim fleet: {}",
        String::from_utf8_lossy(&fleet.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&fleet.stdout).unwrap();
    // Within the silence timeout: once the emulator stops, every drone falls silent.
    std::thread::sleep(Duration::from_millis(1000));
    let mut first: HashMap<u32, u8> = HashMap::new();
    for (h, _) in incidents.take_all().unwrap() {
        for k in 0..h.n_fallen as usize {
            first.entry(h.fallen[k]).or_insert(h.reasons[k]);
        }
    }
    let onsets = report["onsets"].as_array().unwrap();
    assert!(onsets.len() >= 6, "{report}");
    for o in onsets {
        let d = o["drone"].as_u64().unwrap() as u32;
        let want = match o["mode"].as_str().unwrap() {
            "drop" => reason::DISARM,
            _ => reason::MODE,
        };
        assert_eq!(first.get(&d), Some(&want), "drone {d} ({o}): reasons {first:?}");
    }
    assert_eq!(first.len(), onsets.len(), "no false detections: {first:?}");
    // The stage's counters in `showguard status` (after a heartbeat).
    let st = sg(&["status", "--format", "json"]);
    let v: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    let tel = v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "telemetry")
        .unwrap()
        .clone();
    let c = &tel["counters"];
    assert_eq!(c["garbage"], 5, "{tel}");
    assert_eq!(c["truncated"], 3, "{tel}");
    assert_eq!(c["bad_crc"], 2, "{tel}");
    assert_eq!(c["queue_full"], 0, "{tel}");
    let sent = report["sent"].as_u64().unwrap();
    assert_eq!(c["rx_datagrams"].as_u64().unwrap(), sent + 10, "{tel}");
    assert_eq!(c["datagrams"], c["rx_datagrams"], "{tel}");
    let table = String::from_utf8_lossy(&sg(&["status"]).stdout).to_string();
    assert!(
        table.contains("telemetry counters:") && table.contains("garbage=5"),
        "{table}"
    );
}
