//! Telemetry intake stage.
//!
//! Takes live poses of every drone, publishes fleet snapshots, detects failed drones and
//! cuts a window of their recent poses (and their neighbours') into an incident for the
//! predictor. The fleet source is the simulator flying the show in real time (`--speed`
//! factor, `pipeline.source = "sim"`) or real drones over MAVLink 2 / UDP
//! (`pipeline.source = "mavlink"`): [`intake`] takes the datagrams, [`detect`] holds the
//! named failure detectors, [`udp`] the receiver threads; [`emulator`] is the MAVLink
//! fleet emulator behind `showguard sim fleet`. Plans coming back from the planner and the
//! recovery stage are flown by the simulated fleet (with MAVLink they only mark the drones
//! as planned: commanding drones is not part of the stage yet).

pub mod detect;
pub mod emulator;
pub mod formation;
pub mod fuzzing;
pub mod geo;
pub mod intake;
pub mod mapping;
pub mod mavlink_stage;
pub mod stage;
pub mod udp;
pub mod wire;

use showguard_shared::ipc::{MAX_FALLEN, WindowSample};
use showguard_shared::show::DroneId;
use showguard_sim::telemetry::TelemetryFrame;
use std::collections::VecDeque;

/// The window items of an incident: for each fallen drone (at most [`MAX_FALLEN`]), its
/// reported poses over the frames, then those of up to `max_neighbours` drones within
/// `radius` of its newest pose (drones not known to have failed, nearest first). Each pose
/// is stamped with the step it was measured at ([`measured_step`]; `dt` is the step).
pub fn incident_windows(
    frames: &VecDeque<TelemetryFrame>,
    fallen: &[DroneId],
    radius: f64,
    max_neighbours: usize,
    dt: f64,
) -> Vec<WindowSample> {
    let Some(last) = frames.back() else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for &f in fallen.iter().take(MAX_FALLEN) {
        let fi = f.0 as usize;
        let Some(me) = last.poses.get(fi) else { continue };
        let mut near: Vec<(f64, usize)> = last
            .poses
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != fi && !last.failed.get(j).copied().unwrap_or(false))
            .map(|(j, p)| ((p.p - me.p).norm(), j))
            .filter(|&(d, _)| d <= radius)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let members = std::iter::once(fi).chain(near.into_iter().take(max_neighbours).map(|(_, j)| j));
        for j in members {
            for fr in frames {
                let Some(p) = fr.poses.get(j) else { continue };
                out.push(WindowSample {
                    owner: f.0,
                    drone: j as u32,
                    step: measured_step(fr, dt),
                    _pad: 0,
                    p: [p.p.x as f32, p.p.y as f32, p.p.z as f32],
                    v: [p.v.x as f32, p.v.y as f32, p.v.z as f32],
                });
            }
        }
    }
    out
}

/// The step at which a frame's poses were measured (its arrival step minus the
/// telemetry delay): a window is stamped with it, because the predictor was trained on
/// poses stamped when they were true, so its rollouts start where the drone was then.
pub fn measured_step(frame: &TelemetryFrame, dt: f64) -> u32 {
    let s = (frame.measured_t / dt).round();
    if s.is_finite() && s >= 0.0 {
        (s as u32).min(frame.step)
    } else {
        frame.step
    }
}
