//! The demo's report: `summary.json` (every figure, stable keys), the PNGs and a
//! self-contained `report.html` whose numbers are the summary's (each value carries its
//! JSON path in a `data-key` attribute, so a check can compare them one by one).
//!
//! `summary.json` keys: `source`, `show`, `drones`, `spares`, `fallen`, `seed`,
//! `complete`, `stop_reason`, `flight_s`, `wall_s`, `showguard` and `do_nothing` (each
//! `secondary_hits`, `cascades`, `active_conflicts`), `hits_vs_do_nothing`,
//! `first_plan_t0_s`, `showguard_hits_before_first_plan`,
//! `do_nothing_hits_before_first_plan`, `hits` (`t_s`, `failed`, `hit`, `planned_from_s`),
//! `incidents`,
//! `plans`, `plans_late`, `recoveries`, `moved_drones`, `evacuated`, `detoured`, `plans_collision_free`,
//! `plans_valid`, `unplaced`, `t_end_s`, `latency_ms` (`onset_to_detect`,
//! `detect_to_rollouts`, `detect_to_occupancy`, `detect_to_plan`, `detect_to_recovery`,
//! `detect_to_plan_p50`, `detect_to_plan_max`), `formation` (`slots`, `missing_before`,
//! `missing_at_t_end`, `missing_at_recovery`, `missing_after`, `refilled`, `recovery_s`, `rms_mm_after`,
//! `max_mm_after`), `stages` (`name`, `state`, `restarts`), `figures`.

use super::{DemoArgs, Run, Source, Truth};
use crate::plot::{self, HeatCell, Layer, MapPanel, Mark, PALETTE, Span};
use anyhow::{Context, Result};
use base64::Engine as _;
use plotters::style::RGBColor;
use serde::Serialize;
use showguard_shared::grid::{Cell, Grid, TileKey};
use showguard_shared::ipc::{OccupancyItem, status};
use showguard_telemetry::formation::{FormationError, FormationWatch};
use std::collections::BTreeMap;
use std::path::Path;

/// Secondary hits and cascades of one flight.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Outcome {
    /// Contacts of a failed drone with an active one.
    pub secondary_hits: u64,
    /// Active drones knocked out by them.
    pub cascades: u64,
    /// Contacts between two active drones.
    pub active_conflicts: u64,
}

impl From<&Truth> for Outcome {
    fn from(t: &Truth) -> Self {
        Self {
            secondary_hits: t.secondary_hits,
            cascades: t.cascades,
            active_conflicts: t.active_conflicts,
        }
    }
}

/// Latencies of the incident, ms (`None` where not measured).
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct Latency {
    /// First failure onset (emulator clock) to its detection.
    pub onset_to_detect: Option<f64>,
    /// First detection to its rollouts.
    pub detect_to_rollouts: Option<f64>,
    /// To its occupancy.
    pub detect_to_occupancy: Option<f64>,
    /// To its formation plan.
    pub detect_to_plan: Option<f64>,
    /// To its first recovery plan (once every moved drone is parked, at `t_end` at the
    /// latest).
    pub detect_to_recovery: Option<f64>,
    /// Median over every plan answering its own incident.
    pub detect_to_plan_p50: Option<f64>,
    /// Largest such.
    pub detect_to_plan_max: Option<f64>,
}

/// The picture against the show's.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct Formation {
    /// Visible slots.
    pub slots: u64,
    /// Slots shown by nobody before the incident.
    pub missing_before: u64,
    /// At `t_end`.
    pub missing_at_t_end: u64,
    /// When the first recovery plan starts (at `t_end`, or earlier: every moved drone
    /// parked, planned around the fallen drones still in the air).
    pub missing_at_recovery: u64,
    /// At the end of the flight.
    pub missing_after: u64,
    /// Slots missing when the recovery starts shown again at the end.
    pub refilled: u64,
    /// From the recovery's start until the fewest slots were missing, s.
    pub recovery_s: Option<f64>,
    /// RMS distance of the showing drones to their picture points at the end, mm.
    pub rms_mm_after: f64,
    /// Largest such distance, mm.
    pub max_mm_after: f64,
}

/// One secondary hit of ShowGuard's flight.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Hit {
    /// Show time, s.
    pub t_s: f64,
    /// The failed drone.
    pub failed: u32,
    /// The active drone it touched.
    pub hit: u32,
    /// Show time from which the hit drone flew a ShowGuard plan (received before the
    /// hit), s; `None` if it was flying its show.
    pub planned_from_s: Option<f64>,
}

/// A stage at the end of the demo.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StageRow {
    /// Name.
    pub name: String,
    /// State.
    pub state: String,
    /// Restarts.
    pub restarts: u64,
}

