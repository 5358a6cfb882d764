//! The messages the stage processes exchange over iceoryx2, and the services that carry
//! them.
//!
//! Topics live in a namespace, `<ns>/<topic>` (`ns` from `$SHOWGUARD_NAMESPACE`, default
//! `showguard`). Every topic is a publish-subscribe service whose sample is a `#[repr(C)]` **user header**
//! (counts, ids, the grid it refers to) followed by a **slice** of fixed-layout items, so a
//! sample is exactly as large as its content and the capacity is set from the config
//! ([`Capacity`]). Each topic has a companion event service (`<topic>/ev`) whose
//! notification wakes the subscribers' WaitSets: stages never poll.
//!
//! Every header carries the incident id and the sequence number of the sample it answers
//! (`answers_seq`), so a stage can tell lost, duplicated or stale samples apart. Samples are
//! kept in the service history (the last one), so a restarted stage finds the latest input
//! and can finish an incident that was in flight when it died.
//!
//! | topic | header | item | publisher → subscribers |
//! |---|---|---|---|
//! | `<ns>/fleet` | [`FleetHeader`] | [`DroneSample`] | telemetry → everyone |
//! | `<ns>/incident` | [`IncidentHeader`] | [`WindowSample`] | telemetry → predictor |
//! | `<ns>/rollouts` | [`RolloutHeader`] | [`RolloutPoint`] | predictor → fusion, recovery |
//! | `<ns>/occupancy` | [`OccupancyHeader`] | [`OccupancyItem`] | fusion → planner |
//! | `<ns>/plan` | [`PlanHeader`] | [`PlanPoint`] | planner → recovery, telemetry |
//! | `<ns>/recovery` | [`PlanHeader`] | [`PlanPoint`] | recovery → telemetry |

use crate::grid::Grid;
use iceoryx2::prelude::*;

/// Capacities of the slices, from the config (defaults: 2,048 drones, 128 fallen, 256
/// rollouts, 600 steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Capacity {
    /// Drones in a fleet snapshot.
    pub max_drones: usize,
    /// Fallen drones in an incident.
    pub max_fallen: usize,
    /// Rollouts per fallen drone.
    pub max_rollouts: usize,
    /// Steps per rollout or plan.
    pub max_steps: usize,
}

impl Default for Capacity {
    fn default() -> Self {
        Self {
            max_drones: 2048,
            max_fallen: 128,
            max_rollouts: 256,
            max_steps: 600,
        }
    }
}

/// The largest number of fallen drones a header can name.
pub const MAX_FALLEN: usize = 128;

/// Identifies the grid tile keys refer to, so a stage with another grid rejects a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct GridTag {
    /// Cells along x, y, z.
    pub dims: [u32; 3],
    /// Cell edge, micrometres.
    pub cell_um: u32,
    /// Time step, microseconds.
    pub dt_us: u32,
    /// Stage min corner, millimetres.
    pub origin_mm: [i32; 3],
}

impl GridTag {
    /// The tag of a grid.
    pub fn of(grid: &Grid) -> Self {
        let o = grid.stage().min();
        Self {
            dims: grid.dims(),
            cell_um: (grid.spec().cell * 1e6).round() as u32,
            dt_us: (grid.spec().dt * 1e6).round() as u32,
            origin_mm: [o.x, o.y, o.z].map(|v| (v * 1e3).round() as i32),
        }
    }
}

/// Drone status in a fleet snapshot.
pub mod status {
    /// Flying the show.
    pub const ACTIVE: u8 = 0;
    /// Detected as failed.
    pub const FAILED: u8 = 1;
    /// On the ground or gone.
    pub const DOWN: u8 = 2;
    /// Flying a ShowGuard plan (evacuated, detoured, parked or recovering).
    pub const PLANNED: u8 = 3;
}

/// Header of a fleet snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct FleetHeader {
    /// Snapshot sequence number (per telemetry run).
    pub seq: u64,
    /// Show step of the poses.
    pub step: u32,
    /// Number of drones (items).
    pub drones: u32,
    /// Monotonic publication time, ns (CLOCK_MONOTONIC).
    pub stamp_ns: u64,
    /// The wind reading (east, north), m/s: as in [`IncidentHeader::wind`].
    pub wind: [f32; 2],
}

