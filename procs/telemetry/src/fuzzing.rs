//! The harness shared by the `cargo fuzz` target (`fuzz/fuzz_targets/intake.rs`) and the
//! corpus replay test: the same [`Intake::datagram`] the stage runs, on a small fixed show.
//!
//! An input is a sequence of datagrams, each `[len_lo, len_hi, bytes…]`: bit 15 of the
//! little-endian length picks link 1 instead of 0, the other bits give the length (cut at
//! the end of the input). Every datagram goes to two intakes, one without and one with
//! signing (key [`KEY`]), 10 ms apart, with the periodic tick in between. Drones 0–15 are
//! system ids 1–16 on link 0, the other drones system ids 1–5 on link 1.

use crate::geo::{DEFAULT_ORIGIN, Origin};
use crate::intake::{Intake, Kind};
use showguard_shared::config::TelemetryConfig;
use showguard_shared::showgen::{GenerateParams, generate};
use std::sync::Arc;

/// The signing key of the signed intake.
pub const KEY: [u8; 32] = [0x5a; 32];

/// Visible drones of the harness show (plus spares).
pub const DRONES: usize = 20;

/// The two fresh intakes (unsigned, signed) over two links; `None` if the show cannot be
/// generated (it always can with these parameters).
pub fn intakes() -> Option<[Intake; 2]> {
    let show = Arc::new(
        generate(&GenerateParams {
            drones: DRONES,
            seed: 1,
            ..GenerateParams::default()
        })
        .ok()?,
    );
    let mut cfg = TelemetryConfig {
        listen: vec!["udp:127.0.0.1:1".into(), "udp:127.0.0.1:2".into()],
        sysids_per_link: 16,
        ..TelemetryConfig::default()
    };
    let n = show.drones().len();
    let plain = Intake::new(&cfg, Origin::new(DEFAULT_ORIGIN), n, 2, Some(show.clone()));
    cfg.signing_key = Some(KEY.iter().map(|b| format!("{b:02x}")).collect());
    let signed = Intake::new(&cfg, Origin::new(DEFAULT_ORIGIN), n, 2, Some(show));
    Some([plain, signed])
}

/// Splits an input into `(link, datagram)` pairs.
pub fn datagrams(mut data: &[u8]) -> Vec<(usize, &[u8])> {
    let mut out = Vec::new();
    while data.len() >= 2 {
        let w = u16::from_le_bytes([data[0], data[1]]);
        let link = usize::from(w >> 15);
        let len = usize::from(w & 0x7fff).min(data.len() - 2);
        out.push((link, &data[2..2 + len]));
        data = &data[2 + len..];
    }
    out
}

/// Encodes `(link, datagram)` pairs as an input (the inverse of [`datagrams`]).
pub fn encode_input(items: &[(usize, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    for (link, d) in items {
        let len = d.len().min(0x7fff);
        let w = (len as u16) | if *link == 1 { 0x8000 } else { 0 };
        out.extend_from_slice(&w.to_le_bytes());
        out.extend_from_slice(&d[..len]);
    }
    out
}

/// Feeds an input to both intakes and checks the counters' invariants; returns the
/// intakes for further checks.
pub fn feed(intakes: &mut [Intake; 2], data: &[u8]) {
    let mut now = 1_000_000_000u64;
    for (link, d) in datagrams(data) {
        for it in intakes.iter_mut() {
            it.datagram(link, d, now);
            it.tick(now);
            let _ = it.take_newly();
        }
        now += 10_000_000;
    }
    for it in intakes.iter() {
        let c = it.counters();
        let rejected: u64 = Kind::ALL
            .iter()
            .filter(|k| {
                k.is_rejection()
                    && !matches!(
                        k,
                        Kind::Garbage | Kind::Mavlink1 | Kind::Truncated | Kind::BadFlags
                    )
            })
            .map(|&k| c.get(k))
            .sum();
        // Every frame split off is accepted or rejected exactly once.
        assert_eq!(c.get(Kind::Frames), c.get(Kind::Accepted) + rejected, "{c:?}");
        assert!(c.get(Kind::Datagrams) as usize <= data.len());
    }
}
