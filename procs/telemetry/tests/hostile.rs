//! Hostile input through the datagram intake: every kind of bad packet is dropped and
//! counted under its own kind, good packets around them still get through, nothing
//! panics; and the committed fuzz corpus replays cleanly (what CI runs of the fuzzing).

#![allow(clippy::unwrap_used)]

use mavlink::dialects::ardupilotmega::{
    GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavMessage, MavModeFlag, MavState,
    STATUSTEXT_DATA, SYS_STATUS_DATA, WIND_DATA,
};
use showguard_telemetry::fuzzing::{self, KEY};
use showguard_telemetry::geo::{DEFAULT_ORIGIN, Origin};
use showguard_telemetry::intake::{Intake, Kind};
use showguard_telemetry::wire::{Signer, encode};

fn heartbeat(mode: u32, armed: bool) -> MavMessage {
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: mode,
        base_mode: base,
        system_status: MavState::MAV_STATE_ACTIVE,
        ..HEARTBEAT_DATA::default()
    })
}

fn global(t_ms: u32, e: f64, n: f64, u: f64) -> MavMessage {
    let (lat, lon, alt) = Origin::new(DEFAULT_ORIGIN).to_geodetic(&nalgebra::Point3::new(e, n, u));
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: t_ms,
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: (alt * 1e3).round() as i32,
        ..GLOBAL_POSITION_INT_DATA::default()
    })
}

fn local(t_ms: u32, x: f32) -> MavMessage {
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: t_ms,
        x,
        y: 0.0,
        z: -30.0,
        ..LOCAL_POSITION_NED_DATA::default()
    })
}

fn frame(m: &MavMessage, sysid: u8, seq: u8, signer: Option<&mut Signer>) -> Vec<u8> {
    let mut b = Vec::new();
    encode(m, sysid, 1, seq, signer, &mut b);
    b
}

/// Good and bad datagrams: (link, bytes, the kind it must be counted as).
fn script(signed: bool) -> Vec<(usize, Vec<u8>, Kind)> {
    let mut s = Signer::new(KEY, 0);
    let mut sig = |m: &MavMessage, sysid: u8, seq: u8| {
        if signed {
            frame(m, sysid, seq, Some(&mut s))
        } else {
            frame(m, sysid, seq, None)
        }
    };
    let mut v = Vec::new();
    let good = sig(&heartbeat(4, true), 1, 0);
    v.push((0, good.clone(), Kind::Accepted));
    v.push((0, sig(&global(1000, 1.0, 2.0, 30.0), 1, 1), Kind::Accepted));
    // Truncated: cut inside the payload.
    v.push((0, good[..good.len() - 3].to_vec(), Kind::Truncated));
    v.push((0, vec![0x55; 40], Kind::Garbage));
    v.push((0, vec![], Kind::Datagrams));
    v.push((0, vec![0xFE, 9, 0, 0, 1, 1, 0], Kind::Mavlink1));
    let mut flags = good.clone();
    flags[2] |= 0x02;
    v.push((0, flags, Kind::BadFlags));
    let mut crc = sig(&heartbeat(4, true), 1, 2);
    let last = crc.len() - if signed { 14 } else { 1 };
    crc[last] ^= 0xFF;
    v.push((0, crc, Kind::BadCrc));
    // Unknown message id 0xABCDEF (not in the dialect).
    let mut unk = sig(&heartbeat(4, true), 1, 3);
    unk[7..10].copy_from_slice(&[0xEF, 0xCD, 0xAB]);
    v.push((0, unk, Kind::UnknownMsg));
    v.push((0, sig(&heartbeat(4, true), 240, 0), Kind::UnknownSystem));
    v.push((1, sig(&heartbeat(4, true), 1, 0), Kind::Accepted));
    // Drone 0 sends seq 4, then 4 again is a duplicate (unsigned) or a replay (signed).
    let d = sig(&local(1100, 2.0), 1, 4);
    v.push((0, d.clone(), Kind::Accepted));
    v.push((0, d, if signed { Kind::Replay } else { Kind::Duplicate }));
    // An older sequence number: reordered.
    v.push((0, sig(&heartbeat(4, true), 1, 3), Kind::Reordered));
    // Stale fix (older show time than the last LOCAL_POSITION_NED).
    v.push((0, sig(&local(1050, 2.0), 1, 5), Kind::Stale));
    // NaN and absurd positions.
    v.push((0, sig(&local(1200, f32::NAN), 1, 6), Kind::BadPosition));
    v.push((0, sig(&local(1300, 1e7), 1, 7), Kind::BadPosition));
    v.push((0, sig(&global(1400, 0.0, 0.0, 1e6), 1, 8), Kind::BadPosition));
    // Invalid enum value in a HEARTBEAT (system_status 200).
    let hb = sig(&heartbeat(4, true), 1, 9);
    if !signed {
        let mut bad = hb.clone();
        // payload: custom_mode u32, type, autopilot, base_mode, system_status at offset 7.
        bad[10 + 7] = 200;
        let n = bad.len();
        let crc = mavlink::calculate_crc(&bad[1..n - 2], showguard_telemetry::wire::extra_crc(0).unwrap());
        bad[n - 2..].copy_from_slice(&crc.to_le_bytes());
        v.push((0, bad, Kind::BadPayload));
    }
    v.push((0, sig(&heartbeat(4, true), 1, 10), Kind::Accepted));
    v.push((
        0,
        sig(
            &MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                battery_remaining: 50,
                ..SYS_STATUS_DATA::default()
            }),
            1,
            11,
        ),
        Kind::Accepted,
    ));
    v.push((
        0,
        sig(
            &MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                text: "\u{1b}[31mhello\n".into(),
                ..STATUSTEXT_DATA::default()
            }),
            1,
            12,
        ),
        Kind::StatusText,
    ));
    if signed {
        // Unsigned and wrongly signed frames from a known drone.
        v.push((0, frame(&heartbeat(4, true), 1, 13, None), Kind::Unsigned));
        let mut other = Signer::new([1; 32], 0);
        v.push((
            0,
            frame(&heartbeat(4, true), 1, 14, Some(&mut other)),
            Kind::BadSignature,
        ));
    }
    // Two good frames in one datagram.
    let mut two = sig(&heartbeat(4, true), 2, 0);
    two.extend(sig(&global(1000, 5.0, 5.0, 30.0), 2, 1));
    v.push((0, two, Kind::Accepted));
    v
}