/// One drone in a fleet snapshot (as reported: noisy, delayed).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct DroneSample {
    /// Position, m.
    pub p: [f32; 3],
    /// Velocity, m/s.
    pub v: [f32; 3],
    /// One of [`status`].
    pub status: u8,
    /// 1 for a hidden spare.
    pub hidden: u8,
    /// Padding.
    pub _pad: [u8; 2],
}

/// Header of an incident: fallen drones detected at one step.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct IncidentHeader {
    /// Incident id (unique per telemetry run epoch).
    pub incident_id: u64,
    /// Sequence number of this sample.
    pub seq: u64,
    /// The fleet snapshot it was cut from.
    pub answers_seq: u64,
    /// Step of detection (t0).
    pub t0_step: u32,
    /// Number of fallen drones.
    pub n_fallen: u32,
    /// The fallen drones (first `n_fallen` entries).
    pub fallen: [u32; MAX_FALLEN],
    /// Steps per window.
    pub window: u32,
    /// The run of the show the incident belongs to: the simulated episode's seed with
    /// `pipeline.source = "sim"` (a new one each time the show starts again), 0 for a
    /// real show. Stages that keep state across the incidents of a show reset it when this
    /// changes.
    pub episode: u32,
    /// Monotonic publication time, ns.
    pub stamp_ns: u64,
    /// Monotonic time of detection, ns (for end-to-end latency).
    pub detected_ns: u64,
    /// Why each fallen drone was detected (entry `i` for `fallen[i]`), one of [`reason`].
    pub reasons: [u8; MAX_FALLEN],
    /// The launch point of each fallen drone (entry `i` for `fallen[i]`), m: where a
    /// return-to-launch flies, from the show. The predictor stage passes it on as
    /// `FallenInput::home`.
    pub homes: [[f32; 3]; MAX_FALLEN],
    /// The mean wind at the show (east, north), m/s, as the base station reads it (the
    /// fleet's fresh WIND reports, else `telemetry.wind`; the simulator's reading with
    /// `pipeline.source = "sim"`): the predictor stage passes it on as `FallenInput::wind`.
    pub wind: [f32; 2],
}

/// Detection reasons of the fallen drones of an incident ([`IncidentHeader::reasons`]).
pub mod reason {
    /// Unknown (an older telemetry stage).
    pub const UNKNOWN: u8 = 0;
    /// The simulator's own failure detection (`pipeline.source = "sim"`).
    pub const SIM: u8 = 1;
    /// HEARTBEAT: the flight mode switched to a failsafe mode (LAND, RTL, SMART_RTL).
    pub const MODE: u8 = 2;
    /// HEARTBEAT: disarmed (motors stopped) while in flight.
    pub const DISARM: u8 = 3;
    /// HEARTBEAT: system_status CRITICAL or EMERGENCY.
    pub const STATUS: u8 = 4;
    /// Reported position farther from the show plan than the threshold.
    pub const DEVIATION: u8 = 5;
    /// Vertical acceleration near −g (motors stopped, falling).
    pub const FREEFALL: u8 = 6;
    /// No message for longer than the silence timeout.
    pub const SILENCE: u8 = 7;

    /// The name of a reason code (`mode`, `disarm`, …; `unknown` for others).
    pub fn name(code: u8) -> &'static str {
        match code {
            SIM => "sim",
            MODE => "mode",
            DISARM => "disarm",
            STATUS => "status",
            DEVIATION => "deviation",
            FREEFALL => "freefall",
            SILENCE => "silence",
            _ => "unknown",
        }
    }
}

impl Default for IncidentHeader {
    fn default() -> Self {
        Self {
            incident_id: 0,
            seq: 0,
            answers_seq: 0,
            t0_step: 0,
            n_fallen: 0,
            fallen: [0; MAX_FALLEN],
            window: 0,
            episode: 0,
            stamp_ns: 0,
            detected_ns: 0,
            reasons: [reason::UNKNOWN; MAX_FALLEN],
            homes: [[0.0; 3]; MAX_FALLEN],
            wind: [0.0; 2],
        }
    }
}

