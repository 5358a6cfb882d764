//! Fuzzes the telemetry stage's datagram intake (`Intake::datagram`, the function the
//! stage runs on every UDP datagram) through the harness of
//! `showguard_telemetry::fuzzing`: one input is a sequence of datagrams on two links, fed
//! to an unsigned and a signed intake. Crashes, hangs and broken counter invariants fail.
//!
//! ```sh
//! RUSTC_BOOTSTRAP=1 cargo fuzz run intake fuzz/corpus/intake -- -workers=1 -jobs=1
//! ```

#![no_main]

use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

static FRESH: OnceLock<Option<[showguard_telemetry::intake::Intake; 2]>> = OnceLock::new();

fuzz_target!(|data: &[u8]| {
    let Some(fresh) = FRESH.get_or_init(showguard_telemetry::fuzzing::intakes) else {
        return;
    };
    let mut intakes = fresh.clone();
    showguard_telemetry::fuzzing::feed(&mut intakes, data);
});