fn intakes() -> [Intake; 2] {
    fuzzing::intakes().unwrap()
}

#[test]
fn every_hostile_kind_is_counted_and_good_packets_pass() {
    for (which, signed) in [(0usize, false), (1, true)] {
        let mut it = intakes()[which].clone();
        let mut expect = std::collections::HashMap::<Kind, u64>::new();
        let mut now = 1_000_000_000;
        for (link, bytes, kind) in script(signed) {
            let before = it.counters().get(kind);
            it.datagram(link, &bytes, now);
            now += 1_000_000;
            let got = it.counters().get(kind) - before;
            assert!(got >= 1, "signed={signed}: {kind:?} not counted for {bytes:02x?}");
            *expect.entry(kind).or_default() += got;
        }
        let c = it.counters();
        for (k, n) in &expect {
            if *k != Kind::Accepted && *k != Kind::Datagrams {
                assert_eq!(c.get(*k), *n, "signed={signed}: {k:?}");
            }
        }
        // Accepted: the good frames (two in the last datagram; STATUSTEXT too).
        let good = 9;
        assert_eq!(c.get(Kind::Accepted), good, "signed={signed}: {c:?}");
        assert_eq!(c.get(Kind::Datagrams), script(signed).len() as u64);
        // Drone 0 got its fixes: position from the last good LOCAL_POSITION_NED.
        let p = it.tracks()[0].p.unwrap();
        assert!((p.y - 2.0).abs() < 1e-6 && (p.z - 30.0).abs() < 1e-6, "{p}");
        assert_eq!(it.tracks()[0].battery, Some(50));
        // Link 1, sysid 1 is drone 16 (16 system ids per link in the harness).
        assert!(it.tracks()[16].mode.is_some());
        // The scripted fixes are far from the harness show's plan (deviation); the bad
        // packets (e.g. the absurd positions, the forged frames) trigger nothing else.
        for t in it.tracks() {
            if let Some((r, _)) = t.failed {
                assert_eq!(r, showguard_shared::ipc::reason::DEVIATION);
            }
        }
    }
}

fn wind(from_deg: f32, speed: f32) -> MavMessage {
    MavMessage::WIND(WIND_DATA {
        direction: from_deg,
        speed,
        speed_z: 0.0,
    })
}