impl IncidentHeader {
    /// Sets entry `i` of the fallen drones: `drone` of `show`, detected for `why` (one of
    /// [`reason`]), with its launch point from the show (the origin for an id the show does
    /// not have). Entries past [`MAX_FALLEN`] are ignored.
    pub fn set_fallen(&mut self, i: usize, show: &crate::Show, drone: crate::DroneId, why: u8) {
        if i >= MAX_FALLEN {
            return;
        }
        self.fallen[i] = drone.0;
        self.reasons[i] = why;
        self.homes[i] = show
            .drones()
            .get(drone.0 as usize)
            .map_or([0.0; 3], |d| d.home().map(|c| c as f32).into());
    }
}

/// One reported pose of a window: of fallen drone `owner` itself (`drone == owner`) or of
/// one of its neighbours.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct WindowSample {
    /// The fallen drone the window belongs to.
    pub owner: u32,
    /// The drone of this pose.
    pub drone: u32,
    /// Step of the pose.
    pub step: u32,
    /// Padding.
    pub _pad: u32,
    /// Position, m.
    pub p: [f32; 3],
    /// Velocity, m/s.
    pub v: [f32; 3],
}

/// Header of the rollouts of an incident.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct RolloutHeader {
    /// Incident id.
    pub incident_id: u64,
    /// The oldest incident this sample also answers: a stage that finds several incidents
    /// pending answers only the newest (it holds every failed drone still in the air) and
    /// covers the others, so each incident id is answered exactly once.
    pub first_incident_id: u64,
    /// Sequence number of this sample.
    pub seq: u64,
    /// The incident sample it answers.
    pub answers_seq: u64,
    /// Step of detection of the incident (t0).
    pub t0_step: u32,
    /// Number of fallen drones.
    pub n_fallen: u32,
    /// Rollouts per fallen drone.
    pub n_rollouts: u32,
    /// Points per rollout.
    pub n_steps: u32,
    /// The incident's [`IncidentHeader::episode`].
    pub episode: u32,
    /// Padding.
    pub _pad: u32,
    /// The fallen drones, in item order.
    pub fallen: [u32; MAX_FALLEN],
    /// Step of each fallen drone's first rollout point (entry `i` for `fallen[i]`): a
    /// drone predicted at an earlier detection keeps its rollouts (and start step), only
    /// newly detected drones are predicted.
    pub start_steps: [u32; MAX_FALLEN],
    /// Monotonic publication time, ns.
    pub stamp_ns: u64,
    /// Detection time carried from the incident, ns.
    pub detected_ns: u64,
    /// Transport time accumulated along the chain up to this stage\'s receipt of its input,
    /// ns: the sum over hops of (receipt − upstream publication), so that stage compute and
    /// transport are told apart.
    pub transit_ns: u64,
}

impl Default for RolloutHeader {
    fn default() -> Self {
        Self {
            incident_id: 0,
            first_incident_id: 0,
            seq: 0,
            answers_seq: 0,
            t0_step: 0,
            n_fallen: 0,
            n_rollouts: 0,
            n_steps: 0,
            episode: 0,
            _pad: 0,
            fallen: [0; MAX_FALLEN],
            start_steps: [0; MAX_FALLEN],
            stamp_ns: 0,
            detected_ns: 0,
            transit_ns: 0,
        }
    }
}

/// One rollout point; items are ordered `[fallen][rollout][step]`.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct RolloutPoint {
    /// Position, m.
    pub p: [f32; 3],
}

