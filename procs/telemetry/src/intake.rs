//! The datagram intake: one UDP datagram in, counters and drone tracks updated, failures
//! detected. [`Intake::datagram`] is the one function the stage, the fuzz target and the
//! hostile-input tests feed; it never panics and does bounded work per byte.
//!
//! Per frame, in order (the first failing check counts the frame under its kind and drops
//! it): framing (`garbage`, `mavlink1`, `truncated`, `bad_flags`), message id in the
//! `ardupilotmega` dialect (`unknown_msg`), CRC (`bad_crc`), source mapped to a show drone
//! (`unknown_system`), signature when a key is configured (`unsigned`, `bad_signature`,
//! `replay`), sequence (`duplicate`, `reordered`), payload decoding (`bad_payload`), then per
//! message: positions must be finite, within `max_range_m` and `max_speed`
//! (`bad_position`) and newer than the last fix of that message (`stale`). Accepted
//! frames count as `accepted`; valid messages ShowGuard does not use as `ignored`.
//! The signature comes before the sequence check, so forged packets cannot disturb a
//! source's sequence state.

use crate::detect::{self, Track};
use crate::geo::Origin;
use crate::mapping::{Address, Mapping};
use crate::wire::{self, FrameError};
use mavlink::MavlinkVersion;
use mavlink::Message;
use mavlink::dialects::ardupilotmega::MavMessage;
use nalgebra::{Point3, Vector2, Vector3};
use showguard_shared::config::{DetectConfig, MAX_WIND_SPEED, TelemetryConfig};
use showguard_shared::show::Show;
use std::collections::HashMap;
use std::sync::Arc;

macro_rules! kinds {
    ($($(#[$doc:meta])* $v:ident = $name:literal,)*) => {
        /// What happened to a datagram or frame: the counters of `showguard status`.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Kind { $($(#[$doc])* $v,)* }
        impl Kind {
            /// Every kind, in counter order.
            pub const ALL: &'static [Kind] = &[$(Kind::$v,)*];
            /// The counter's name.
            pub fn name(self) -> &'static str {
                match self { $(Kind::$v => $name,)* }
            }
        }
    };
}

kinds! {
    /// Datagrams fed to the intake.
    Datagrams = "datagrams",
    /// Frames split off datagrams.
    Frames = "frames",
    /// Frames accepted.
    Accepted = "accepted",
    /// Valid messages ShowGuard does not use.
    Ignored = "ignored",
    /// Bytes that are not a MAVLink frame.
    Garbage = "garbage",
    /// MAVLink 1 frames (only MAVLink 2 is accepted).
    Mavlink1 = "mavlink1",
    /// Shorter than announced.
    Truncated = "truncated",
    /// Unknown incompatibility flags.
    BadFlags = "bad_flags",
    /// Message id not in the dialect.
    UnknownMsg = "unknown_msg",
    /// CRC mismatch.
    BadCrc = "bad_crc",
    /// (link, sysid, compid) not mapped to a show drone.
    UnknownSystem = "unknown_system",
    /// Unsigned while signing is required.
    Unsigned = "unsigned",
    /// Signature mismatch.
    BadSignature = "bad_signature",
    /// Signature timestamp not newer than the stream's last one.
    Replay = "replay",
    /// A frame seen before (same sequence and CRC).
    Duplicate = "duplicate",
    /// A sequence number behind the source's newest.
    Reordered = "reordered",
    /// Payload does not decode (e.g. an invalid enum value).
    BadPayload = "bad_payload",
    /// NaN, out-of-range or absurdly fast position.
    BadPosition = "bad_position",
    /// A fix not newer than the last one of its message.
    Stale = "stale",
    /// Frames missing in a source's sequence (estimated loss on the way).
    SeqGap = "seq_gap",
    /// A drone's show clock went back (new show or reboot).
    ClockReset = "clock_reset",
    /// STATUSTEXT messages (logged).
    StatusText = "statustext",
}

impl Kind {
    /// Whether the kind is a rejected, hostile or broken input (logged as a warning).
    pub fn is_rejection(self) -> bool {
        !matches!(
            self,
            Kind::Datagrams
                | Kind::Frames
                | Kind::Accepted
                | Kind::Ignored
                | Kind::SeqGap
                | Kind::ClockReset
                | Kind::StatusText
        )
    }
}

/// Counters per [`Kind`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Counters(HashMap<Kind, u64>);

impl Counters {
    /// The count of `k`.
    pub fn get(&self, k: Kind) -> u64 {
        self.0.get(&k).copied().unwrap_or(0)
    }

    fn add(&mut self, k: Kind, n: u64) {
        *self.0.entry(k).or_insert(0) += n;
    }

    /// `(name, count)` of every kind, in [`Kind::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, u64)> + '_ {
        Kind::ALL.iter().map(|&k| (k.name(), self.get(k)))
    }
}