/// Every figure of the demo (`summary.json`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// Fleet source.
    pub source: Source,
    /// Show name.
    pub show: String,
    /// Visible drones.
    pub drones: usize,
    /// Hidden spares.
    pub spares: usize,
    /// Failures of the incident.
    pub fallen: usize,
    /// Seed of the incident.
    pub seed: u64,
    /// The show was recovered before the time limit.
    pub complete: bool,
    /// Why the flight ended.
    pub stop_reason: String,
    /// Seconds flown.
    pub flight_s: f64,
    /// Seconds of the whole demo.
    pub wall_s: f64,
    /// With ShowGuard.
    pub showguard: Outcome,
    /// The same incident without it.
    pub do_nothing: Outcome,
    /// ShowGuard's secondary hits over do-nothing's (`None` when do-nothing had none).
    pub hits_vs_do_nothing: Option<f64>,
    /// Show time of the first plan's `t0`, s: hits before it came before any plan.
    pub first_plan_t0_s: Option<f64>,
    /// ShowGuard's hits before the first plan's `t0` (`None` without hit times).
    pub showguard_hits_before_first_plan: Option<u64>,
    /// Do-nothing's hits before the first plan's `t0`.
    pub do_nothing_hits_before_first_plan: Option<u64>,
    /// ShowGuard's hits one by one (MAVLink source).
    pub hits: Vec<Hit>,
    /// Incidents published.
    pub incidents: usize,
    /// Formation plans.
    pub plans: usize,
    /// Formation plans that arrived when the fleet (its newest snapshot) was already past
    /// their first step: their drones jumped onto them.
    pub plans_late: usize,
    /// Recovery plans.
    pub recoveries: usize,
    /// Drones that received a formation plan.
    pub moved_drones: usize,
    /// Of the last (whole-formation) plan: drones in the hit zone at its `t0`.
    pub evacuated: usize,
    /// Of the last plan: the other drones it moves (detours, and drones parked by earlier
    /// detections of the incident).
    pub detoured: usize,
    /// Every plan said collision-free.
    pub plans_collision_free: bool,
    /// Every plan said valid.
    pub plans_valid: bool,
    /// Movers left without a plan, summed over the plans.
    pub unplaced: u64,
    /// Show time of the last plan's `t_end`, s.
    pub t_end_s: Option<f64>,
    /// Latencies.
    pub latency_ms: Latency,
    /// The picture.
    pub formation: Formation,
    /// The stages at the end.
    pub stages: Vec<StageRow>,
    /// PNG files written next to the report.
    pub figures: Vec<String>,
}

fn ms(a: u64, b: u64) -> Option<f64> {
    (b >= a).then(|| (b - a) as f64 / 1e6)
}

/// Per frame, the formation error with the plans received so far.
fn formation_series(run: &Run) -> Vec<FormationError> {
    let rec = &run.record;
    let mut watch = FormationWatch::new(run.show.clone());
    let mut events: Vec<(u64, bool, usize)> = rec
        .plans
        .iter()
        .enumerate()
        .map(|(i, p)| (p.recv_ns, false, i))
        .chain(
            rec.recoveries
                .iter()
                .enumerate()
                .map(|(i, p)| (p.recv_ns, true, i)),
        )
        .collect();
    events.sort_by_key(|e| e.0);
    let mut next = 0;
    rec.frames
        .iter()
        .map(|f| {
            while next < events.len() && events[next].0 <= f.recv_ns {
                let (_, recovery, i) = events[next];
                let p = if recovery {
                    &rec.recoveries[i]
                } else {
                    &rec.plans[i]
                };
                for (d, t) in &p.plans {
                    watch.on_plan(*d, t, recovery);
                }
                next += 1;
            }
            let active = |i: usize| {
                f.drones
                    .get(i)
                    .is_some_and(|d| d.status == status::ACTIVE || d.status == status::PLANNED)
            };
            let pos = |i: usize| {
                let p = f.drones.get(i).map_or([0.0; 3], |d| d.p);
                nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
            };
            watch.error_at(f.step, active, pos)
        })
        .collect()
}

