//! The predictor stage process: incident in, rollouts out.

use crate::baseline::{Ballistic, ConstantVelocity};
use crate::{FallenInput, Predictor, RolloutSpec, WindowPose};
use nalgebra::{Point3, Vector3};
use showguard_shared::config::Config;
use showguard_shared::ipc::{
    IncidentHeader, MAX_FALLEN, RolloutHeader, RolloutPoint, WindowSample, monotonic_ns, topic,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use std::time::Duration;

/// Regroups an incident's window samples per fallen drone (focal window and neighbours).
pub fn inputs_of(header: &IncidentHeader, items: &[WindowSample]) -> Vec<FallenInput> {
    let n = (header.n_fallen as usize).min(MAX_FALLEN);
    let pose = |w: &WindowSample| WindowPose {
        step: w.step,
        p: Point3::from(w.p.map(f64::from)),
        v: Vector3::from(w.v.map(f64::from)),
    };
    header.fallen[..n]
        .iter()
        .map(|&drone| {
            let mine: Vec<&WindowSample> = items.iter().filter(|w| w.owner == drone).collect();
            let window = mine
                .iter()
                .filter(|w| w.drone == drone)
                .map(|w| pose(w))
                .collect();
            let mut others: Vec<u32> = mine
                .iter()
                .filter(|w| w.drone != drone)
                .map(|w| w.drone)
                .collect();
            others.sort_unstable();
            others.dedup();
            let neighbours = others
                .iter()
                .map(|&o| mine.iter().filter(|w| w.drone == o).map(|w| pose(w)).collect())
                .collect();
            FallenInput {
                drone,
                window,
                neighbours,
            }
        })
        .collect()
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("predictor")?;
    let p = &cfg.pipeline;
    let mut model: Box<dyn Predictor> = match p.predictor.as_str() {
        "cv" => Box::new(ConstantVelocity::default()),
        _ => Box::new(Ballistic::default()),
    };
    let cap = &p.capacity;
    let input = rt
        .bus()
        .subscriber::<IncidentHeader, WindowSample>(topic::INCIDENT)?;
    let output = rt.bus().publisher::<RolloutHeader, RolloutPoint>(
        topic::ROLLOUTS,
        cap.max_fallen * cap.max_rollouts * cap.max_steps,
    )?;
    let dt = cfg.grid.dt;
    let horizon = ((p.horizon_s / dt).ceil() as usize).clamp(1, cap.max_steps - 1);
    let mut seq = 0u64;
    rt.run(&[input.listener()], Duration::from_millis(200), |rt, wake| {
        match wake {
            Wake::Tick => output.refresh()?,
            Wake::Input(_) => {
                // Answer only the newest pending incident; it covers the older ones.
                if let Some((first, h, items)) = rt.take_newest(&input, |h| (h.incident_id, h.incident_id))? {
                    let transit_ns = monotonic_ns().saturating_sub(h.stamp_ns);
                    let inputs = inputs_of(&h, &items);
                    let spec = RolloutSpec {
                        n: p.rollouts,
                        horizon,
                        dt,
                        seed: h.incident_id,
                    };
                    let sets = model.predict(&inputs, &spec).map_err(|e| rt.fail(e))?;
                    let mut out = RolloutHeader {
                        incident_id: h.incident_id,
                        first_incident_id: first,
                        answers_seq: h.seq,
                        t0_step: sets.first().map_or(h.t0_step, |s| s.start_step),
                        n_fallen: sets.len() as u32,
                        n_rollouts: p.rollouts as u32,
                        n_steps: (horizon + 1) as u32,
                        detected_ns: h.detected_ns,
                        transit_ns,
                        ..RolloutHeader::default()
                    };
                    for (i, s) in sets.iter().enumerate() {
                        out.fallen[i] = s.drone;
                    }
                    seq += 1;
                    out.seq = seq;
                    let n_points: usize = sets.iter().flat_map(|s| &s.paths).map(Vec::len).sum();
                    // Written in place in the shared-memory sample, [fallen][rollout][step].
                    output.send_with(n_points, |items| {
                        let points = sets.iter().flat_map(|s| &s.paths).flatten();
                        for (slot, q) in items.iter_mut().zip(points) {
                            *slot = RolloutPoint {
                                p: [q.x as f32, q.y as f32, q.z as f32],
                            };
                        }
                        out.stamp_ns = monotonic_ns();
                        out
                    })?;
                    rt.mark_answered(h.incident_id);
                    rt.count_out(out.stamp_ns.saturating_sub(h.stamp_ns));
                    tracing::info!(
                        incident = h.incident_id,
                        fallen = sets.len(),
                        "rollouts published"
                    );
                }
            }
        }
        Ok(())
    })
}