#[test]
fn wind_reports_are_averaged_and_absurd_ones_dropped() {
    let mut it = intakes()[0].clone();
    let t0 = 1_000_000_000;
    assert_eq!(it.wind(t0, 10_000_000_000), None);
    // From the west at 3 m/s blows east; from the south at 2 m/s blows north.
    it.datagram(0, &frame(&wind(270.0, 3.0), 1, 0, None), t0);
    it.datagram(0, &frame(&wind(180.0, 2.0), 2, 0, None), t0);
    let bad = it.counters().get(Kind::BadPayload);
    it.datagram(0, &frame(&wind(90.0, 1.0e9), 3, 0, None), t0);
    it.datagram(0, &frame(&wind(f32::NAN, 2.0), 4, 0, None), t0);
    assert_eq!(it.counters().get(Kind::BadPayload), bad + 2);
    let (w, n) = it.wind(t0 + 1, 10_000_000_000).unwrap();
    assert_eq!(n, 2);
    assert!((w.x - 1.5).abs() < 1e-5 && (w.y - 1.0).abs() < 1e-5, "{w}");
    // Reports older than the age limit are not used.
    assert_eq!(it.wind(t0 + 20_000_000_000, 10_000_000_000), None);
}

#[test]
fn gusting_wind_reports_give_the_mean_wind_and_follow_a_shift() {
    let mut it = intakes()[0].clone();
    let t0 = 1_000_000_000u64;
    let age = 10_000_000_000;
    // One drone's estimate from the west, gusting 2 ↔ 4 m/s every 0.5 s for 60 s: the
    // reading stays near the 3 m/s mean, far inside the gusts.
    let mut seq = 1u8;
    let mut at = t0;
    for k in 0..120u64 {
        at = t0 + k * 500_000_000;
        let speed = if (k / 5) % 2 == 0 { 2.0 } else { 4.0 };
        it.datagram(0, &frame(&wind(270.0, speed), 1, seq, None), at);
        seq = seq.wrapping_add(1);
        if k >= 40 {
            let (w, n) = it.wind(at, age).unwrap();
            assert_eq!(n, 1);
            assert!((w.x - 3.0).abs() < 0.35 && w.y.abs() < 1e-6, "{k}: {w}");
        }
    }
    // The wind picks up to a steady 5 m/s: after 30 s the reading is within 0.25 m/s.
    for k in 1..=60u64 {
        it.datagram(0, &frame(&wind(270.0, 5.0), 1, seq, None), at + k * 500_000_000);
        seq = seq.wrapping_add(1);
    }
    let (w, _) = it.wind(at + 60 * 500_000_000, age).unwrap();
    assert!((w.x - 5.0).abs() < 0.25, "{w}");
}

#[test]
fn a_flood_of_garbage_neither_panics_nor_stalls() {
    let mut it = intakes()[0].clone();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let t0 = std::time::Instant::now();
    let mut buf = vec![0u8; 300];
    for i in 0..100_000u64 {
        for b in buf.iter_mut() {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            *b = x as u8;
        }
        // Half of them look like MAVLink 2 frames.
        if i % 2 == 0 {
            buf[0] = 0xFD;
            buf[2] &= 1;
        }
        let len = (x as usize) % buf.len();
        it.datagram((i % 2) as usize, &buf[..len], 1_000_000_000 + i * 1000);
    }
    assert_eq!(it.counters().get(Kind::Datagrams), 100_000);
    assert!(t0.elapsed().as_secs_f64() < 20.0, "{:?}", t0.elapsed());
}

#[test]
fn fuzz_corpus_replays_cleanly() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/intake");
    let mut n = 0;
    let fresh = intakes();
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        let data = std::fs::read(&path).unwrap();
        let mut it = fresh.clone();
        fuzzing::feed(&mut it, &data);
        n += 1;
    }
    assert!(n >= 10, "only {n} corpus files in {}", dir.display());
}

/// Writes the seed corpus (run by hand: `cargo test -p showguard-telemetry --test hostile
/// -- --ignored`); the fuzzer grows and `cargo fuzz cmin` minimises it.
#[test]
#[ignore]
fn write_seed_corpus() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/intake");
    std::fs::create_dir_all(&dir).unwrap();
    for signed in [false, true] {
        for (i, (link, bytes, kind)) in script(signed).iter().enumerate() {
            let input = fuzzing::encode_input(&[(*link, bytes)]);
            std::fs::write(dir.join(format!("seed-{signed}-{i:02}-{}", kind.name())), input).unwrap();
        }
        let all = script(signed);
        let items: Vec<(usize, &[u8])> = all.iter().map(|(l, b, _)| (*l, b.as_slice())).collect();
        std::fs::write(
            dir.join(format!("seed-{signed}-script")),
            fuzzing::encode_input(&items),
        )
        .unwrap();
    }
}
