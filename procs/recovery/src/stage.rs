//! The recovery stage process: formation plan in, recovery plan out (after `t_end`).

use crate::{nearest_hidden, vacancies};
use showguard_planner::MotionLimits;
use showguard_shared::config::Config;
use showguard_shared::ipc::{
    MAX_FALLEN, PlanHeader, PlanPoint, monotonic_ns, plan_point_count, plans_of, topic, write_plan_points,
};
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::show::DroneId;
use showguard_shared::showfile::pipeline_show;
use std::time::Duration;

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("recovery")?;
    let show = pipeline_show(cfg).map_err(|e| rt.fail(e))?;
    let limits = MotionLimits::from(&cfg.limits);
    let input = rt.bus().subscriber::<PlanHeader, PlanPoint>(topic::PLAN)?;
    let cap = &cfg.pipeline.capacity;
    let output = rt
        .bus()
        .publisher::<PlanHeader, PlanPoint>(topic::RECOVERY, cap.max_drones * cap.max_steps * 4)?;
    let mut seq = 0u64;
    rt.run(&[input.listener()], Duration::from_millis(200), |rt, wake| {
        match wake {
            Wake::Tick => output.refresh()?,
            Wake::Input(_) => {
                // Answer only the newest pending incident; it covers the older ones.
                if let Some((first, h, items)) =
                    rt.take_newest(&input, |h| (h.incident_id, h.first_incident_id))?
                {
                    let transit_ns = h.transit_ns + monotonic_ns().saturating_sub(h.stamp_ns);
                    let nf = (h.n_fallen as usize).min(MAX_FALLEN);
                    let fallen: Vec<DroneId> = h.fallen[..nf].iter().map(|&d| DroneId(d)).collect();
                    let plans = plans_of(&items);
                    let parked: Vec<DroneId> = plans.iter().map(|(d, _)| DroneId(*d)).collect();
                    let vac = vacancies(&show, &fallen, &parked);
                    // Hidden set: the spares that did not fail, where the show has them at
                    // t_end, and the parked drones where their plan ends.
                    let mut hidden: Vec<(DroneId, nalgebra::Point3<f64>)> = show
                        .drones()
                        .iter()
                        .filter(|d| d.hidden && !fallen.contains(&d.id) && !parked.contains(&d.id))
                        .map(|d| (d.id, d.trajectory.at_clamped(h.t_end_step)))
                        .collect();
                    hidden.extend(
                        plans
                            .iter()
                            .map(|(d, t)| (DroneId(*d), t.at_clamped(h.t_end_step))),
                    );
                    let plan = nearest_hidden(&show, h.t_end_step, &vac, &hidden, &limits)
                        .map_err(|e| rt.fail(e))?;
                    let formation = plan.formation();
                    let n_points = plan_point_count(&formation);
                    seq += 1;
                    let mut out = PlanHeader {
                        incident_id: h.incident_id,
                        first_incident_id: first,
                        seq,
                        answers_seq: h.seq,
                        t0_step: h.t_end_step,
                        t_end_step: h.t_end_step,
                        n_drones: formation.plans.len() as u32,
                        n_points: n_points as u32,
                        n_unplaced: plan.unfilled.len() as u32,
                        n_fallen: h.n_fallen,
                        fallen: h.fallen,
                        detected_ns: h.detected_ns,
                        transit_ns,
                        ..PlanHeader::default()
                    };
                    output.send_with(n_points, |items| {
                        write_plan_points(&formation, items);
                        out.stamp_ns = monotonic_ns();
                        out
                    })?;
                    rt.mark_answered(h.incident_id);
                    rt.count_out(out.stamp_ns.saturating_sub(h.stamp_ns));
                    tracing::info!(
                        incident = h.incident_id,
                        filled = plan.assignments.len(),
                        unfilled = plan.unfilled.len(),
                        "recovery plan published"
                    );
                }
            }
        }
        Ok(())
    })
}