/// Header of the fused occupancy of an incident.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct OccupancyHeader {
    /// Incident id.
    pub incident_id: u64,
    /// The oldest incident this sample also answers: a stage that finds several incidents
    /// pending answers only the newest (it holds every failed drone still in the air) and
    /// covers the others, so each incident id is answered exactly once.
    pub first_incident_id: u64,
    /// Sequence number of this sample.
    pub seq: u64,
    /// The rollouts sample it answers.
    pub answers_seq: u64,
    /// The grid of the tile and cell keys.
    pub grid: GridTag,
    /// Step of the incident.
    pub t0_step: u32,
    /// Last step with Pr > 0.
    pub t_end_step: u32,
    /// Tiles with a probability (items of kind [`OccupancyItem::TILE`]).
    pub n_tiles: u32,
    /// Blocked parking cells (items of kind [`OccupancyItem::BLOCKED`]).
    pub n_blocked: u32,
    /// Lowest cell layer of the parking band.
    pub band_k_lo: u32,
    /// Highest cell layer of the parking band.
    pub band_k_hi: u32,
    /// Number of fallen drones.
    pub n_fallen: u32,
    /// The incident's [`IncidentHeader::episode`].
    pub episode: u32,
    /// The fallen drones.
    pub fallen: [u32; MAX_FALLEN],
    /// Monotonic publication time, ns.
    pub stamp_ns: u64,
    /// Detection time carried from the incident, ns.
    pub detected_ns: u64,
    /// Transport time accumulated along the chain up to this stage\'s receipt of its input,
    /// ns: the sum over hops of (receipt − upstream publication), so that stage compute and
    /// transport are told apart.
    pub transit_ns: u64,
    /// The hit zone is the tiles with `Pr` above this (`fusion.hit_threshold` of the fusion
    /// stage that drew the parking space): the planner rebuilds the zone from the message
    /// alone, whatever its own configuration says.
    pub hit_threshold: f64,
}

impl Default for OccupancyHeader {
    fn default() -> Self {
        Self {
            incident_id: 0,
            first_incident_id: 0,
            seq: 0,
            answers_seq: 0,
            grid: GridTag::default(),
            t0_step: 0,
            t_end_step: 0,
            n_tiles: 0,
            n_blocked: 0,
            band_k_lo: 0,
            band_k_hi: 0,
            n_fallen: 0,
            episode: 0,
            fallen: [0; MAX_FALLEN],
            stamp_ns: 0,
            detected_ns: 0,
            transit_ns: 0,
            hit_threshold: 0.0,
        }
    }
}

/// A tile with its combined probability, or a blocked parking cell.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct OccupancyItem {
    /// Tile key (kind TILE) or cell key (kind BLOCKED).
    pub key: u64,
    /// Probability (TILE) or 0.
    pub pr: f32,
    /// [`OccupancyItem::TILE`] or [`OccupancyItem::BLOCKED`].
    pub kind: u32,
}

impl OccupancyItem {
    /// A tile of the occupancy.
    pub const TILE: u32 = 0;
    /// A cell of the parking band that is not parking space.
    pub const BLOCKED: u32 = 1;
}

/// Header of a formation plan (planner) or a recovery plan (recovery).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct PlanHeader {
    /// Incident id.
    pub incident_id: u64,
    /// The oldest incident this sample also answers: a stage that finds several incidents
    /// pending answers only the newest (it holds every failed drone still in the air) and
    /// covers the others, so each incident id is answered exactly once.
    pub first_incident_id: u64,
    /// Sequence number of this sample.
    pub seq: u64,
    /// The sample it answers (occupancy for a plan, plan for a recovery plan).
    pub answers_seq: u64,
    /// First step of the plans.
    pub t0_step: u32,
    /// End of the incident (every mover parked).
    pub t_end_step: u32,
    /// Drones with a plan.
    pub n_drones: u32,
    /// Points (items).
    pub n_points: u32,
    /// 1 when the whole formation passed the collision check.
    pub collision_free: u8,
    /// 1 when collision-free and every mover has a plan.
    pub valid: u8,
    /// 1 on a recovery plan made before `t_end` (every mover parked, around the fallen
    /// drones still in the air): it does not answer the incident; the plan at `t_end`
    /// does. 0 on every other plan.
    pub early: u8,
    /// Padding.
    pub _pad: u8,
    /// Movers without a plan (left on the show trajectory) / vacancies left unfilled.
    pub n_unplaced: u32,
    /// Number of fallen drones.
    pub n_fallen: u32,
    /// The incident's [`IncidentHeader::episode`] (the recovery stage forgets the parked
    /// drones of another one).
    pub episode: u32,
    /// The fallen drones.
    pub fallen: [u32; MAX_FALLEN],
    /// Monotonic publication time, ns.
    pub stamp_ns: u64,
    /// Detection time carried from the incident, ns.
    pub detected_ns: u64,
    /// Transport time accumulated along the chain up to this stage\'s receipt of its input,
    /// ns: the sum over hops of (receipt − upstream publication), so that stage compute and
    /// transport are told apart.
    pub transit_ns: u64,
}