/// Sequence state of one source.
#[derive(Debug, Clone, Default)]
struct Source {
    last_seq: Option<u8>,
    recent: [Option<(u8, u16)>; 8],
    behind: u8,
}

/// Seconds between two warnings of the same kind.
const LOG_EVERY_NS: u64 = 10_000_000_000;

/// Time constant of the smoothing of each drone's WIND reports, s. An estimate follows
/// the gusts (the fleet's mean of them swung 2.0–4.5 m/s within seconds in the demo), but
/// what the stages want is the mean wind: the predictor was trained on the simulator's
/// reading of the mean wind, and the lag model adds a gust of its own
/// ([`showguard_shared::tracking`]). Over 10 s a 5 s gust cycle of ±1 m/s leaves about
/// ±0.1 m/s.
pub const WIND_MEAN_S: f64 = 10.0;

/// The smoothed wind of a drone after a report `report` at `now_ns`: the report itself
/// when there was none before, else the mean moved towards it by `1 − e^(−Δt/τ)` with
/// `τ` = [`WIND_MEAN_S`] (a report after a long silence counts almost fully).
fn mean_wind(before: Option<(Vector2<f64>, u64)>, report: Vector2<f64>, now_ns: u64) -> Vector2<f64> {
    match before {
        None => report,
        Some((mean, at)) => {
            let dt = now_ns.saturating_sub(at) as f64 / 1e9;
            mean + (report - mean) * (1.0 - (-dt / WIND_MEAN_S).exp())
        }
    }
}

/// A signing stream new to the intake must not be older than this (10 µs units: 60 s),
/// as in the MAVLink signing specification.
const NEW_STREAM_SLACK: u64 = 6_000_000;
/// Signing streams tracked at most (a bound on the memory forged packets can take).
const MAX_STREAMS: usize = 1 << 16;
/// A fix this much older than the last one means the drone's clock was reset, ms.
const CLOCK_RESET_MS: u32 = 5_000;

/// The intake state.
#[derive(Clone)]
pub struct Intake {
    detect: DetectConfig,
    mapping: Mapping,
    origin: Origin,
    key: Option<[u8; 32]>,
    show: Option<Arc<Show>>,
    tracks: Vec<Track>,
    sources: HashMap<Address, Source>,
    streams: HashMap<(usize, u8, u8, u8), u64>,
    newest_stamp: u64,
    counters: Counters,
    newly: Vec<u32>,
    clock_offset_ns: Option<i128>,
    last_log_ns: HashMap<Kind, (u64, u64)>,
}

/// The position in `show`'s plan of `drone` at `t` seconds, `None` outside the show.
pub fn plan_position(show: &Show, drone: usize, t: f64) -> Option<Point3<f64>> {
    let d = show.drones().get(drone)?;
    let pts = d.trajectory.points();
    let x = t / show.dt();
    if !(x >= 0.0 && x <= (pts.len().saturating_sub(1)) as f64) {
        return None;
    }
    let i = x.floor() as usize;
    let f = x - i as f64;
    let a = pts.get(i)?;
    let b = pts.get(i + 1).unwrap_or(a);
    Some(a + (b - a) * f)
}