/// Builds the summary, draws the figures and writes `summary.json` and `report.html`.
pub fn write(run: &Run, out: &Path, a: &DemoArgs) -> Result<Summary> {
    let rec = &run.record;
    let show = &run.show;
    let grid = show.grid(run.cfg.grid).context("the demo's grid")?;
    let dt = show.dt();
    let spares = show.drones().iter().filter(|d| d.hidden).count();
    // Latencies of the first incident and of every plan that answers its own incident.
    let mut lat = Latency::default();
    if let Some((first, _)) = rec.incidents.first() {
        let id = first.incident_id;
        let det = first.detected_ns;
        lat.onset_to_detect = run.truth.onsets.first().and_then(|o| ms(o.onset_ns, det));
        lat.detect_to_rollouts = rec
            .rollouts
            .iter()
            .find(|(h, _)| (h.first_incident_id..=h.incident_id).contains(&id))
            .and_then(|(_, t)| ms(det, *t));
        lat.detect_to_occupancy = rec
            .occupancy
            .iter()
            .find(|(h, _)| (h.first_incident_id..=h.incident_id).contains(&id))
            .and_then(|(_, t)| ms(det, *t));
        lat.detect_to_plan = rec
            .plans
            .iter()
            .find(|p| (p.header.first_incident_id..=p.header.incident_id).contains(&id))
            .and_then(|p| ms(det, p.recv_ns));
        lat.detect_to_recovery = rec
            .recoveries
            .iter()
            .find(|p| (p.header.first_incident_id..=p.header.incident_id).contains(&id))
            .and_then(|p| ms(det, p.recv_ns));
    }
    let mut own: Vec<f64> = rec
        .plans
        .iter()
        .filter_map(|p| ms(p.header.detected_ns, p.recv_ns))
        .collect();
    own.sort_by(f64::total_cmp);
    if !own.is_empty() {
        lat.detect_to_plan_p50 = Some(own[own.len() / 2]);
        lat.detect_to_plan_max = own.last().copied();
    }
    let last_plan = rec.plans.iter().max_by_key(|p| p.header.incident_id);
    let t_end_step = last_plan.map(|p| p.header.t_end_step);
    // Evacuees of the last plan: in the hit zone at its t0.
    let occ = rec.last_occupancy.as_ref();
    let tiles: BTreeMap<u64, f32> = occ
        .map(|(_, items)| {
            items
                .iter()
                .filter(|i| i.kind == OccupancyItem::TILE)
                .map(|i| (i.key, i.pr))
                .collect()
        })
        .unwrap_or_default();
    let (mut evacuated, mut detoured) = (0, 0);
    if let Some(p) = last_plan {
        for (_, t) in &p.plans {
            if evacuee(&grid, &tiles, p.header.t0_step, t) {
                evacuated += 1;
            } else {
                detoured += 1;
            }
        }
    }
    let moved: std::collections::BTreeSet<u32> = rec
        .plans
        .iter()
        .flat_map(|p| p.plans.iter().map(|(d, _)| d.0))
        .collect();
    // The picture over time.
    let series = formation_series(run);
    let first_t0 = rec.incidents.first().map(|(h, _)| h.t0_step);
    let before = first_t0
        .and_then(|t0| rec.frames.iter().zip(&series).rfind(|(f, _)| f.step + 10 <= t0))
        .or_else(|| rec.frames.first().zip(series.first()));
    let at_end = t_end_step.and_then(|te| rec.frames.iter().zip(&series).find(|(f, _)| f.step >= te));
    // The recovery starts at t_end, or earlier (every mover parked, the fallen drones still
    // in the air avoided): the picture is measured against the holes it starts from.
    let recovery_step = rec
        .recoveries
        .iter()
        .map(|r| r.header.t0_step)
        .min()
        .into_iter()
        .chain(t_end_step)
        .min();
    let at_recovery = recovery_step.and_then(|rs| rec.frames.iter().zip(&series).find(|(f, _)| f.step >= rs));
    let after = rec.frames.last().zip(series.last());
    let mut formation = Formation {
        slots: series.last().map_or(0, |e| e.slots),
        missing_before: before.map_or(0, |(_, e)| e.missing),
        missing_at_t_end: at_end.map_or(0, |(_, e)| e.missing),
        missing_at_recovery: at_recovery.map_or(0, |(_, e)| e.missing),
        missing_after: after.map_or(0, |(_, e)| e.missing),
        rms_mm_after: after.map_or(0.0, |(_, e)| (e.rms_m * 1e4).round() / 10.0),
        max_mm_after: after.map_or(0.0, |(_, e)| (e.max_m * 1e4).round() / 10.0),
        ..Formation::default()
    };
    formation.refilled = formation
        .missing_at_recovery
        .saturating_sub(formation.missing_after);
    if let (Some(te), Some((_, e_after))) = (recovery_step, after) {
        formation.recovery_s = rec
            .frames
            .iter()
            .zip(&series)
            .find(|(f, e)| f.step >= te && e.missing <= e_after.missing)
            .map(|(f, _)| (f64::from(f.step - te) * dt * 1e3).round() / 1e3);
    }
    let first_plan_t0 = rec.plans.first().map(|p| f64::from(p.header.t0_step) * dt);
    let before_plan = |t: &Truth| -> Option<u64> {
        let t0 = first_plan_t0?;
        (t.secondary_hits == 0 || !t.hit_times.is_empty())
            .then(|| t.hit_times.iter().filter(|&&h| h < t0).count() as u64)
    };
    let sg = Outcome::from(&run.truth);
    let dn = Outcome::from(&run.do_nothing);
    let mut summary = Summary {
        source: a.source,
        show: show.name().to_string(),
        drones: show.drones().len() - spares,
        spares,
        fallen: a.fallen,
        seed: a.seed,
        complete: run.complete,
        stop_reason: run.stop_reason.clone(),
        flight_s: (run.flight_s * 10.0).round() / 10.0,
        wall_s: (run.wall_s * 10.0).round() / 10.0,
        hits_vs_do_nothing: (dn.secondary_hits > 0)
            .then(|| (sg.secondary_hits as f64 / dn.secondary_hits as f64 * 1000.0).round() / 1000.0),
        first_plan_t0_s: first_plan_t0.map(|t| (t * 10.0).round() / 10.0),
        showguard_hits_before_first_plan: before_plan(&run.truth),
        do_nothing_hits_before_first_plan: before_plan(&run.do_nothing),
        hits: run
            .truth
            .hits
            .iter()
            .map(|&(t, a, b)| {
                let step = (t / dt).floor() as u32;
                let planned_from_s = rec
                    .plans
                    .iter()
                    .filter_map(|p| {
                        p.plans
                            .iter()
                            .find(|(d, _)| d.0 == b)
                            .map(|(_, tr)| tr.start_step())
                    })
                    .filter(|&s| s <= step)
                    .min()
                    .map(|s| (f64::from(s) * dt * 10.0).round() / 10.0);
                Hit {
                    t_s: (t * 10.0).round() / 10.0,
                    failed: a,
                    hit: b,
                    planned_from_s,
                }
            })
            .collect(),
        showguard: sg,
        do_nothing: dn,
        incidents: rec.incidents.len(),
        plans: rec.plans.len(),
        plans_late: rec
            .plans
            .iter()
            .filter(|p| {
                // The fleet's step when the plan came: its newest snapshot by then.
                let at = rec.frames.partition_point(|f| f.recv_ns <= p.recv_ns);
                at > 0 && rec.frames[at - 1].step > p.header.t0_step
            })
            .count(),
        recoveries: rec.recoveries.len(),
        moved_drones: moved.len(),
        evacuated,
        detoured,
        plans_collision_free: rec.plans.iter().all(|p| p.header.collision_free == 1),
        plans_valid: rec.plans.iter().all(|p| p.header.valid == 1),
        unplaced: rec.plans.iter().map(|p| u64::from(p.header.n_unplaced)).sum(),
        t_end_s: t_end_step.map(|s| (f64::from(s) * dt * 10.0).round() / 10.0),
        latency_ms: round_latency(lat),
        formation,
        stages: run
            .stages
            .iter()
            .map(|(n, s, r)| StageRow {
                name: n.clone(),
                state: s.clone(),
                restarts: *r,
            })
            .collect(),
        figures: Vec::new(),
    };
    // Figures.
    let mut figures = Vec::new();
    let mut fig = |name: &str, r: Result<(), plot::PlotError>| -> Result<()> {
        r.with_context(|| format!("drawing {name}"))?;
        figures.push(name.to_string());
        Ok(())
    };
    let stage = show.stage();
    let (mn, mx) = (stage.min(), stage.max());
    if let Some((h, items)) = occ {
        let (t0, te) = (h.t0_step, h.t_end_step.max(h.t0_step + 1));
        let steps: Vec<u32> = [0.1, 0.35, 0.7]
            .iter()
            .map(|f| t0 + ((f64::from(te - t0)) * f).round() as u32)
            .collect();
        let mut panels = Vec::new();
        for (view, (ax, label)) in [("top", (1usize, "y (m)")), ("side", (2usize, "z (m)"))] {
            for &s in &steps {
                let cells = heat_cells(&grid, items, s, ax);
                let frame = rec.frames.iter().find(|f| f.step >= s);
                let mut layers = Vec::new();
                if let Some(f) = frame {
                    layers.push(dots(
                        f,
                        ax,
                        |d| d.status == status::ACTIVE && d.hidden == 0,
                        "flying the show",
                        RGBColor(150, 150, 150),
                        1,
                    ));
                    layers.push(dots(
                        f,
                        ax,
                        |d| d.status == status::PLANNED,
                        "moved by ShowGuard",
                        PALETTE[0],
                        2,
                    ));
                    layers.push(dots(
                        f,
                        ax,
                        |d| d.status == status::FAILED,
                        "failed, in the air",
                        RGBColor(0, 0, 0),
                        3,
                    ));
                }
                panels.push(MapPanel {
                    title: format!(
                        "{view} view, t = {:.1} s (t0 + {:.1} s)",
                        f64::from(s) * dt,
                        f64::from(s - t0) * dt
                    ),
                    x_label: "x (m)".into(),
                    y_label: label.into(),
                    x_range: (mn.x, mx.x),
                    y_range: (mn[ax], mx[ax]),
                    cells,
                    heat_label: "Pr(hit), max over the view".into(),
                    layers,
                });
            }
        }
        fig(
            "occupancy.png",
            plot::maps_png(
                &out.join("occupancy.png"),
                &format!(
                    "Predicted occupancy of the {} fallen drones of the last incident ({} rollouts each)",
                    h.n_fallen, run.cfg.pipeline.rollouts
                ),
                3,
                &panels,
                (1800, 1100),
            ),
        )?;
        // Evacuation and detour paths over the hit zone of the last plan.
        if let Some(p) = last_plan {
            let mut cells = zone_cells(&grid, items);
            cells.sort_by(|a, b| a.value.total_cmp(&b.value));
            let (mut evac, mut detour, mut parked) = (Vec::new(), Vec::new(), Vec::new());
            for (_, t) in &p.plans {
                let pts: Vec<(f64, f64)> = t.points().iter().map(|q| (q.x, q.y)).collect();
                let hit = evacuee(&grid, &tiles, p.header.t0_step, t);
                if let Some(l) = pts.last() {
                    parked.push(*l);
                }
                if hit { evac.push(pts) } else { detour.push(pts) }
            }
            let fallen_at_t0: Vec<(f64, f64)> = rec
                .frames
                .iter()
                .find(|f| f.step >= p.header.t0_step)
                .map(|f| {
                    p.header.fallen[..(p.header.n_fallen as usize).min(p.header.fallen.len())]
                        .iter()
                        .filter_map(|&d| f.drones.get(d as usize))
                        .map(|d| (f64::from(d.p[0]), f64::from(d.p[1])))
                        .collect()
                })
                .unwrap_or_default();
            let (lo, hi) = bbox(
                cells
                    .iter()
                    .flat_map(|c| [c.lo, c.hi])
                    .chain(parked.iter().copied()),
                4.0,
            );
            let panel = MapPanel {
                title: format!(
                    "last plan: {} evacuated, {} detoured; hit zone over t0–t_end ({:.1}–{:.1} s)",
                    evac.len(),
                    detour.len(),
                    f64::from(p.header.t0_step) * dt,
                    f64::from(p.header.t_end_step) * dt
                ),
                x_label: "x (m)".into(),
                y_label: "y (m)".into(),
                x_range: (lo.0, hi.0),
                y_range: (lo.1, hi.1),
                cells,
                heat_label: "Pr(hit), max over z and time".into(),
                layers: vec![
                    Layer {
                        label: "evacuation path".into(),
                        color: PALETTE[3],
                        alpha: 0.9,
                        mark: Mark::Line(2),
                        points: evac,
                    },
                    Layer {
                        label: "detour path (or parked earlier)".into(),
                        color: PALETTE[0],
                        alpha: 0.9,
                        mark: Mark::Line(2),
                        points: detour,
                    },
                    Layer {
                        label: "parking point".into(),
                        color: PALETTE[2],
                        alpha: 1.0,
                        mark: Mark::Dot(3),
                        points: vec![parked],
                    },
                    Layer {
                        label: "fallen drone at t0".into(),
                        color: RGBColor(0, 0, 0),
                        alpha: 1.0,
                        mark: Mark::Cross(5),
                        points: vec![fallen_at_t0],
                    },
                ],
            };
            fig(
                "paths.png",
                plot::maps_png(
                    &out.join("paths.png"),
                    "Evacuation and detour paths over the hit zone (top view)",
                    1,
                    &[panel],
                    (1200, 1000),
                ),
            )?;
        }
    }
    // Timeline.
    let spans = timeline(run, &summary.latency_ms, t_end_step, &series);
    if !spans.is_empty() {
        fig(
            "timeline.png",
            plot::timeline_png(
                &out.join("timeline.png"),
                "Incident timeline (measured on the bus)",
                "time since the first detection (s)",
                &spans,
                (1400, 520),
            ),
        )?;
    }
    // Secondary hits.
    let cats = vec!["do-nothing".to_string(), "ShowGuard".to_string()];
    fig(
        "hits.png",
        plot::bars_png(
            &out.join("hits.png"),
            &format!(
                "The same incident with and without ShowGuard (simulator ground truth, {} fallen)",
                a.fallen
            ),
            "strategy",
            &cats,
            &[
                plot::BarPanel {
                    title: "secondary hits (failed drone touches an active one)".into(),
                    y_label: "hits".into(),
                    values: vec![
                        summary.do_nothing.secondary_hits as f64,
                        summary.showguard.secondary_hits as f64,
                    ],
                },
                plot::BarPanel {
                    title: "cascade failures (active drones knocked down)".into(),
                    y_label: "drones".into(),
                    values: vec![
                        summary.do_nothing.cascades as f64,
                        summary.showguard.cascades as f64,
                    ],
                },
            ],
            (1000, 800),
        ),
    )?;
    // The picture: before, at t_end, after; and missing slots over time.
    let mut panels = Vec::new();
    for (name, pick) in [
        ("before the incident", before),
        ("when the recovery starts", at_recovery),
        ("after recovery", after),
    ] {
        let Some((f, e)) = pick else { continue };
        panels.push(picture(run, f, e, name));
    }
    if !panels.is_empty() {
        let missing: Vec<(f64, f64)> = rec
            .frames
            .iter()
            .zip(&series)
            .map(|(f, e)| (f64::from(f.step) * dt, e.missing as f64))
            .collect();
        let top = missing.iter().map(|p| p.1).fold(1.0, f64::max) * 1.1;
        let (x0, x1) = (
            missing.first().map_or(0.0, |p| p.0),
            missing.last().map_or(1.0, |p| p.0 + 0.1),
        );
        panels.push(MapPanel {
            title: "slots shown by nobody".into(),
            x_label: "show time (s)".into(),
            y_label: "missing slots".into(),
            x_range: (x0, x1),
            y_range: (0.0, top),
            cells: Vec::new(),
            heat_label: String::new(),
            layers: vec![Layer {
                label: "missing".into(),
                color: PALETTE[3],
                alpha: 1.0,
                mark: Mark::Line(2),
                points: vec![missing],
            }],
        });
        fig(
            "formation.png",
            plot::maps_png(
                &out.join("formation.png"),
                "The picture the audience sees (front view, lit drones)",
                2,
                &panels,
                (1600, 1200),
            ),
        )?;
    }
    summary.figures = figures;
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(out.join("summary.json"), &json).context("writing summary.json")?;
    std::fs::write(out.join("report.html"), html(&summary, out)?).context("writing report.html")?;
    Ok(summary)
}