impl Default for PlanHeader {
    fn default() -> Self {
        Self {
            incident_id: 0,
            first_incident_id: 0,
            seq: 0,
            answers_seq: 0,
            t0_step: 0,
            t_end_step: 0,
            n_drones: 0,
            n_points: 0,
            collision_free: 0,
            valid: 0,
            early: 0,
            _pad: 0,
            n_unplaced: 0,
            n_fallen: 0,
            episode: 0,
            fallen: [0; MAX_FALLEN],
            stamp_ns: 0,
            detected_ns: 0,
            transit_ns: 0,
        }
    }
}

/// Plans of a message as `(drone, trajectory)` pairs, in item order; points of one drone
/// must be consecutive steps.
pub fn plans_of(items: &[PlanPoint]) -> Vec<(u32, crate::Trajectory)> {
    let mut out: Vec<(u32, crate::Trajectory)> = Vec::new();
    let mut i = 0;
    while i < items.len() {
        let d = items[i].drone;
        let start = items[i].step;
        let mut pts = Vec::new();
        while i < items.len() && items[i].drone == d {
            pts.push(nalgebra::Point3::from(items[i].p.map(f64::from)));
            i += 1;
        }
        if let Ok(t) = crate::Trajectory::new(start, pts) {
            out.push((d, t));
        }
    }
    out
}

/// The items of a formation plan.
pub fn plan_points(plan: &crate::plan::FormationPlan) -> Vec<PlanPoint> {
    let mut out = vec![PlanPoint::default(); plan_point_count(plan)];
    write_plan_points(plan, &mut out);
    out
}

/// Number of [`PlanPoint`]s of `plan`.
pub fn plan_point_count(plan: &crate::plan::FormationPlan) -> usize {
    plan.plans.iter().map(|p| p.trajectory.points().len()).sum()
}

/// Writes `plan`'s points into `out` (of [`plan_point_count`] items, e.g. a loaned
/// shared-memory sample), in the order of [`plan_points`].
pub fn write_plan_points(plan: &crate::plan::FormationPlan, out: &mut [PlanPoint]) {
    let points = plan.plans.iter().flat_map(|p| {
        let s0 = p.trajectory.start_step();
        p.trajectory
            .points()
            .iter()
            .enumerate()
            .map(move |(k, q)| PlanPoint {
                drone: p.drone.0,
                step: s0 + k as u32,
                p: [q.x as f32, q.y as f32, q.z as f32],
                _pad: 0,
            })
    });
    for (slot, q) in out.iter_mut().zip(points) {
        *slot = q;
    }
}

/// One point of a drone's plan.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct PlanPoint {
    /// The drone.
    pub drone: u32,
    /// The step.
    pub step: u32,
    /// Position, m.
    pub p: [f32; 3],
    /// Padding.
    pub _pad: u32,
}

/// Names of the topics, below the bus namespace (see [`Bus::new`]).
pub mod topic {
    /// Fleet snapshots.
    pub const FLEET: &str = "fleet";
    /// Incidents.
    pub const INCIDENT: &str = "incident";
    /// Rollouts.
    pub const ROLLOUTS: &str = "rollouts";
    /// Occupancy.
    pub const OCCUPANCY: &str = "occupancy";
    /// Formation plans.
    pub const PLAN: &str = "plan";
    /// Recovery plans.
    pub const RECOVERY: &str = "recovery";
}

/// Environment variable naming the bus namespace (default `showguard`), so that two
/// pipelines (e.g. in tests) can run side by side on one machine.
pub const NAMESPACE_ENV: &str = "SHOWGUARD_NAMESPACE";

/// Errors of the IPC layer.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {what} on {topic}: {message}")]
    Iceoryx {
        /// What was attempted.
        what: &'static str,
        /// The topic.
        topic: String,
        /// iceoryx2's error.
        message: String,
    },
    /// A sample larger than the configured capacity.
    #[error("{topic}: {len} items exceed the capacity of {cap}")]
    TooLarge {
        /// The topic.
        topic: String,
        /// Items in the sample.
        len: usize,
        /// The capacity.
        cap: usize,
    },
}