impl Intake {
    /// An intake for `n_drones` show drones over `links` links; `show` (the plan) enables
    /// the deviation detector.
    pub fn new(
        cfg: &TelemetryConfig,
        origin: Origin,
        n_drones: usize,
        links: usize,
        show: Option<Arc<Show>>,
    ) -> Self {
        Self {
            detect: cfg.detect.clone(),
            mapping: Mapping::new(cfg, n_drones, links),
            origin,
            key: cfg.signing_key_bytes().ok().flatten(),
            show,
            tracks: vec![Track::default(); n_drones],
            sources: HashMap::new(),
            streams: HashMap::new(),
            newest_stamp: 0,
            counters: Counters::default(),
            newly: Vec::new(),
            clock_offset_ns: None,
            last_log_ns: HashMap::new(),
        }
    }

    /// The drone tracks, by drone index.
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// Marks drones as flying a ShowGuard plan (exempt from the deviation detector).
    pub fn set_planned(&mut self, drone: usize) {
        if let Some(t) = self.tracks.get_mut(drone) {
            t.planned = true;
        }
    }

    /// The counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The mapping.
    pub fn mapping(&self) -> &Mapping {
        &self.mapping
    }

    /// The wind the fleet reports (WIND messages): the mean of the smoothed estimates
    /// ([`WIND_MEAN_S`]) of the drones not failed that reported within `max_age_ns` of
    /// `now_ns`, with their number; `None` when none did.
    pub fn wind(&self, now_ns: u64, max_age_ns: u64) -> Option<(Vector2<f64>, usize)> {
        let (sum, n) = self
            .tracks
            .iter()
            .filter(|t| t.failed.is_none())
            .filter_map(|t| t.wind)
            .filter(|(_, at)| now_ns.saturating_sub(*at) <= max_age_ns)
            .fold((Vector2::zeros(), 0usize), |(s, n), (w, _)| (s + w, n + 1));
        (n > 0).then(|| (sum / n as f64, n))
    }

    /// Drones detected as failed since the last call, in detection order.
    pub fn take_newly(&mut self) -> Vec<u32> {
        std::mem::take(&mut self.newly)
    }

    /// The show time at monotonic `now_ns` from the drones' show clocks (the fastest
    /// delivered fix: the smallest receive − show time offset; a jump of more than 2 s
    /// forward restarts the estimate), `None` before the first fix.
    pub fn show_time(&self, now_ns: u64) -> Option<f64> {
        self.clock_offset_ns
            .map(|o| (i128::from(now_ns) - o) as f64 / 1e9)
    }

    fn count(&mut self, k: Kind, now_ns: u64) {
        self.counters.add(k, 1);
        if k.is_rejection() {
            let entry = self.last_log_ns.entry(k).or_insert((0, 0));
            entry.1 += 1;
            if entry.0 == 0 || now_ns.saturating_sub(entry.0) >= LOG_EVERY_NS {
                tracing::warn!(
                    kind = k.name(),
                    since_last_warning = entry.1,
                    total = self.counters.get(k),
                    "telemetry input rejected (warnings of a kind at most every 10 s)"
                );
                *entry = (now_ns.max(1), 0);
            }
        }
    }

    fn detected(&mut self, drone: u32, reason: Option<u8>, now_ns: u64) {
        let Some(r) = reason else { return };
        let Some(t) = self.tracks.get_mut(drone as usize) else {
            return;
        };
        if t.failed.is_none() {
            t.failed = Some((r, now_ns));
            self.newly.push(drone);
            tracing::info!(
                drone,
                reason = showguard_shared::ipc::reason::name(r),
                "failure detected"
            );
        }
    }

