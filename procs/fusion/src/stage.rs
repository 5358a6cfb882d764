//! The fusion stage process: rollouts in, occupancy (tiles, hit zone, parking) out.
//!
//! Each fallen drone's `Pr_v` is computed once per prediction (drone and start step, see
//! `RolloutHeader::start_steps`) and kept for the later detections of the same show, its
//! tiles before the newest `t0` dropped; the drones are then combined ([`fuse_parts`]).

use crate::{DroneRollouts, FusionParams, fall_occupancy_with_margin, fuse_parts};
use nalgebra::Point3;
use showguard_shared::config::Config;
use showguard_shared::ipc::{
    GridTag, MAX_FALLEN, OccupancyHeader, OccupancyItem, RolloutHeader, RolloutPoint, monotonic_ns, topic,
};
use showguard_shared::occupancy::Occupancy;
use showguard_shared::runtime::{Runtime, StageError, Wake};
use showguard_shared::showfile::pipeline_show;
use std::collections::BTreeMap;
use std::time::Duration;

/// The fusion parameters of the config: `fusion.hit_threshold`, `fusion.rollout_margin`,
/// and the show's altitude limits as the parking band.
pub fn params_of(cfg: &Config) -> FusionParams {
    FusionParams {
        hit_threshold: cfg.fusion.hit_threshold,
        parking_band: [cfg.limits.min_altitude, cfg.limits.max_altitude],
        rollout_margin: cfg.fusion.rollout_margin,
    }
}

/// Runs the stage until SIGTERM.
pub fn run(cfg: &Config) -> Result<(), StageError> {
    let mut rt = Runtime::new("fusion")?;
    let show = pipeline_show(cfg).map_err(|e| rt.fail(e))?;
    let grid = show.grid(cfg.grid).map_err(|e| rt.fail(e))?;
    let params = params_of(cfg);
    let input = rt
        .bus()
        .subscriber::<RolloutHeader, RolloutPoint>(topic::ROLLOUTS)?;
    let cap = &cfg.pipeline.capacity;
    let output = rt
        .bus()
        .publisher::<OccupancyHeader, OccupancyItem>(topic::OCCUPANCY, cap.max_drones * cap.max_steps * 8)?;
    let mut seq = 0u64;
    let mut known: BTreeMap<(u32, u32), Occupancy> = BTreeMap::new();
    let mut episode: Option<u32> = None;
    rt.run(&[input.listener()], Duration::from_millis(200), |rt, wake| {
        match wake {
            Wake::Tick => output.refresh()?,
            Wake::Input(_) => {
                // Answer only the newest pending incident; it covers the older ones.
                if let Some((first, h, items)) =
                    rt.take_newest(&input, |h| (h.incident_id, h.first_incident_id))?
                {
                    let transit_ns = h.transit_ns + monotonic_ns().saturating_sub(h.stamp_ns);
                    let (nf, nr, ns) = (
                        (h.n_fallen as usize).min(MAX_FALLEN),
                        h.n_rollouts as usize,
                        h.n_steps as usize,
                    );
                    if items.len() != nf * nr * ns {
                        return Err(rt.fail(format!(
                            "incident {}: {} rollout points, expected {nf}×{nr}×{ns}",
                            h.incident_id,
                            items.len()
                        )));
                    }
                    if episode.is_some_and(|e| e != h.episode) {
                        known.clear();
                    }
                    episode = Some(h.episode);
                    let t0 = h.t0_step;
                    // Pr_v of each drone once per prediction (drone, start step); the
                    // tiles before t0 are history and dropped.
                    let mut keys = Vec::with_capacity(nf);
                    for f in 0..nf {
                        let key = (h.fallen[f], h.start_steps[f]);
                        let occ = match known.entry(key) {
                            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                            std::collections::btree_map::Entry::Vacant(e) => {
                                let paths: Vec<Vec<Point3<f64>>> = (0..nr)
                                    .map(|r| {
                                        let base = (f * nr + r) * ns;
                                        items[base..base + ns]
                                            .iter()
                                            .map(|q| Point3::from(q.p.map(f64::from)))
                                            .collect()
                                    })
                                    .collect();
                                let rollouts = DroneRollouts {
                                    drone: key.0,
                                    start_step: key.1,
                                    paths: &paths,
                                };
                                e.insert(
                                    fall_occupancy_with_margin(
                                        &grid,
                                        &cfg.drone,
                                        params.rollout_margin,
                                        &rollouts,
                                    )
                                    .map_err(|e| rt.fail(e))?,
                                )
                            }
                        };
                        occ.retain_from_step(&grid, t0);
                        keys.push(key);
                    }
                    let fusion = fuse_parts(&grid, t0, keys.iter().filter_map(|k| known.get(k)), &params);
                    let n_tiles = fusion.combined.len();
                    let blocked = fusion.parking.blocked();
                    let (k_lo, k_hi) = fusion.parking.band();
                    seq += 1;
                    let mut out = OccupancyHeader {
                        incident_id: h.incident_id,
                        first_incident_id: first,
                        seq,
                        answers_seq: h.seq,
                        grid: GridTag::of(&grid),
                        t0_step: fusion.t0,
                        t_end_step: fusion.t_end,
                        n_tiles: n_tiles as u32,
                        n_blocked: blocked.len() as u32,
                        band_k_lo: k_lo,
                        band_k_hi: k_hi,
                        n_fallen: nf as u32,
                        episode: h.episode,
                        fallen: h.fallen,
                        detected_ns: h.detected_ns,
                        transit_ns,
                        hit_threshold: params.hit_threshold,
                        ..OccupancyHeader::default()
                    };
                    // Written in place in the shared-memory sample: tiles sorted by key, then
                    // the blocked parking cells.
                    output.send_with(n_tiles + blocked.len(), |items| {
                        let (tiles, rest) = items.split_at_mut(n_tiles);
                        for (slot, (t, p)) in tiles.iter_mut().zip(fusion.combined.iter()) {
                            *slot = OccupancyItem {
                                key: t.0,
                                pr: p as f32,
                                kind: OccupancyItem::TILE,
                            };
                        }
                        tiles.sort_unstable_by_key(|i| i.key);
                        for (slot, c) in rest.iter_mut().zip(blocked.iter()) {
                            *slot = OccupancyItem {
                                key: u64::from(c.0),
                                pr: 0.0,
                                kind: OccupancyItem::BLOCKED,
                            };
                        }
                        out.stamp_ns = monotonic_ns();
                        out
                    })?;
                    rt.mark_answered(h.incident_id);
                    rt.count_out(out.stamp_ns.saturating_sub(h.stamp_ns));
                    tracing::info!(
                        incident = h.incident_id,
                        tiles = n_tiles,
                        t_end = fusion.t_end,
                        "occupancy published"
                    );
                }
            }
        }
        Ok(())
    })
}