fn iox<E: std::fmt::Debug>(what: &'static str, topic: &str) -> impl FnOnce(E) -> IpcError {
    let topic = topic.to_string();
    move |e| IpcError::Iceoryx {
        what,
        topic,
        message: format!("{e:?}"),
    }
}

/// One process's endpoint on the bus: an iceoryx2 node and the namespace its topics live
/// in (`<namespace>/<topic>`).
pub struct Bus {
    node: Node<ipc::Service>,
    namespace: String,
}

/// Quality of service shared by every opener of a topic (the creator fixes it, so all
/// processes use these same values).
const HISTORY: usize = 1;
const BUFFER: usize = 16;
/// Samples a subscriber may hold at once (a stage holds its newest input while it
/// receives the next).
const MAX_BORROWED: usize = 4;
const MAX_PUBLISHERS: usize = 2;
const MAX_SUBSCRIBERS: usize = 8;
const MAX_NODES: usize = 16;

type PubSubFactory<H, T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [T], H>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

impl Bus {
    /// A node named after the stage, in the namespace of `$SHOWGUARD_NAMESPACE` (default
    /// `showguard`). Signal handling is left to iceoryx2's default: a SIGTERM or SIGINT ends
    /// the WaitSet loop with a termination request.
    pub fn new(stage: &str) -> Result<Self, IpcError> {
        let namespace = std::env::var(NAMESPACE_ENV)
            .ok()
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| "showguard".into());
        Self::with_namespace(stage, &namespace)
    }

    /// A node in an explicit namespace.
    pub fn with_namespace(stage: &str, namespace: &str) -> Result<Self, IpcError> {
        // iceoryx2 warns on every start that no config file was loaded; its defaults are
        // what ShowGuard wants. `IOX2_LOG_LEVEL` still overrides.
        set_log_level_from_env_or(LogLevel::Error);
        let name = NodeName::new(stage).map_err(iox("node name", stage))?;
        let node = NodeBuilder::new()
            .name(&name)
            .create::<ipc::Service>()
            .map_err(iox("node creation", stage))?;
        Ok(Self {
            node,
            namespace: namespace.to_string(),
        })
    }

    /// The iceoryx2 node.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The full service name of a topic.
    pub fn service_name(&self, topic: &str) -> String {
        format!("{}/{topic}", self.namespace)
    }

    fn pubsub<H, T>(&self, topic: &str) -> Result<PubSubFactory<H, T>, IpcError>
    where
        H: std::fmt::Debug + Default + Copy + ZeroCopySend + 'static,
        T: std::fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        let topic = &self.service_name(topic);
        let name = ServiceName::new(topic).map_err(iox("service name", topic))?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .history_size(HISTORY)
            .subscriber_max_buffer_size(BUFFER)
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(iox("open publish-subscribe service", topic))
    }

    fn event(&self, topic: &str) -> Result<EventFactory, IpcError> {
        let ev = format!("{}/ev", self.service_name(topic));
        let name = ServiceName::new(&ev).map_err(iox("service name", topic))?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(MAX_PUBLISHERS * 2)
            .max_listeners(MAX_SUBSCRIBERS * 2)
            .max_nodes(MAX_NODES * 2)
            .open_or_create()
            .map_err(iox("open event service", topic))
    }

    /// A publisher of `topic` for samples of up to `capacity` items.
    pub fn publisher<H, T>(&self, topic: &str, capacity: usize) -> Result<Pub<H, T>, IpcError>
    where
        H: std::fmt::Debug + Default + Copy + ZeroCopySend + 'static,
        T: std::fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        let svc = self.pubsub::<H, T>(topic)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(capacity.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox("create publisher", topic))?;
        let notifier = self
            .event(topic)?
            .notifier_builder()
            .create()
            .map_err(iox("create notifier", topic))?;
        Ok(Pub {
            publisher,
            notifier,
            topic: topic.to_string(),
            capacity,
        })
    }

    /// A subscriber of `topic`; it receives the last sample of the history at once.
    pub fn subscriber<H, T>(&self, topic: &str) -> Result<Sub<H, T>, IpcError>
    where
        H: std::fmt::Debug + Default + Copy + ZeroCopySend + 'static,
        T: std::fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        let svc = self.pubsub::<H, T>(topic)?;
        let subscriber = svc
            .subscriber_builder()
            .create()
            .map_err(iox("create subscriber", topic))?;
        let listener = self
            .event(topic)?
            .listener_builder()
            .create()
            .map_err(iox("create listener", topic))?;
        Ok(Sub {
            subscriber,
            listener,
            topic: topic.to_string(),
        })
    }
}