/// Whether a drone flying `t` is in the hit zone (a tile of `tiles` with Pr > 0) at the
/// plan's `t0` (or its own first step, if later): an evacuee rather than a detour.
fn evacuee(grid: &Grid, tiles: &BTreeMap<u64, f32>, t0: u32, t: &showguard_shared::Trajectory) -> bool {
    let t0 = t0.max(t.start_step());
    t.at(t0)
        .and_then(|x| grid.cell_of(&x).ok())
        .and_then(|c| grid.cell_key(c).ok())
        .is_some_and(|k| tiles.get(&grid.tile_key_of(k, t0).0).is_some_and(|&pr| pr > 0.0))
}

fn round_latency(l: Latency) -> Latency {
    let r = |x: Option<f64>| x.map(|v| (v * 10.0).round() / 10.0);
    Latency {
        onset_to_detect: r(l.onset_to_detect),
        detect_to_rollouts: r(l.detect_to_rollouts),
        detect_to_occupancy: r(l.detect_to_occupancy),
        detect_to_plan: r(l.detect_to_plan),
        detect_to_recovery: r(l.detect_to_recovery),
        detect_to_plan_p50: r(l.detect_to_plan_p50),
        detect_to_plan_max: r(l.detect_to_plan_max),
    }
}

fn bbox(pts: impl Iterator<Item = (f64, f64)>, pad: f64) -> ((f64, f64), (f64, f64)) {
    let (mut lo, mut hi) = (
        (f64::INFINITY, f64::INFINITY),
        (f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for (x, y) in pts {
        lo = (lo.0.min(x), lo.1.min(y));
        hi = (hi.0.max(x), hi.1.max(y));
    }
    if !lo.0.is_finite() {
        return ((0.0, 0.0), (1.0, 1.0));
    }
    ((lo.0 - pad, lo.1 - pad), (hi.0 + pad, hi.1 + pad))
}

fn cell_rect(grid: &Grid, c: Cell, ax: usize) -> ((f64, f64), (f64, f64)) {
    let (lo, hi) = grid.cell_box(c);
    ((lo.x, lo[ax]), (hi.x, hi[ax]))
}

/// Cells of the occupancy at `step`, projected on x and axis `ax` (max Pr).
fn heat_cells(grid: &Grid, items: &[OccupancyItem], step: u32, ax: usize) -> Vec<HeatCell> {
    let mut best: BTreeMap<(u32, u32), (Cell, f64)> = BTreeMap::new();
    for it in items.iter().filter(|i| i.kind == OccupancyItem::TILE) {
        let t = grid.tile(TileKey(it.key));
        if t.step != step {
            continue;
        }
        let other = if ax == 1 { t.cell.j } else { t.cell.k };
        let e = best.entry((t.cell.i, other)).or_insert((t.cell, 0.0));
        e.1 = e.1.max(f64::from(it.pr));
    }
    best.values()
        .map(|&(c, v)| {
            let (lo, hi) = cell_rect(grid, c, ax);
            HeatCell { lo, hi, value: v }
        })
        .collect()
}

/// The hit zone over all steps, top view (max Pr over z and time).
fn zone_cells(grid: &Grid, items: &[OccupancyItem]) -> Vec<HeatCell> {
    let mut best: BTreeMap<(u32, u32), (Cell, f64)> = BTreeMap::new();
    for it in items.iter().filter(|i| i.kind == OccupancyItem::TILE) {
        let t = grid.tile(TileKey(it.key));
        let e = best.entry((t.cell.i, t.cell.j)).or_insert((t.cell, 0.0));
        e.1 = e.1.max(f64::from(it.pr));
    }
    best.values()
        .map(|&(c, v)| {
            let (lo, hi) = cell_rect(grid, c, 1);
            HeatCell { lo, hi, value: v }
        })
        .collect()
}

fn dots(
    f: &super::observe::Frame,
    ax: usize,
    keep: impl Fn(&showguard_shared::ipc::DroneSample) -> bool,
    label: &str,
    color: RGBColor,
    r: u32,
) -> Layer {
    Layer {
        label: label.into(),
        color,
        alpha: 0.9,
        mark: Mark::Dot(r),
        points: vec![
            f.drones
                .iter()
                .filter(|d| keep(d))
                .map(|d| (f64::from(d.p[0]), f64::from(d.p[ax])))
                .collect(),
        ],
    }
}

/// The front view of the picture at frame `f`: lit drones, missing slots.
fn picture(run: &Run, f: &super::observe::Frame, e: &FormationError, name: &str) -> MapPanel {
    let show = &run.show;
    let rec = &run.record;
    let stage = show.stage();
    // Who shows which slot at this frame: replay the plans received by then.
    let mut watch = FormationWatch::new(show.clone());
    let mut plans: Vec<(u64, bool, &super::observe::PlanRec)> = rec
        .plans
        .iter()
        .map(|p| (p.recv_ns, false, p))
        .chain(rec.recoveries.iter().map(|p| (p.recv_ns, true, p)))
        .filter(|(t, _, _)| *t <= f.recv_ns)
        .collect();
    plans.sort_by_key(|p| p.0);
    for (_, recovery, p) in plans {
        for (d, t) in &p.plans {
            watch.on_plan(*d, t, recovery);
        }
    }
    let active = |i: usize| {
        f.drones
            .get(i)
            .is_some_and(|d| d.status == status::ACTIVE || d.status == status::PLANNED)
    };
    let shown_by = watch.shown_by_at(f.step, active);
    let (mut lit, mut missing, mut dark) = (Vec::new(), Vec::new(), Vec::new());
    let mut is_lit = vec![false; f.drones.len()];
    for d in show.drones().iter().filter(|d| !d.hidden) {
        match shown_by[d.id.0 as usize] {
            Some(by) => {
                if let Some(s) = f.drones.get(by) {
                    lit.push((f64::from(s.p[0]), f64::from(s.p[2])));
                    is_lit[by] = true;
                }
            }
            None => {
                let q = d.trajectory.at_clamped(f.step);
                missing.push((q.x, q.z));
            }
        }
    }
    for (i, s) in f.drones.iter().enumerate() {
        if !is_lit[i] && s.status != status::DOWN {
            dark.push((f64::from(s.p[0]), f64::from(s.p[2])));
        }
    }
    MapPanel {
        title: format!(
            "{name} (t = {:.1} s): {} lit, {} missing, rms {:.0} mm",
            f64::from(f.step) * show.dt(),
            lit.len(),
            e.missing,
            e.rms_m * 1e3
        ),
        x_label: "x (m)".into(),
        y_label: "z (m)".into(),
        x_range: (stage.min().x, stage.max().x),
        y_range: (stage.min().z, stage.max().z),
        cells: Vec::new(),
        heat_label: String::new(),
        layers: vec![
            Layer {
                label: "dark (LEDs off)".into(),
                color: RGBColor(170, 170, 170),
                alpha: 0.6,
                mark: Mark::Dot(2),
                points: vec![dark],
            },
            Layer {
                label: "lit drone".into(),
                color: PALETTE[0],
                alpha: 0.9,
                mark: Mark::Dot(2),
                points: vec![lit],
            },
            Layer {
                label: "missing slot".into(),
                color: PALETTE[3],
                alpha: 1.0,
                mark: Mark::Cross(4),
                points: vec![missing],
            },
        ],
    }
}

/// The phases of the incident on the bus clock, seconds from the first detection.
fn timeline(run: &Run, lat: &Latency, t_end_step: Option<u32>, series: &[FormationError]) -> Vec<Span> {
    let rec = &run.record;
    let Some((first, _)) = rec.incidents.first() else {
        return Vec::new();
    };
    let det = first.detected_ns as f64 / 1e9;
    let at = |ns: u64| ns as f64 / 1e9 - det;
    let mut spans = Vec::new();
    if let Some(ms) = lat.onset_to_detect {
        spans.push(Span {
            name: "failure → detect".into(),
            start: -ms / 1e3,
            end: 0.0,
            note: format!("{ms:.0} ms"),
        });
    }
    for (name, v) in [
        ("predict (rollouts)", lat.detect_to_rollouts),
        ("fuse (occupancy)", lat.detect_to_occupancy),
        ("plan (first)", lat.detect_to_plan),
    ] {
        if let Some(ms) = v {
            spans.push(Span {
                name: name.into(),
                start: 0.0,
                end: ms / 1e3,
                note: format!("{ms:.0} ms after detection"),
            });
        }
    }
    if let (Some(a), Some(b)) = (rec.plans.first(), rec.plans.last()) {
        spans.push(Span {
            name: "re-plans (cascade)".into(),
            start: at(a.recv_ns),
            end: at(b.recv_ns),
            note: format!("{} plans for {} incidents", rec.plans.len(), rec.incidents.len()),
        });
    }
    let frame_time = |step: u32| rec.frames.iter().find(|f| f.step >= step).map(|f| at(f.recv_ns));
    if let (Some(te), Some(p)) = (t_end_step, rec.plans.first())
        && let Some(t) = frame_time(te)
    {
        // The first recovery comes once every mover is parked (around the fallen drones
        // still in the air), or at t_end.
        let first = rec.recoveries.first();
        let parked = first.map_or(t, |r| at(r.recv_ns).min(t));
        spans.push(Span {
            name: "park (until the recovery)".into(),
            start: at(p.recv_ns),
            end: parked.max(at(p.recv_ns)),
            note: format!("t_end at show time {:.1} s", f64::from(te) * run.show.dt()),
        });
        if let (Some(r0), Some(r)) = (first, rec.recoveries.last()) {
            let done = rec
                .frames
                .iter()
                .zip(series)
                .filter(|(f, _)| f.recv_ns >= r.recv_ns)
                .min_by_key(|(_, e)| e.missing)
                .map(|(f, e)| (at(f.recv_ns), e.missing));
            if let Some((end, missing)) = done {
                spans.push(Span {
                    name: "recover (spares fly in)".into(),
                    start: at(r0.recv_ns),
                    end: end.max(at(r0.recv_ns)),
                    note: format!(
                        "{} recovery plan{}, the first at show time {:.1} s; {missing} slots still missing",
                        rec.recoveries.len(),
                        if rec.recoveries.len() == 1 { "" } else { "s" },
                        f64::from(r0.header.t0_step) * run.show.dt()
                    ),
                });
            }
        }
    }
    spans
}

fn leaves(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&p, x, out);
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                leaves(&format!("{prefix}.{i}"), x, out);
            }
        }
        serde_json::Value::String(s) => out.push((prefix.to_string(), s.clone())),
        other => out.push((prefix.to_string(), other.to_string())),
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The HTML report: headline, every summary value (`data-key` = its JSON path, text = its
/// JSON value), the figures embedded as data URIs.
pub fn html(s: &Summary, out: &Path) -> Result<String> {
    let v = serde_json::to_value(s)?;
    let mut rows = Vec::new();
    leaves("", &v, &mut rows);
    let cell = |k: &str| -> String {
        let val = rows
            .iter()
            .find(|(p, _)| p == k)
            .map_or("null".to_string(), |(_, x)| x.clone());
        format!("<b data-key=\"{}\">{}</b>", esc(k), esc(&val))
    };
    let mut h = String::new();
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>ShowGuard demo report</title>\n");
    h.push_str("<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}img{max-width:100%;border:1px solid #ddd;margin:8px 0}.big{font-size:1.3em}</style></head><body>\n");
    h.push_str("<h1>ShowGuard demo</h1>\n");
    h.push_str(&format!(
        "<p class=\"big\">Show <i>{}</i>: {} drones + {} hidden spares; {} drones failed (clustered, mixed modes), seed {}, fleet source {}.</p>\n",
        esc(&s.show), s.drones, s.spares, s.fallen, s.seed, esc(&format!("{:?}", s.source).to_lowercase())
    ));
    h.push_str(&format!(
        "<p class=\"big\">Secondary hits with ShowGuard: {} &nbsp;·&nbsp; without (do-nothing): {} &nbsp;·&nbsp; ratio {}. Cascade failures: {} vs {}.</p>\n",
        cell("showguard.secondary_hits"),
        cell("do_nothing.secondary_hits"),
        cell("hits_vs_do_nothing"),
        cell("showguard.cascades"),
        cell("do_nothing.cascades")
    ));
    h.push_str(&format!(
        "<p>First detection to first plan: {} ms (all plans: p50 {} ms, max {} ms). {} incidents, {} plans ({} out after the fleet had passed their start), {} recovery plans; {} drones moved. Slots missing at t_end: {}, when the recovery starts: {}, after recovery: {} (refilled {}). Complete: {}.</p>\n",
        cell("latency_ms.detect_to_plan"),
        cell("latency_ms.detect_to_plan_p50"),
        cell("latency_ms.detect_to_plan_max"),
        cell("incidents"),
        cell("plans"),
        cell("plans_late"),
        cell("recoveries"),
        cell("moved_drones"),
        cell("formation.missing_at_t_end"),
        cell("formation.missing_at_recovery"),
        cell("formation.missing_after"),
        cell("formation.refilled"),
        cell("complete")
    ));
    for (f, caption) in [
        (
            "hits.png",
            "Secondary hits and cascade failures of the same incident, with and without ShowGuard (simulator ground truth).",
        ),
        (
            "timeline.png",
            "The incident on the bus clock: detection, prediction, fusion, planning, parking until t_end, recovery.",
        ),
        (
            "occupancy.png",
            "Predicted occupancy (Pr of a hit, max over the hidden axis) at three steps, top and side views, with the fleet.",
        ),
        (
            "paths.png",
            "The last plan's evacuation and detour paths over its hit zone, and the parking points.",
        ),
        (
            "formation.png",
            "The picture (front view): before the incident, at t_end, after recovery; missing slots over time.",
        ),
    ] {
        if !s.figures.iter().any(|x| x == f) {
            continue;
        }
        let bytes = std::fs::read(out.join(f)).with_context(|| format!("reading {f}"))?;
        let b64 = base64::engine::general_purpose::STANDARD.encode(bytes);
        h.push_str(&format!(
            "<h2>{}</h2><p>{}</p><img alt=\"{}\" src=\"data:image/png;base64,{b64}\">\n",
            esc(f),
            esc(caption),
            esc(f)
        ));
    }
    h.push_str("<h2>Every figure (summary.json)</h2>\n<table><tr><th>key</th><th>value</th></tr>\n");
    for (k, val) in &rows {
        h.push_str(&format!(
            "<tr><td>{}</td><td data-key=\"{}\">{}</td></tr>\n",
            esc(k),
            esc(k),
            esc(val)
        ));
    }
    h.push_str("</table>\n</body></html>\n");
    Ok(h)
}

/// The readable headline of a demo run.
pub fn table(s: &Summary, out: &Path) -> String {
    let opt = |x: Option<f64>| x.map_or("–".to_string(), |v| format!("{v:.1}"));
    let mut t = String::new();
    t.push_str(&format!(
        "ShowGuard demo: {} ({} drones + {} spares), {} fallen, seed {}, source {:?}\n",
        s.show, s.drones, s.spares, s.fallen, s.seed, s.source
    ));
    t.push_str(&format!(
        "  secondary hits   ShowGuard {:>5}   do-nothing {:>5}   ratio {}\n",
        s.showguard.secondary_hits,
        s.do_nothing.secondary_hits,
        s.hits_vs_do_nothing
            .map_or("–".into(), |r| format!("{:.1} %", r * 100.0))
    ));
    t.push_str(&format!(
        "  cascades         ShowGuard {:>5}   do-nothing {:>5}\n",
        s.showguard.cascades, s.do_nothing.cascades
    ));
    t.push_str(&format!(
        "  incidents {}, plans {} (collision-free {}, valid {}, out after their start {}), recoveries {}, moved drones {}\n",
        s.incidents,
        s.plans,
        s.plans_collision_free,
        s.plans_valid,
        s.plans_late,
        s.recoveries,
        s.moved_drones
    ));
    t.push_str(&format!(
        "  detect → rollouts {} ms, → occupancy {} ms, → plan {} ms (p50 {} / max {} ms); onset → detect {} ms\n",
        opt(s.latency_ms.detect_to_rollouts),
        opt(s.latency_ms.detect_to_occupancy),
        opt(s.latency_ms.detect_to_plan),
        opt(s.latency_ms.detect_to_plan_p50),
        opt(s.latency_ms.detect_to_plan_max),
        opt(s.latency_ms.onset_to_detect)
    ));
    t.push_str(&format!(
        "  slots missing: before {}, at t_end {}, when the recovery starts {}, after {} (refilled {}, in {} s); rms {:.0} mm after\n",
        s.formation.missing_before,
        s.formation.missing_at_t_end,
        s.formation.missing_at_recovery,
        s.formation.missing_after,
        s.formation.refilled,
        opt(s.formation.recovery_s),
        s.formation.rms_mm_after
    ));
    t.push_str(&format!(
        "  flight {:.1} s, demo {:.1} s ({})\n  report: {}\n",
        s.flight_s,
        s.wall_s,
        s.stop_reason,
        out.join("report.html").display()
    ));
    t
}
