//! The predictor stage process: incident in, rollouts out.
//!
//! An incident lists every failed drone still in the air; the drones predicted at an
//! earlier detection of the same show (`episode`) keep their rollouts and start steps
//! (`RolloutHeader::start_steps`), so a cascade of detections costs one prediction per
//! fallen drone, not one per drone and detection — unless the drone's newest pose is off
//! all of its rollouts ([`RolloutSet::is_stale`]): then it is predicted again from its
//! new window (a new start step, so the fusion computes its `Pr_v` again).

use crate::baseline::{Ballistic, ConstantVelocity};
use crate::learned::Learned;
use crate::weights::ModelError;
use crate::{FallenInput, Predictor, RolloutSet, RolloutSpec, Staleness, WindowPose};
use nalgebra::{Point3, Vector2, Vector3};
use showguard_shared::config::{Config, PipelineConfig};
use showguard_shared::ipc::{
    IncidentHeader, MAX_FALLEN, RolloutHeader, RolloutPoint, WindowSample, monotonic_ns, topic,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use std::collections::BTreeMap;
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
        .zip(&header.homes)
        .map(|(&drone, home)| {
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
                home: Point3::from(home.map(f64::from)),
                wind: Vector2::new(f64::from(header.wind[0]), f64::from(header.wind[1])),
                window,
                neighbours,
            }
        })
        .collect()
}

/// The predictor `pipeline.predictor` names, loaded at start-up. For `learned` the weights
/// are `pipeline.model` (`builtin` or a manifest path); if they cannot be loaded the stage
/// fails with the loader's error, or, with `pipeline.model_fallback = true`, runs the
/// ballistic baseline after a loud warning.
pub fn select(p: &PipelineConfig) -> Result<Box<dyn Predictor>, ModelError> {
    match p.predictor.as_str() {
        "cv" => Ok(Box::new(ConstantVelocity::default())),
        "learned" => match Learned::load(p.model_path()) {
            Ok(m) => {
                let m = m.with_sigma_scale(p.sigma_scale);
                tracing::info!(model = m.origin(), "learned predictor loaded");
                Ok(Box::new(m))
            }
            Err(e) if p.model_fallback => {
                tracing::warn!(
                    "LEARNED PREDICTOR UNAVAILABLE: {e}; pipeline.model_fallback = true, so the \
                         stage runs the BALLISTIC BASELINE instead"
                );
                Ok(Box::new(Ballistic::default()))
            }
            Err(e) => Err(e),
        },
        _ => Ok(Box::new(Ballistic::default())),
    }
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("predictor")?;
    let p = &cfg.pipeline;
    let show = showguard_shared::showfile::pipeline_show(cfg).map_err(|e| rt.fail(e))?;
    let stage = *show.stage();
    let stale = Staleness::default();
    let mut model = select(p).map_err(|e| rt.fail(e))?;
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
    let mut known: BTreeMap<u32, RolloutSet> = BTreeMap::new();
    let mut episode: Option<u32> = None;
    rt.run(&[input.listener()], Duration::from_millis(200), |rt, wake| {
        match wake {
            Wake::Tick => output.refresh()?,
            Wake::Input(_) => {
                // Answer only the newest pending incident; it covers the older ones.
                if let Some((first, h, items)) = rt.take_newest(&input, |h| (h.incident_id, h.incident_id))? {
                    let transit_ns = monotonic_ns().saturating_sub(h.stamp_ns);
                    // Drones predicted at an earlier detection of this show keep their
                    // rollouts while their newest pose is on them; the newly detected
                    // ones and the stale ones are predicted.
                    if episode.is_some_and(|e| e != h.episode) {
                        known.clear();
                    }
                    episode = Some(h.episode);
                    let inputs: Vec<_> = inputs_of(&h, &items)
                        .into_iter()
                        .filter(|f| {
                            known.get(&f.drone).is_none_or(|set| {
                                f.window
                                    .last()
                                    .is_some_and(|w| set.is_stale(&stage, &w.p, w.step, &stale))
                            })
                        })
                        .collect();
                    let spec = RolloutSpec {
                        n: p.rollouts,
                        horizon,
                        dt,
                        seed: h.incident_id,
                    };
                    for s in model.predict(&inputs, &spec).map_err(|e| rt.fail(e))? {
                        known.insert(s.drone, s);
                    }
                    let nf = (h.n_fallen as usize).min(MAX_FALLEN);
                    let sets: Vec<&RolloutSet> = h.fallen[..nf].iter().filter_map(|d| known.get(d)).collect();
                    let mut out = RolloutHeader {
                        incident_id: h.incident_id,
                        first_incident_id: first,
                        answers_seq: h.seq,
                        t0_step: h.t0_step,
                        n_fallen: sets.len() as u32,
                        n_rollouts: p.rollouts as u32,
                        n_steps: (horizon + 1) as u32,
                        episode: h.episode,
                        detected_ns: h.detected_ns,
                        transit_ns,
                        ..RolloutHeader::default()
                    };
                    for (i, s) in sets.iter().enumerate() {
                        out.fallen[i] = s.drone;
                        out.start_steps[i] = s.start_step;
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

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::DroneId;
    use showguard_shared::ipc::reason;
    use showguard_shared::showgen::{GenerateParams, generate};

    #[test]
    fn inputs_carry_each_fallen_drones_launch_point_from_the_show() {
        let show = generate(&GenerateParams {
            drones: 12,
            ..GenerateParams::default()
        })
        .unwrap();
        let mut h = IncidentHeader {
            n_fallen: 2,
            ..IncidentHeader::default()
        };
        h.set_fallen(0, &show, DroneId(3), reason::MODE);
        h.set_fallen(1, &show, DroneId(8), reason::SIM);
        let items: Vec<WindowSample> = [3u32, 8]
            .iter()
            .map(|&d| WindowSample {
                owner: d,
                drone: d,
                step: 40,
                p: [1.0, 2.0, 30.0],
                ..WindowSample::default()
            })
            .collect();
        let inputs = inputs_of(&h, &items);
        assert_eq!(inputs.len(), 2);
        for (input, id) in inputs.iter().zip([3, 8]) {
            assert_eq!(input.drone, id);
            let home = show.drones()[id as usize].home();
            assert!((input.home - home).norm() < 1e-4, "{} vs {home}", input.home);
        }
        assert_ne!(inputs[0].home, inputs[1].home);
        assert_eq!(h.reasons[..2], [reason::MODE, reason::SIM]);
    }

    #[test]
    fn select_loads_the_configured_model_or_falls_back_only_when_allowed() {
        let mut p = PipelineConfig {
            predictor: "learned".into(),
            ..PipelineConfig::default()
        };
        assert_eq!(select(&p).unwrap().name(), "learned");
        p.model = "/nonexistent/model.toml".into();
        let e = select(&p).err().unwrap().to_string();
        assert!(e.contains("/nonexistent/model.toml"), "{e}");
        p.model_fallback = true;
        assert_eq!(select(&p).unwrap().name(), "ballistic");
        p.predictor = "cv".into();
        assert_eq!(select(&p).unwrap().name(), "cv");
    }
}