/// The sending end of a topic.
pub struct Pub<H: std::fmt::Debug + ZeroCopySend + 'static, T: std::fmt::Debug + ZeroCopySend + 'static> {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [T], H>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    topic: String,
    capacity: usize,
}

impl<H, T> Pub<H, T>
where
    H: std::fmt::Debug + Default + Copy + ZeroCopySend + 'static,
    T: std::fmt::Debug + Copy + ZeroCopySend + 'static,
{
    /// Sends one sample (header + items) and wakes the subscribers; returns how many
    /// subscribers received it.
    pub fn send(&self, header: &H, items: &[T]) -> Result<usize, IpcError> {
        if items.len() > self.capacity {
            return Err(IpcError::TooLarge {
                topic: self.topic.clone(),
                len: items.len(),
                cap: self.capacity,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(items.len())
            .map_err(iox("loan", &self.topic))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(items);
        let n = sample.send().map_err(iox("send", &self.topic))?;
        self.notifier.notify().map_err(iox("notify", &self.topic))?;
        Ok(n)
    }

    /// Sends one sample of `len` items produced in place in shared memory (zero-copy):
    /// `fill` gets the default-initialised items to write and returns the header, which it
    /// should stamp last; then the sample is sent and the subscribers woken.
    pub fn send_with(&self, len: usize, fill: impl FnOnce(&mut [T]) -> H) -> Result<usize, IpcError>
    where
        T: Default,
    {
        if len > self.capacity {
            return Err(IpcError::TooLarge {
                topic: self.topic.clone(),
                len,
                cap: self.capacity,
            });
        }
        let mut sample = self.publisher.loan_slice(len).map_err(iox("loan", &self.topic))?;
        let header = fill(sample.payload_mut());
        *sample.user_header_mut() = header;
        let n = sample.send().map_err(iox("send", &self.topic))?;
        self.notifier.notify().map_err(iox("notify", &self.topic))?;
        Ok(n)
    }

    /// Connects subscribers that joined since the last send and hands them the history
    /// (iceoryx2 does this on send or here); stages call it on their periodic tick so a
    /// restarted downstream stage gets the latest sample without waiting for a new one.
    pub fn refresh(&self) -> Result<(), IpcError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(iox("update connections", &self.topic))?;
        self.notifier.notify().map_err(iox("notify", &self.topic))?;
        Ok(())
    }
}

/// The receiving end of a topic.
pub struct Sub<H: std::fmt::Debug + ZeroCopySend + 'static, T: std::fmt::Debug + ZeroCopySend + 'static> {
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, [T], H>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    topic: String,
}

impl<H, T> Sub<H, T>
where
    H: std::fmt::Debug + Default + Copy + ZeroCopySend + 'static,
    T: std::fmt::Debug + Copy + ZeroCopySend + 'static,
{
    /// The event listener to attach to a WaitSet.
    pub fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        &self.listener
    }

    /// Blocks until a sample's event arrives or `timeout` passes; true when woken by one.
    /// The event is consumed; call [`Sub::take_all`] for the samples.
    pub fn wait(&self, timeout: std::time::Duration) -> Result<bool, IpcError> {
        let mut woken = false;
        self.listener
            .timed_wait(|_| woken = true, timeout)
            .map_err(iox("wait", &self.topic))?;
        Ok(woken)
    }

    /// Consumes pending wake-ups, then every pending sample: the headers of all of them,
    /// oldest first, and the newest left in place in shared memory (zero-copy; it holds its
    /// slot until it is dropped). Each older sample is released as soon as the next one
    /// is received, so a burst of any length borrows at most two slots at a time.
    pub fn take_newest_in_place(&self) -> Result<Newest<H, T>, IpcError> {
        self.listener.try_wait(|_| {}).map_err(iox("wait", &self.topic))?;
        let mut headers = Vec::new();
        let mut newest = None;
        while let Some(sample) = self.subscriber.receive().map_err(iox("receive", &self.topic))? {
            headers.push(*sample.user_header());
            newest = Some(Received { sample });
        }
        Ok((headers, newest))
    }

    /// Consumes pending wake-ups, then every pending sample; returns copies of them, oldest
    /// first. Samples are copied out so that no shared-memory slot stays borrowed.
    pub fn take_all(&self) -> Result<Vec<(H, Vec<T>)>, IpcError> {
        self.listener.try_wait(|_| {}).map_err(iox("wait", &self.topic))?;
        let mut out = Vec::new();
        while let Some(sample) = self.subscriber.receive().map_err(iox("receive", &self.topic))? {
            out.push((*sample.user_header(), sample.payload().to_vec()));
        }
        Ok(out)
    }
}

/// What [`Sub::take_newest_in_place`] returns: the headers of every pending sample, oldest
/// first, and the newest sample in place.
pub type Newest<H, T> = (Vec<H>, Option<Received<H, T>>);

/// A received sample read in place in shared memory: derefs to its items; the slot is
/// released when it is dropped.
pub struct Received<H: std::fmt::Debug + ZeroCopySend + 'static, T: std::fmt::Debug + ZeroCopySend + 'static>
{
    sample: iceoryx2::sample::Sample<ipc::Service, [T], H>,
}

impl<H, T> Received<H, T>
where
    H: std::fmt::Debug + Copy + ZeroCopySend + 'static,
    T: std::fmt::Debug + ZeroCopySend + 'static,
{
    /// The sample's header.
    pub fn header(&self) -> H {
        *self.sample.user_header()
    }
}

impl<H, T> std::ops::Deref for Received<H, T>
where
    H: std::fmt::Debug + ZeroCopySend + 'static,
    T: std::fmt::Debug + ZeroCopySend + 'static,
{
    type Target = [T];

    fn deref(&self) -> &[T] {
        self.sample.payload()
    }
}

impl<H, T> std::fmt::Debug for Received<H, T>
where
    H: std::fmt::Debug + ZeroCopySend + 'static,
    T: std::fmt::Debug + ZeroCopySend + 'static,
{
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Received")
            .field("header", self.sample.user_header())
            .field("items", &self.sample.payload().len())
            .finish()
    }
}