    /// Feeds one datagram received on `link` at monotonic `now_ns`.
    pub fn datagram(&mut self, link: usize, bytes: &[u8], now_ns: u64) {
        self.count(Kind::Datagrams, now_ns);
        let mut rest = bytes;
        while !rest.is_empty() {
            match wire::split_frame(rest) {
                Ok((frame, tail)) => {
                    rest = tail;
                    self.count(Kind::Frames, now_ns);
                    self.frame(link, &frame, now_ns);
                }
                Err(e) => {
                    let k = match e {
                        FrameError::Garbage => Kind::Garbage,
                        FrameError::Mavlink1 => Kind::Mavlink1,
                        FrameError::Truncated => Kind::Truncated,
                        FrameError::BadFlags => Kind::BadFlags,
                    };
                    self.count(k, now_ns);
                    return;
                }
            }
        }
    }

    fn frame(&mut self, link: usize, f: &wire::Frame<'_>, now_ns: u64) {
        let Some(extra) = wire::extra_crc(f.msgid) else {
            return self.count(Kind::UnknownMsg, now_ns);
        };
        if !f.crc_ok(extra) {
            return self.count(Kind::BadCrc, now_ns);
        }
        let addr = (link, f.sysid, f.compid);
        let Some(drone) = self.mapping.drone(addr) else {
            return self.count(Kind::UnknownSystem, now_ns);
        };
        if let Some(key) = self.key {
            let Some(sig) = f.signature else {
                return self.count(Kind::Unsigned, now_ns);
            };
            if f.expected_signature(&key) != sig.value {
                return self.count(Kind::BadSignature, now_ns);
            }
            let stream = (link, sig.link_id, f.sysid, f.compid);
            match self.streams.get(&stream) {
                Some(&last) if sig.timestamp <= last => return self.count(Kind::Replay, now_ns),
                None if sig.timestamp + NEW_STREAM_SLACK < self.newest_stamp
                    || self.streams.len() >= MAX_STREAMS =>
                {
                    return self.count(Kind::Replay, now_ns);
                }
                _ => {}
            }
            self.streams.insert(stream, sig.timestamp);
            self.newest_stamp = self.newest_stamp.max(sig.timestamp);
        }
        let src = self.sources.entry(addr).or_default();
        if src.recent.contains(&Some((f.seq, f.crc))) {
            return self.count(Kind::Duplicate, now_ns);
        }
        let mut gap = 0;
        if let Some(last) = src.last_seq {
            let ahead = f.seq.wrapping_sub(last);
            if ahead == 0 || ahead >= 128 {
                src.behind += 1;
                // A source that restarted its sequence is followed again after a few frames.
                if src.behind < 8 {
                    return self.count(Kind::Reordered, now_ns);
                }
            } else {
                gap = u64::from(ahead - 1);
            }
        }
        src.behind = 0;
        src.last_seq = Some(f.seq);
        let slot = (f.seq as usize) % src.recent.len();
        src.recent[slot] = Some((f.seq, f.crc));
        if gap > 0 {
            self.counters.add(Kind::SeqGap, gap);
        }
        let msg = match MavMessage::parse(MavlinkVersion::V2, f.msgid, f.payload) {
            Ok(m) => m,
            Err(_) => return self.count(Kind::BadPayload, now_ns),
        };
        self.message(drone, msg, now_ns);
    }

    fn message(&mut self, drone: u32, msg: MavMessage, now_ns: u64) {
        let d = drone as usize;
        match msg {
            MavMessage::HEARTBEAT(h) => {
                let armed = h.base_mode.bits() & detect::ARMED_FLAG != 0;
                let status = h.system_status as u8;
                let r = detect::on_heartbeat(&self.detect, &mut self.tracks[d], h.custom_mode, armed, status);
                self.detected(drone, r, now_ns);
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let (lat, lon) = (f64::from(g.lat) / 1e7, f64::from(g.lon) / 1e7);
                if lat.abs() > 90.0 || lon.abs() > 180.0 {
                    return self.count(Kind::BadPosition, now_ns);
                }
                let p = self.origin.to_enu(lat, lon, f64::from(g.alt) / 1e3);
                let v = Origin::ned_to_enu(
                    f64::from(g.vx) / 100.0,
                    f64::from(g.vy) / 100.0,
                    f64::from(g.vz) / 100.0,
                );
                if !self.fix(drone, 0, g.time_boot_ms, p, v, now_ns) {
                    return;
                }
            }
            MavMessage::LOCAL_POSITION_NED(l) => {
                let p = Point3::new(f64::from(l.y), f64::from(l.x), -f64::from(l.z));
                let v = Origin::ned_to_enu(f64::from(l.vx), f64::from(l.vy), f64::from(l.vz));
                if !self.fix(drone, 1, l.time_boot_ms, p, v, now_ns) {
                    return;
                }
            }
            MavMessage::WIND(w) => {
                // ArduPilot's estimate: the direction the wind comes from (degrees from
                // north, clockwise) and its horizontal speed; faster than any configurable
                // wind is absurd.
                let (dir, speed) = (f64::from(w.direction), f64::from(w.speed));
                if !(dir.is_finite() && speed.is_finite() && (0.0..=MAX_WIND_SPEED).contains(&speed)) {
                    return self.count(Kind::BadPayload, now_ns);
                }
                let (s, c) = dir.to_radians().sin_cos();
                let report = Vector2::new(-speed * s, -speed * c);
                let track = &mut self.tracks[d];
                track.wind = Some((mean_wind(track.wind, report, now_ns), now_ns));
            }
            MavMessage::SYS_STATUS(s) => {
                self.tracks[d].battery = (s.battery_remaining >= 0).then_some(s.battery_remaining);
            }
            MavMessage::STATUSTEXT(s) => {
                self.count(Kind::StatusText, now_ns);
                let text: String = s
                    .text
                    .iter()
                    .take_while(|&&b| b != 0)
                    .map(|&b| char::from(b))
                    .collect();
                if self.counters.get(Kind::StatusText) <= 100 || (s.severity as u8) <= 2 {
                    tracing::info!(drone, severity = s.severity as u8, text = %text.escape_debug(), "STATUSTEXT");
                }
            }
            _ => self.count(Kind::Ignored, now_ns),
        }
        self.count(Kind::Accepted, now_ns);
        self.tracks[d].last_heard_ns = Some(now_ns);
    }

    /// Checks and applies a fix of message `which` (0 global, 1 local); false if dropped.
    fn fix(
        &mut self,
        drone: u32,
        which: usize,
        t_ms: u32,
        p: Point3<f64>,
        v: Vector3<f64>,
        now_ns: u64,
    ) -> bool {
        let cfg = &self.detect;
        let sane = p.coords.iter().chain(v.iter()).all(|x| x.is_finite())
            && p.x.hypot(p.y) <= cfg.max_range_m
            && p.z.abs() <= cfg.max_range_m
            && v.norm() <= cfg.max_speed;
        if !sane {
            self.count(Kind::BadPosition, now_ns);
            return false;
        }
        let d = drone as usize;
        if let Some(last) = self.tracks[d].fix_ms[which] {
            if t_ms.saturating_add(CLOCK_RESET_MS) < last {
                self.count(Kind::ClockReset, now_ns);
                self.tracks[d].reset_clock();
            } else if t_ms <= last {
                self.count(Kind::Stale, now_ns);
                return false;
            }
        }
        self.tracks[d].fix_ms[which] = Some(t_ms);
        let cand = i128::from(now_ns) - i128::from(t_ms) * 1_000_000;
        match self.clock_offset_ns {
            Some(o) if cand >= o && cand <= o + 2_000_000_000 => {}
            _ => self.clock_offset_ns = Some(cand),
        }
        let t_s = f64::from(t_ms) / 1e3;
        let plan = self.show.as_ref().and_then(|s| plan_position(s, d, t_s));
        let r = detect::on_fix(&self.detect, &mut self.tracks[d], t_ms, p, v, plan);
        self.detected(drone, r, now_ns);
        true
    }

    /// The periodic check (silence detector).
    pub fn tick(&mut self, now_ns: u64) {
        for d in 0..self.tracks.len() {
            if self.tracks[d].failed.is_none() {
                let r = detect::on_tick(&self.detect, &self.tracks[d], now_ns);
                self.detected(d as u32, r, now_ns);
            }
        }
    }
}