/// CLOCK_MONOTONIC in nanoseconds: comparable across the processes of one machine, so
/// stamps in headers give cross-stage latencies.
pub fn monotonic_ns() -> u64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC)
        .map(|t| {
            (t.tv_sec() as u64)
                .saturating_mul(1_000_000_000)
                .saturating_add(t.tv_nsec() as u64)
        })
        .unwrap_or(0)
}

/// CPU time of this process so far (every thread), ms; `None` where the clock cannot be
/// read. The benchmarks report it beside the wall clock.
pub fn process_cpu_ms() -> Option<f64> {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_PROCESS_CPUTIME_ID)
        .ok()
        .map(|t| t.tv_sec() as f64 * 1e3 + t.tv_nsec() as f64 / 1e6)
}

/// What [`remove_dead_nodes`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cleanup {
    /// Dead nodes whose stale resources were removed.
    pub removed: usize,
    /// Dead nodes that could not be cleaned (e.g. still locked).
    pub failed: usize,
}

/// Removes the shared-memory resources of dead iceoryx2 nodes (a crashed stage's publisher
/// slots, service files, segments), optionally only those named `name`. The supervisor
/// calls it before respawning a stage so that the new process never finds a stale slot.
pub fn remove_dead_nodes(name: Option<&str>) -> Result<Cleanup, IpcError> {
    use iceoryx2::node::NodeView;
    let mut out = Cleanup::default();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let matches =
                name.is_none_or(|n| view.details().as_ref().is_some_and(|d| d.name().as_str() == n));
            if matches {
                match view.try_remove_stale_resources() {
                    Ok(()) => out.removed += 1,
                    Err(_) => out.failed += 1,
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(iox("list nodes", "-"))?;
    Ok(out)
}
