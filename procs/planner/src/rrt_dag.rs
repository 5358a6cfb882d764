//! One drone's escape: an RRT random DAG in space-time and its safest parking path.
//!
//! Vertices are states `(position, velocity, step)` on layers one action apart
//! (`action_steps` grid steps, 0.5 s by default); the root is the drone's show state at
//! `t0`. Edges are one-action motions between layers, each a cubic Hermite segment — the
//! unique cubic with the two end positions and velocities — kept only when its speed stays
//! within the horizontal and vertical limits and its acceleration (linear along a cubic,
//! so largest at an end) within the acceleration limit, when it stays in the stage, and
//! when its swept body shares no tile with the reservation table.
//!
//! Growth is the RRT's (LaValle 1998): sample a point (biased towards parking cells near
//! the drone), take the nearest vertex, and extend it with a bounded acceleration towards
//! the sample, sometimes coming to rest; a vertex near a parking cell also tries a
//! one-action move to rest on that cell. Each new vertex is then joined by extra edges from
//! the nearby vertices of the layer before, which makes the tree a random DAG. Before the
//! random growth the DAG gets a few chains: braking towards the nearest parking cells and,
//! when re-planning a drone moving with its formation (which cannot stop where it is: the
//! drone behind flies on into that spot), sidesteps out of the picture at the formation's
//! velocity with a hard brake after each.
//!
//! An edge weighs `W = −log Psafe` of the tiles its body sweeps ([`RiskField`]; a tile
//! with `Pr = 1` weighs [`CERTAIN_TILE`], so a plan enters one only when every path the
//! DAG found does — a drone that a fall is certain to reach within its braking distance);
//! since
//! edges go from layer `l` to `l + 1`, one pass of relaxation in layer order gives every
//! vertex's shortest path `C`. The plan ends at the best **parking vertex**: at rest, its
//! body in the parking space, keeping the parking spacing from the drones already parked,
//! and free to hover there until the parking deadline without meeting a reserved body.
//! Its safety is `Psafe = e^(−C*)`.
//!
//! Growth stops early once the DAG holds a parking vertex whose path is safe enough
//! (`Psafe ≥ stop_at_psafe`, 0.999 by default): each vertex keeps the cost of the cheapest
//! path to it known when its edges were added, an upper bound of its `C`, so the stop
//! never accepts a path less safe than the bar. Most detour movers start far from the
//! falls: their goal chains already park at no risk, and the budget goes to the drones
//! that need it (the whole merge waits for each round's slowest drone).

use crate::reservation::Reservations;
use crate::risk::RiskField;
use crate::{MotionLimits, ParkStencil, parks_at, shell_cells};
use nalgebra::{Point3, Vector3};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use showguard_fusion::ParkingSpace;
use showguard_shared::Trajectory;
use showguard_shared::footprint::Body;
use showguard_shared::grid::Grid;
use showguard_shared::show::DroneId;

/// Knobs of the RRT-DAG.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RrtDagParams {
    /// Vertices per drone (first attempt; retries double it).
    pub vertex_budget: usize,
    /// Grid steps per action (one DAG layer).
    pub action_steps: u32,
    /// Share of samples drawn at parking cells near the drone.
    pub goal_bias: f64,
    /// Share of extensions that come to rest.
    pub stop_share: f64,
    /// Extra DAG edges tried per new vertex (from the nearest vertices of the layer before).
    pub dag_edges: usize,
    /// Parking cells sought around the drone.
    pub parking_candidates: usize,
    /// Horizontal reach of sampling and parking search around the drone, m.
    pub search_radius: f64,
    /// Growth stops once a parking path this safe is found (`Psafe ≥ stop_at_psafe`):
    /// no path can be safer than 1, and a further `1 − stop_at_psafe` is not worth the
    /// time the other drones wait for. 1 stops only at a path of no risk at all; above 1
    /// growth always spends the whole budget.
    pub stop_at_psafe: f64,
}

impl Default for RrtDagParams {
    fn default() -> Self {
        Self {
            vertex_budget: 250,
            action_steps: 5,
            goal_bias: 0.35,
            stop_share: 0.2,
            dag_edges: 3,
            parking_candidates: 12,
            search_radius: 40.0,
            stop_at_psafe: 0.999,
        }
    }
}

/// What a drone's planning needs to know about the incident.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// The grid.
    pub grid: &'a Grid,
    /// The drones' body.
    pub body: &'a Body,
    /// Tile weights.
    pub risk: &'a RiskField,
    /// Where drones may park.
    pub parking: &'a ParkingSpace,
    /// Motion limits and parking spacing.
    pub limits: &'a MotionLimits,
    /// Fixed bodies to avoid (the drones that keep flying, the plans already accepted).
    pub reserved: &'a [&'a Reservations],
    /// First step (the incident's `t0`).
    pub t0: u32,
    /// Movers must be parked by this step.
    pub park_by: u32,
    /// A parked drone must be free to hover until this step (≥ `park_by`): the drones
    /// that keep flying go on around it after the deadline.
    pub hold_until: u32,
}

/// Weight of a certain tile (`Pr = 1`): far above any path through uncertain tiles only (a
/// tile at `Pr = 0.999` weighs 6.9; a path sweeps a few hundred tiles).
pub const CERTAIN_TILE: f64 = 1e3;

/// A drone's planned escape.
#[derive(Debug, Clone, PartialEq)]
pub struct DronePath {
    /// The drone.
    pub drone: DroneId,
    /// From `t0` to the parking deadline.
    pub trajectory: Trajectory,
    /// `C* = −log Psafe` of the path's tiles.
    pub cost: f64,
    /// Where it parks.
    pub goal: Point3<f64>,
    /// Step at which it comes to rest there.
    pub parked_at: u32,
    /// Whether the spot is in the parking space; `false` for a fallback rest spot
    /// outside it, whose hover risk until the deadline is in `cost`.
    pub in_parking: bool,
    /// Vertices the DAG grew.
    pub vertices: usize,
    /// Edges the DAG kept.
    pub edges: usize,
}

impl DronePath {
    /// `Psafe = e^(−C*)`.
    pub fn psafe(&self) -> f64 {
        (-self.cost).exp()
    }
}

#[derive(Debug, Clone)]
struct Vertex {
    p: Point3<f64>,
    v: Vector3<f64>,
    layer: u32,
    /// Incoming edges `(from, weight)`.
    preds: Vec<(usize, f64)>,
}

/// Position and velocity at `tau ∈ [0, 1]` of the cubic Hermite segment of duration `t`.
fn hermite(
    p0: &Point3<f64>,
    v0: &Vector3<f64>,
    p1: &Point3<f64>,
    v1: &Vector3<f64>,
    t: f64,
    tau: f64,
) -> (Point3<f64>, Vector3<f64>) {
    let (t2, t3) = (tau * tau, tau * tau * tau);
    let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
    let h10 = t3 - 2.0 * t2 + tau;
    let h01 = -2.0 * t3 + 3.0 * t2;
    let h11 = t3 - t2;
    let p = Point3::from(p0.coords * h00 + v0 * (t * h10) + p1.coords * h01 + v1 * (t * h11));
    let d00 = 6.0 * t2 - 6.0 * tau;
    let d10 = 3.0 * t2 - 4.0 * tau + 1.0;
    let d01 = -6.0 * t2 + 6.0 * tau;
    let d11 = 3.0 * t2 - 2.0 * tau;
    let v = (p0.coords * d00 + p1.coords * d01) / t + v0 * d10 + v1 * d11;
    (p, v)
}

/// Whether the Hermite segment respects the limits: acceleration at both ends (it is
/// linear along a cubic), speed at five points with a small margin (it is quadratic).
fn feasible(
    p0: &Point3<f64>,
    v0: &Vector3<f64>,
    p1: &Point3<f64>,
    v1: &Vector3<f64>,
    t: f64,
    lim: &MotionLimits,
) -> bool {
    let d = p1 - p0;
    let a0 = (d * 6.0 - (v0 * 4.0 + v1 * 2.0) * t) / (t * t);
    let a1 = (-d * 6.0 + (v0 * 2.0 + v1 * 4.0) * t) / (t * t);
    if a0.norm() > lim.max_accel || a1.norm() > lim.max_accel {
        return false;
    }
    (0..=4).all(|i| {
        let (_, v) = hermite(p0, v0, p1, v1, t, f64::from(i) / 4.0);
        v.xy().norm() <= 0.97 * lim.max_speed_xy && v.z.abs() <= 0.97 * lim.max_speed_z
    })
}

/// The grid-step samples of an edge (both ends included).
fn edge_points(a: &Vertex, b: &Vertex, m: u32, dt: f64) -> Vec<Point3<f64>> {
    let t = f64::from(m) * dt;
    (0..=m)
        .map(|k| hermite(&a.p, &a.v, &b.p, &b.v, t, f64::from(k) / f64::from(m)).0)
        .collect()
}

impl Scene<'_> {
    /// The first other drone whose reserved body a body sweeping `a → b` during `step`
    /// meets, if any.
    fn conflicts(&self, me: DroneId, step: u32, a: &Point3<f64>, b: &Point3<f64>) -> Option<DroneId> {
        self.reserved.iter().find_map(|r| r.conflicts(me, step, a, b))
    }

    /// Weight of the edge through `pts` starting at `step`, or why it is refused: it
    /// leaves the stage, meets a reserved body or enters a tile with `Pr = 1`.
    fn edge_weight(
        &self,
        me: DroneId,
        step: u32,
        pts: &[Point3<f64>],
        buf: &mut Vec<showguard_shared::grid::CellKey>,
    ) -> Result<f64, Refusal> {
        if pts.iter().any(|p| !self.grid.stage().contains(p)) {
            return Err(Refusal::OffStage);
        }
        // A certain tile (Pr = 1: every rollout sweeps it) weighs CERTAIN_TILE, not +∞: a
        // drone a fall is predicted onto within its braking distance cannot avoid one any
        // more, and must still flee along the path that meets the fewest. Any path that
        // avoids them is cheaper than one that does not.
        let certain = CERTAIN_TILE;
        let mut w = 0.0;
        for (k, pair) in pts.windows(2).enumerate() {
            let s = step + k as u32;
            w += self.risk.segment_cost_capped(s, &pair[0], &pair[1], buf, certain);
            if !w.is_finite() {
                return Err(Refusal::Certain);
            }
            if let Some(other) = self.conflicts(me, s, &pair[0], &pair[1]) {
                return Err(Refusal::Reserved(other));
            }
        }
        Ok(w)
    }

    /// Whether a drone at rest at `p` from `step` may hover there until the deadline.
    fn can_hover(&self, me: DroneId, p: &Point3<f64>, step: u32) -> bool {
        parks_at(self.grid, self.body, self.parking, p) && self.hover_free(me, p, step)
    }

    /// Whether a drone at rest at `p` from `step` keeps the parking spacing and meets no
    /// reserved body until `hold_until`.
    fn hover_free(&self, me: DroneId, p: &Point3<f64>, step: u32) -> bool {
        self.reserved
            .iter()
            .all(|r| r.spacing_ok(p, self.limits.parking_spacing))
            && (step..=self.hold_until.max(self.park_by)).all(|s| self.conflicts(me, s, p, p).is_none())
    }

    /// The fallback of a mover whose DAG reached no parking vertex: it brakes at the
    /// acceleration limit from its state at `t0` (`p0`, `v0`) and holds still where it comes
    /// to rest ([`crate::brake_trajectory`]). Accepted only if that spot keeps the parking
    /// spacing and the drone can hover there until `hold_until`, and the braking path stays
    /// in the stage, meets no reserved body and enters no tile with `Pr = 1`; the spot need
    /// not be in the parking space (the plan carries its risk, `C` of the path's tiles).
    pub fn brake_in_place(&self, drone: DroneId, p0: Point3<f64>, v0: Vector3<f64>) -> Option<DronePath> {
        let dt = self.grid.spec().dt;
        let trajectory =
            crate::brake_trajectory(p0, v0, self.t0, self.park_by, dt, self.limits, None).ok()?;
        let pts = trajectory.points();
        let goal = *pts.last()?;
        let mut buf = Vec::new();
        let cost = self.edge_weight(drone, self.t0, pts, &mut buf).ok()?
            + self.rest_cost(drone, &goal, trajectory.end_step())?;
        if cost >= CERTAIN_TILE {
            return None;
        }
        let rest = pts
            .iter()
            .rposition(|p| (p - goal).norm() > 1e-9)
            .map_or(0, |i| i + 1);
        Some(DronePath {
            drone,
            cost,
            goal,
            parked_at: self.t0 + rest as u32,
            in_parking: false,
            trajectory,
            vertices: 0,
            edges: 0,
        })
    }

    /// `C` of hovering at `p` from `step` to the deadline (both included), for a rest spot
    /// outside the parking space: `None` unless a drone at rest there keeps the parking
    /// spacing and meets no reserved body until `hold_until`, and no hovered tile is
    /// certain.
    fn rest_cost(&self, me: DroneId, p: &Point3<f64>, step: u32) -> Option<f64> {
        if !self.hover_free(me, p, step) {
            return None;
        }
        let mut buf = Vec::new();
        let c: f64 = (step..=self.park_by.max(step))
            .map(|s| self.risk.segment_cost(s, p, p, &mut buf))
            .sum();
        (c < CERTAIN_TILE).then_some(c)
    }

    /// Parking cells near `start` (cell centres, nearest first), at most `n`.
    fn parking_candidates(&self, start: &Point3<f64>, n: usize, reach: f64) -> Vec<Point3<f64>> {
        let g = self.grid;
        let Ok(c) = g.cell_of(start) else {
            return Vec::new();
        };
        let e = g.spec().cell;
        // Scan shells of a 2-cell lattice: parking cells come in large free regions.
        let stride = 2i64;
        let max_r = ((reach / e) as i64 / stride).max(1);
        let stencil = ParkStencil::new(g, self.body);
        let mut out: Vec<(f64, Point3<f64>)> = Vec::new();
        for r in 0..=max_r {
            // Shell r holds nothing closer than (r - 1) lattice steps: stop once the n
            // nearest found so far are all within that.
            if out.len() >= n {
                out.sort_by(|a, b| a.0.total_cmp(&b.0));
                out.truncate(n);
                if out[n - 1].0 <= (r - 1) as f64 * stride as f64 * e {
                    break;
                }
            }
            for cell in shell_cells(g, c, r, stride) {
                if !stencil.parks_at_cell(g, self.body, self.parking, cell) {
                    continue;
                }
                let q = g.cell_center(cell);
                if self
                    .reserved
                    .iter()
                    .all(|r| r.spacing_ok(&q, self.limits.parking_spacing))
                {
                    out.push(((q - start).norm(), q));
                }
            }
        }
        out.sort_by(|a, b| a.0.total_cmp(&b.0));
        out.truncate(n);
        out.into_iter().map(|(_, q)| q).collect()
    }
}

/// The DAG under construction.
/// Why an action was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Refusal {
    /// A sample leaves the stage.
    OffStage,
    /// It sweeps a tile of infinite weight.
    Certain,
    /// It meets this drone's reserved body.
    Reserved(DroneId),
    /// No action within the speed and acceleration limits leads there.
    Infeasible,
}

/// The actions a DAG's growth refused, by reason: what a drone that reached no parking
/// vertex reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Refusals {
    /// Actions that met a reserved body.
    pub reserved: usize,
    /// The drone whose reserved body they met most often, and how often.
    pub blocker: Option<(DroneId, usize)>,
    /// Actions that left the stage.
    pub off_stage: usize,
    /// Actions beyond the speed or acceleration limits.
    pub infeasible: usize,
    /// Actions through a tile of infinite weight.
    pub certain: usize,
}

impl Refusals {
    /// Counts `why`; `by_owner` tallies the reserved bodies met.
    fn count(&mut self, why: Refusal, by_owner: &mut crate::risk::KeyMap<DroneId, usize>) {
        match why {
            Refusal::OffStage => self.off_stage += 1,
            Refusal::Certain => self.certain += 1,
            Refusal::Infeasible => self.infeasible += 1,
            Refusal::Reserved(d) => {
                self.reserved += 1;
                let n = by_owner.entry(d).or_default();
                *n += 1;
                if self.blocker.is_none_or(|(b, m)| *n > m || (*n == m && d < b)) {
                    self.blocker = Some((d, *n));
                }
            }
        }
    }
}

impl std::fmt::Display for Refusals {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "actions refused: {} meet a reserved body", self.reserved)?;
        if let Some((d, n)) = self.blocker {
            write!(f, " ({n} of them {d}'s)")?;
        }
        write!(
            f,
            ", {} leave the stage, {} beyond the limits, {} through a certain tile",
            self.off_stage, self.infeasible, self.certain
        )
    }
}

struct Dag {
    vs: Vec<Vertex>,
    /// Positions and indices of the vertices that can still grow (not on the last layer),
    /// flat for the nearest-vertex scan.
    growable: Vec<([f64; 3], usize)>,
    by_layer: Vec<Vec<usize>>,
    edges: usize,
    buf: Vec<showguard_shared::grid::CellKey>,
    /// Every vertex by its exact state `(layer, p, v)`: an action that reaches a state
    /// already in the DAG adds an edge to it, not a copy (a drone boxed in, whose growth
    /// keeps coming to rest on the same spot, would spend its budget on copies).
    states: StateMap,
    /// Per vertex, the cost of the cheapest path to it found when its edges were added:
    /// an upper bound of its shortest-path `C` (an edge added later into a vertex lowers
    /// its bound but not its descendants'); the exact `C` is the relaxation's at the end.
    bound: Vec<f64>,
    /// Per vertex: its hover check failed (at rest, in the parking space or not).
    no_hover: Vec<bool>,
    /// A parking vertex whose bound is within the stop cost: growth ends.
    done: bool,
    /// The actions refused so far.
    refused: Refusals,
    /// How often each reserved body refused an action.
    blockers: crate::risk::KeyMap<DroneId, usize>,
}

/// Hashes a [`state_key`]: its words, multiplied and rotated in (the keys are the DAG's
/// own states, not an adversary's: SipHash bought nothing and cost a tenth of the growth).
/// Not [`crate::risk::KeyHasher`]: that one mixes a single integer key, and seven words
/// would go through its byte-by-byte fallback.
#[derive(Debug, Default, Clone, Copy)]
struct StateHasher(u64);

impl std::hash::Hasher for StateHasher {
    fn finish(&self) -> u64 {
        let h = self.0;
        (h ^ (h >> 32)).wrapping_mul(0x9e37_79b9_7f4a_7c15)
    }
    fn write(&mut self, bytes: &[u8]) {
        for c in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            self.write_u64(u64::from_le_bytes(w));
        }
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    fn write_usize(&mut self, x: usize) {
        self.write_u64(x as u64);
    }
}

/// Vertex index by exact state.
type StateMap = std::collections::HashMap<[u64; 7], usize, std::hash::BuildHasherDefault<StateHasher>>;

/// The exact state of a vertex, for [`Dag::states`].
fn state_key(layer: u32, p: &Point3<f64>, v: &Vector3<f64>) -> [u64; 7] {
    [
        u64::from(layer),
        p.x.to_bits(),
        p.y.to_bits(),
        p.z.to_bits(),
        v.x.to_bits(),
        v.y.to_bits(),
        v.z.to_bits(),
    ]
}

/// What growing one drone's DAG needs.
struct Grow<'s, 'a> {
    scene: &'s Scene<'a>,
    drone: DroneId,
    m: u32,
    dt: f64,
    t: f64,
    dag_edges: usize,
    /// `C = −ln stop_at_psafe`: a parking vertex this cheap ends the growth.
    stop_cost: f64,
}

impl Dag {
    /// The weight of the edge through `pts` from `step`, counting a refusal.
    fn weigh(&mut self, g: &Grow<'_, '_>, step: u32, pts: &[Point3<f64>]) -> Option<f64> {
        g.scene
            .edge_weight(g.drone, step, pts, &mut self.buf)
            .map_err(|why| self.refused.count(why, &mut self.blockers))
            .ok()
    }

    /// Adds the state `(q, qv)` one layer after vertex `from` when the edge is feasible and
    /// free, then the extra DAG edges into it; returns its index.
    fn try_add(&mut self, g: &Grow<'_, '_>, from: usize, q: Point3<f64>, qv: Vector3<f64>) -> Option<usize> {
        let lim = g.scene.limits;
        let (p, v, layer) = (self.vs[from].p, self.vs[from].v, self.vs[from].layer + 1);
        if layer as usize >= self.by_layer.len() {
            return None;
        }
        if !feasible(&p, &v, &q, &qv, g.t, lim) {
            self.refused.count(Refusal::Infeasible, &mut self.blockers);
            return None;
        }
        let step = g.scene.t0 + (layer - 1) * g.m;
        let key = state_key(layer, &q, &qv);
        if let Some(&id) = self.states.get(&key) {
            // A state already grown: one more edge into it, if this one is new.
            if !self.vs[id].preds.iter().any(|&(f, _)| f == from) {
                let pts = edge_points(&self.vs[from], &self.vs[id], g.m, g.dt);
                let w = self.weigh(g, step, &pts)?;
                self.vs[id].preds.push((from, w));
                self.edges += 1;
                self.bound[id] = self.bound[id].min(self.bound[from] + w);
                self.check_done(g, id);
            }
            return Some(id);
        }
        let cand = Vertex {
            p: q,
            v: qv,
            layer,
            preds: Vec::new(),
        };
        let pts = edge_points(&self.vs[from], &cand, g.m, g.dt);
        let w = self.weigh(g, step, &pts)?;
        let id = self.vs.len();
        self.vs.push(cand);
        self.states.insert(key, id);
        self.vs[id].preds.push((from, w));
        self.edges += 1;
        self.bound.push(self.bound[from] + w);
        // Extra DAG edges from the nearest other vertices of the layer before.
        let mut others: Vec<usize> = self.by_layer[(layer - 1) as usize]
            .iter()
            .copied()
            .filter(|&o| o != from && (self.vs[o].p - q).norm() < lim.max_speed_xy * g.t * 1.5)
            .collect();
        others.sort_by(|&a, &b| {
            (self.vs[a].p - q)
                .norm_squared()
                .total_cmp(&(self.vs[b].p - q).norm_squared())
        });
        for o in others.into_iter().take(g.dag_edges) {
            if !feasible(&self.vs[o].p, &self.vs[o].v, &q, &qv, g.t, lim) {
                continue;
            }
            let pts = edge_points(&self.vs[o], &self.vs[id], g.m, g.dt);
            if let Ok(w) = g.scene.edge_weight(g.drone, step, &pts, &mut self.buf) {
                self.vs[id].preds.push((o, w));
                self.edges += 1;
                self.bound[id] = self.bound[id].min(self.bound[o] + w);
            }
        }
        self.by_layer[layer as usize].push(id);
        if (layer as usize) + 1 < self.by_layer.len() {
            self.growable.push(([q.x, q.y, q.z], id));
        }
        self.check_done(g, id);
        Some(id)
    }

    /// Ends the growth when `id` is a parking vertex (at rest before the deadline, free
    /// to hover there) whose path costs at most the stop cost.
    fn check_done(&mut self, g: &Grow<'_, '_>, id: usize) {
        let v = &self.vs[id];
        let step = g.scene.t0 + v.layer * g.m;
        if self.done
            || self.bound[id] > g.stop_cost
            || v.v.norm() >= 1e-9
            || step >= g.scene.park_by
            || self.no_hover.get(id).is_some_and(|&x| x)
        {
            return;
        }
        if g.scene.can_hover(g.drone, &v.p, step) {
            self.done = true;
        } else {
            if self.no_hover.len() <= id {
                self.no_hover.resize(id + 1, false);
            }
            self.no_hover[id] = true;
        }
    }
}

/// The velocity after one action braking as hard as `cap` (the speed one action may
/// shed) allows: at rest when `v` is slower than that.
fn hard_brake(v: &Vector3<f64>, cap: f64) -> Vector3<f64> {
    let speed = v.norm();
    if speed <= cap {
        Vector3::zeros()
    } else {
        v * (1.0 - cap / speed)
    }
}

/// The velocity after one action of bounded acceleration from `(p, v)` towards `x`, at a
/// share `eagerness ∈ (0, 1]` of the speed that still allows braking to rest at `x`.
fn steer(
    p: &Point3<f64>,
    v: &Vector3<f64>,
    x: &Point3<f64>,
    eagerness: f64,
    t: f64,
    lim: &MotionLimits,
) -> Vector3<f64> {
    let d = x - p;
    let dist = d.norm();
    let brake = (2.0 * 0.8 * lim.max_accel * dist).sqrt();
    let speed = (dist / t).min(lim.max_speed_xy).min(brake) * eagerness;
    let mut want = if dist > 1e-9 {
        d / dist * speed
    } else {
        Vector3::zeros()
    };
    want.z = want.z.clamp(-0.9 * lim.max_speed_z, 0.9 * lim.max_speed_z);
    let mut dv = want - v;
    let cap = 0.9 * lim.max_accel * t;
    if dv.norm() > cap {
        dv *= cap / dv.norm();
    }
    let mut nv = v + dv;
    let xy = nv.xy().norm();
    if xy > 0.9 * lim.max_speed_xy {
        let f = 0.9 * lim.max_speed_xy / xy;
        nv.x *= f;
        nv.y *= f;
    }
    nv.z = nv.z.clamp(-0.9 * lim.max_speed_z, 0.9 * lim.max_speed_z);
    nv
}

/// Why a drone's DAG reached no parking vertex.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Unreached {
    /// No parking cell within the search radius.
    #[error("no parking cell within reach")]
    NoParkingCell,
    /// Every action from the start is infeasible, reserved or certain to be hit.
    #[error("no feasible first action")]
    Stuck,
    /// The DAG grew but no vertex of it can park.
    #[error("no parking vertex reached ({vertices} vertices, {rest} at rest; {refused})")]
    NoParkingVertex {
        /// Vertices grown.
        vertices: usize,
        /// Of which at rest.
        rest: usize,
        /// The actions the growth refused.
        refused: Refusals,
    },
}

/// Grows the DAG for `drone` from its show state (`p0`, `v0`) at `scene.t0` and returns
/// its safest parking path, or why no parking vertex was reached; `escape` adds the escape
/// chains (for a re-plan). With `rest_anywhere` (a last attempt), when no vertex can park
/// in the parking space, the path ends at the vertex at rest anywhere whose path and hover
/// until the deadline cost least ([`DronePath::in_parking`] false).
#[allow(clippy::too_many_arguments)]
pub fn plan_drone(
    scene: &Scene<'_>,
    drone: DroneId,
    p0: Point3<f64>,
    v0: Vector3<f64>,
    params: &RrtDagParams,
    budget: usize,
    escape: bool,
    rest_anywhere: bool,
    seed: u64,
) -> Result<DronePath, Unreached> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dt = scene.grid.spec().dt;
    let m = params.action_steps.max(1);
    let t = f64::from(m) * dt;
    let lim = scene.limits;
    let layers = (scene.park_by.saturating_sub(scene.t0) / m).max(1);
    let step_of = |layer: u32| scene.t0 + layer * m;
    let goals = scene.parking_candidates(&p0, params.parking_candidates, params.search_radius);
    // No parking cell in reach: only a last attempt grows the DAG (for a rest spot).
    if goals.is_empty() && !rest_anywhere {
        return Err(Unreached::NoParkingCell);
    }
    let mut dag = Dag {
        vs: vec![Vertex {
            p: p0,
            v: v0,
            layer: 0,
            preds: Vec::new(),
        }],
        growable: vec![([p0.x, p0.y, p0.z], 0)],
        by_layer: vec![Vec::new(); layers as usize + 1],
        edges: 0,
        buf: Vec::new(),
        states: StateMap::from_iter([(state_key(0, &p0, &v0), 0)]),
        bound: vec![0.0],
        no_hover: Vec::new(),
        done: false,
        refused: Refusals::default(),
        blockers: crate::risk::KeyMap::default(),
    };
    dag.by_layer[0].push(0);
    let ctx = Grow {
        scene,
        drone,
        m,
        dt,
        t,
        dag_edges: params.dag_edges,
        // Above 1 no path qualifies: the growth spends its whole budget.
        stop_cost: if params.stop_at_psafe <= 1.0 {
            -params.stop_at_psafe.ln()
        } else {
            f64::NEG_INFINITY
        },
    };
    // Goal-directed chains first: from the root, brake towards each of the nearest parking
    // cells and come to rest on it, so the DAG always holds the direct escapes; the random
    // growth then adds the detours around the fall zones.
    for g in goals.iter().take(3) {
        let mut at = 0usize;
        for _ in 0..layers {
            if dag.vs.len() >= budget || dag.vs[at].layer >= layers || dag.done {
                break;
            }
            let (p, v) = (dag.vs[at].p, dag.vs[at].v);
            if let Some(id) = dag.try_add(&ctx, at, *g, Vector3::zeros()) {
                let _ = id;
                break;
            }
            let nv = steer(&p, &v, g, 1.0, t, lim);
            match dag.try_add(&ctx, at, p + (v + nv) * (t / 2.0), nv) {
                Some(id) => at = id,
                None => break,
            }
        }
    }
    // Escape chains: a drone moving with its formation cannot stop where it is (the
    // drones behind it fly on into that spot), so it first keeps the formation's velocity
    // while it sidesteps out of the picture (back, front, up, down), braking hard after
    // each action (the brakes are vertices the random growth extends). Only when asked
    // (a re-plan): as a first try they draw every fast mover out of the picture, and the
    // parked drones they leave there box in the slow ones.
    if escape && v0.norm() > 0.9 * lim.max_accel * t {
        for off in [
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, -1.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 0.0, -1.0),
        ] {
            let mut at = 0usize;
            for k in 1..=4u32.min(layers) {
                if dag.vs.len() >= budget || dag.done {
                    break;
                }
                let (p, v) = (dag.vs[at].p, dag.vs[at].v);
                let x = p0 + v0 * (f64::from(k + 1) * t) + off * (3.0 * f64::from(k + 1));
                let nv = steer(&p, &v, &x, 1.0, t, lim);
                let Some(id) = dag.try_add(&ctx, at, p + (v + nv) * (t / 2.0), nv) else {
                    break;
                };
                at = id;
                let (p, v) = (dag.vs[at].p, dag.vs[at].v);
                let vb = hard_brake(&v, 0.9 * lim.max_accel * t);
                dag.try_add(&ctx, at, p + (v + vb) * (t / 2.0), vb);
            }
        }
    }
    let (stage_lo, stage_hi) = (scene.grid.stage().min(), scene.grid.stage().max());
    let reach = params.search_radius;
    let mut attempts = 0usize;
    while dag.vs.len() < budget && attempts < budget * 8 && !dag.done {
        attempts += 1;
        // Sample.
        let goal_sample = !goals.is_empty() && rng.random::<f64>() < params.goal_bias;
        let x = if goal_sample {
            goals[rng.random_range(0..goals.len())]
        } else {
            Point3::new(
                (p0.x + rng.random_range(-reach..reach)).clamp(stage_lo.x, stage_hi.x),
                (p0.y + rng.random_range(-reach..reach)).clamp(stage_lo.y, stage_hi.y),
                (p0.z + rng.random_range(-reach / 2.0..reach / 2.0)).clamp(stage_lo.z, stage_hi.z),
            )
        };
        // Nearest vertex that can still grow.
        let mut near = usize::MAX;
        let mut best = f64::INFINITY;
        for &([px, py, pz], i) in &dag.growable {
            let d2 = (px - x.x) * (px - x.x) + (py - x.y) * (py - x.y) + (pz - x.z) * (pz - x.z);
            if d2 < best {
                best = d2;
                near = i;
            }
        }
        if near == usize::MAX {
            break;
        }
        let vs = &dag.vs;
        let (p, v) = (vs[near].p, vs[near].v);
        // Extend with a bounded acceleration towards x, or come to rest.
        let stop = rng.random::<f64>() < params.stop_share && v.norm() <= 0.9 * lim.max_accel * t;
        let v_new = if stop {
            Vector3::zeros()
        } else {
            steer(&p, &v, &x, rng.random_range(0.5..1.0), t, lim)
        };
        let p_new = p + (v + v_new) * (t / 2.0);
        dag.try_add(&ctx, near, p_new, v_new);
        // Parking needs states at rest: a slow vertex also tries to stop where it is
        // heading, a fast one to brake as hard as the limit allows.
        if !stop {
            let v_brake = hard_brake(&v, 0.9 * lim.max_accel * t);
            dag.try_add(&ctx, near, p + (v + v_brake) * (t / 2.0), v_brake);
        }
        // Near a parking cell: also try to come to rest exactly on it.
        if let Some(g) = goals.iter().min_by(|a, b| {
            (*a - p_new)
                .norm_squared()
                .total_cmp(&(*b - p_new).norm_squared())
        }) && (g - p).norm() < lim.max_speed_xy * t
        {
            dag.try_add(&ctx, near, *g, Vector3::zeros());
        }
    }
    let Dag {
        vs,
        by_layer,
        edges,
        no_hover,
        refused,
        ..
    } = dag;
    // Shortest paths: one pass of relaxation in topological (layer) order.
    let mut cost = vec![f64::INFINITY; vs.len()];
    let mut pred = vec![usize::MAX; vs.len()];
    cost[0] = 0.0;
    for layer in &by_layer {
        for &i in layer {
            for &(f, w) in &vs[i].preds {
                if cost[f] + w < cost[i] {
                    cost[i] = cost[f] + w;
                    pred[i] = f;
                }
            }
        }
    }
    // Best parking vertex: least cost, then earliest.
    let mut order: Vec<usize> = (0..vs.len())
        .filter(|&i| cost[i].is_finite() && vs[i].v.norm() < 1e-9 && step_of(vs[i].layer) < scene.park_by)
        .collect();
    order.sort_by(|&a, &b| cost[a].total_cmp(&cost[b]).then(vs[a].layer.cmp(&vs[b].layer)));
    let mut best = order
        .iter()
        .find(|&&i| {
            !no_hover.get(i).is_some_and(|&x| x) && scene.can_hover(drone, &vs[i].p, step_of(vs[i].layer))
        })
        .map(|&i| (i, cost[i], true));
    if best.is_none() && rest_anywhere {
        // The least-risk rest spot: path and hover together (the order is by path cost,
        // so the scan stops once a path alone costs more than the best found).
        for &i in &order {
            if best.is_some_and(|(_, c, _)| cost[i] >= c) {
                break;
            }
            if let Some(h) = scene.rest_cost(drone, &vs[i].p, step_of(vs[i].layer))
                && best.is_none_or(|(_, c, _)| cost[i] + h < c)
            {
                best = Some((i, cost[i] + h, false));
            }
        }
    }
    let Some((goal, goal_cost, in_parking)) = best else {
        if vs.len() == 1 {
            return Err(Unreached::Stuck);
        }
        let rest = vs.iter().filter(|v| v.v.norm() < 1e-9).count();
        return Err(Unreached::NoParkingVertex {
            vertices: vs.len(),
            rest,
            refused,
        });
    };
    let mut chain = vec![goal];
    while let Some(&last) = chain.last() {
        if last == 0 {
            break;
        }
        chain.push(pred[last]);
    }
    chain.reverse();
    let mut pts = Vec::new();
    for w in chain.windows(2) {
        let e = edge_points(&vs[w[0]], &vs[w[1]], m, dt);
        pts.extend_from_slice(&e[..e.len() - 1]);
    }
    let parked_at = step_of(vs[goal].layer);
    let g = vs[goal].p;
    pts.extend(std::iter::repeat_n(g, (scene.park_by - parked_at) as usize + 1));
    let trajectory = Trajectory::new(scene.t0, pts).map_err(|_| Unreached::Stuck)?;
    Ok(DronePath {
        drone,
        trajectory,
        cost: goal_cost,
        goal: g,
        parked_at,
        in_parking,
        vertices: vs.len(),
        edges,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hermite_matches_its_end_conditions() {
        let p0 = Point3::new(1.0, 2.0, 3.0);
        let p1 = Point3::new(2.0, 1.0, 3.5);
        let v0 = Vector3::new(1.0, 0.0, 0.0);
        let v1 = Vector3::new(0.0, -1.0, 0.5);
        let (a, va) = hermite(&p0, &v0, &p1, &v1, 0.5, 0.0);
        let (b, vb) = hermite(&p0, &v0, &p1, &v1, 0.5, 1.0);
        assert!((a - p0).norm() < 1e-12 && (b - p1).norm() < 1e-12);
        assert!((va - v0).norm() < 1e-12 && (vb - v1).norm() < 1e-12);
    }

    /// The default grid over a stage from the origin to `max`.
    fn open_grid(max: [f64; 3]) -> Grid {
        use showguard_shared::grid::{GridSpec, Stage};
        Grid::new(Stage::new([0.0; 3], max).unwrap(), GridSpec::default()).unwrap()
    }

    /// Runs `f` on a scene from step 0 over `grid` with the risk of `occ`, the default
    /// body and limits, `parking` and the one table `base`.
    fn with_scene<R>(
        grid: &Grid,
        occ: &showguard_shared::occupancy::Occupancy,
        parking: &ParkingSpace,
        base: &Reservations,
        park_by: u32,
        hold_until: u32,
        f: impl FnOnce(&Scene<'_>) -> R,
    ) -> R {
        let body = Body::default();
        let lim = MotionLimits::default();
        let risk = RiskField::new(grid, &body, occ);
        let tables = [base];
        f(&Scene {
            grid,
            body: &body,
            risk: &risk,
            parking,
            limits: &lim,
            reserved: &tables,
            t0: 0,
            park_by,
            hold_until,
        })
    }

    /// A vertical picture (x–z plane) of drones 2 m apart flying along x at 3.3 m/s, the
    /// one in its middle left out: where that one may stop, the drone behind it flies on.
    fn formation_scene_stops(seed: u64) -> Option<DronePath> {
        use showguard_shared::occupancy::Space;
        let grid = open_grid([120.0, 40.0, 60.0]);
        let body = Body::default();
        let steps = 300u32;
        let v = Vector3::new(3.3, 0.0, 0.0);
        let p0 = Point3::new(30.0, 20.0, 30.0);
        let mut base = Reservations::for_plans(&grid, &body);
        let mut id = 1;
        for i in -6..=6 {
            for k in -6..=6 {
                if (i, k) == (0, 0) {
                    continue;
                }
                let at = p0 + Vector3::new(2.0 * f64::from(i), 0.0, 2.0 * f64::from(k));
                let pts = (0..=steps).map(|s| at + v * (f64::from(s) * 0.1)).collect();
                base.reserve(DroneId(id), &Trajectory::new(0, pts).unwrap(), 0, steps);
                id += 1;
            }
        }
        base.seal();
        let parking = ParkingSpace::new(0, grid.dims()[2] - 1, Space::new());
        let path = with_scene(
            &grid,
            &showguard_shared::occupancy::Occupancy::new(),
            &parking,
            &base,
            100,
            150,
            |scene| {
                plan_drone(
                    scene,
                    DroneId(0),
                    p0,
                    v,
                    &RrtDagParams::default(),
                    250,
                    true,
                    false,
                    seed,
                )
            },
        )
        .ok()?;
        // At rest by the deadline and clear of the formation all the way.
        let traj = &path.trajectory;
        assert!(path.parked_at < 100);
        assert!((traj.at_clamped(traj.end_step()) - path.goal).norm() < 1e-6);
        assert!(base.trajectory_conflicts(DroneId(0), traj, 0).is_none());
        Some(path)
    }

    #[test]
    fn a_drone_flying_with_its_formation_finds_a_place_to_stop() {
        let parked = (1..=8)
            .filter(|&seed| formation_scene_stops(seed).is_some())
            .count();
        assert_eq!(parked, 8, "parked on {parked} of 8 seeds");
    }

    #[test]
    fn constant_acceleration_edges_are_feasible_and_sharp_turns_are_not() {
        let lim = MotionLimits::default();
        let p0 = Point3::new(0.0, 0.0, 30.0);
        let v0 = Vector3::new(2.0, 0.0, 0.0);
        let v1 = Vector3::new(3.0, 0.5, 0.0);
        let p1 = p0 + (v0 + v1) * 0.25;
        assert!(feasible(&p0, &v0, &p1, &v1, 0.5, &lim));
        let back = Vector3::new(-2.0, 0.0, 0.0);
        assert!(!feasible(&p0, &v0, &p0, &back, 0.5, &lim));
    }

    #[test]
    fn a_last_attempt_rests_outside_a_parking_space_with_no_cell_left() {
        // Every cell blocked for parking, nobody else around, no risk: a mover finds no
        // parking cell; only a last attempt (`rest_anywhere`) grows its DAG and rests at
        // a spot outside the parking space, at rest by the deadline, at zero cost.
        use showguard_shared::occupancy::Space;
        let grid = open_grid([40.0, 20.0, 20.0]);
        let body = Body::default();
        let lim = MotionLimits::default();
        let [nx, ny, nz] = grid.dims();
        let parking = ParkingSpace::new(0, nz - 1, Space::from_unsorted((0..nx * ny * nz).collect()));
        let base = Reservations::for_plans(&grid, &body);
        let (p0, v0) = (Point3::new(10.0, 10.0, 10.0), Vector3::new(3.0, 0.0, 0.0));
        let plan = |rest| {
            with_scene(
                &grid,
                &showguard_shared::occupancy::Occupancy::new(),
                &parking,
                &base,
                60,
                80,
                |scene| {
                    plan_drone(
                        scene,
                        DroneId(0),
                        p0,
                        v0,
                        &RrtDagParams::default(),
                        250,
                        false,
                        rest,
                        7,
                    )
                },
            )
        };
        assert_eq!(plan(false), Err(Unreached::NoParkingCell));
        let path = plan(true).unwrap();
        assert!(!path.in_parking);
        assert_eq!(path.cost, 0.0);
        let t = &path.trajectory;
        assert_eq!(t.end_step(), 60);
        assert!(path.parked_at < 60);
        assert!((t.at_clamped(path.parked_at) - path.goal).norm() < 1e-9);
        assert!((t.at_clamped(60) - path.goal).norm() < 1e-9);
        assert!(grid.stage().contains(&path.goal));
        // It leaves with the show's velocity.
        let v = (t.at_clamped(1) - t.at_clamped(0)) / grid.spec().dt;
        assert!((v - v0).norm() < lim.max_accel * grid.spec().dt * 1.5);
    }

    #[test]
    fn growth_stops_at_a_path_safe_enough_and_only_then() {
        // An open stage, a drone at rest. With no risk, parking everywhere, the first
        // parking path found is risk-free: growth stops long before the budget, at a
        // path as safe as the full growth's. With every tile of the cells around the
        // start at Pr = 0.5 during the first steps (those cells not in the parking
        // space) no path reaches Psafe 0.999: the growth and its path are those of a
        // planner that never stops early.
        use showguard_shared::grid::Cell;
        use showguard_shared::occupancy::{Occupancy, Space};
        let grid = open_grid([60.0, 60.0, 40.0]);
        let body = Body::default();
        let base = Reservations::for_plans(&grid, &body);
        let p0 = Point3::new(30.0, 30.0, 20.0);
        let plan = |occ: &Occupancy, parking: &ParkingSpace, stop_at_psafe: f64| {
            let params = RrtDagParams {
                stop_at_psafe,
                ..RrtDagParams::default()
            };
            with_scene(&grid, occ, parking, &base, 60, 80, |scene| {
                plan_drone(
                    scene,
                    DroneId(0),
                    p0,
                    Vector3::zeros(),
                    &params,
                    250,
                    false,
                    false,
                    3,
                )
            })
            .unwrap()
        };
        let everywhere = ParkingSpace::new(0, grid.dims()[2] - 1, Space::new());
        let free = Occupancy::new();
        let (early, full) = (plan(&free, &everywhere, 0.999), plan(&free, &everywhere, 2.0));
        assert_eq!((early.cost, full.cost), (0.0, 0.0));
        assert_eq!(full.vertices, 250);
        assert!(
            early.vertices * 5 < full.vertices,
            "{} vs {}",
            early.vertices,
            full.vertices
        );
        assert!(early.in_parking && early.parked_at < 60);

        let c = grid.cell_of(&p0).unwrap();
        let mut near = Vec::new();
        for di in -3i32..=3 {
            for dj in -3i32..=3 {
                for dk in -3i32..=3 {
                    let cell = Cell {
                        i: c.i.saturating_add_signed(di),
                        j: c.j.saturating_add_signed(dj),
                        k: c.k.saturating_add_signed(dk),
                    };
                    near.push(grid.cell_key(cell).unwrap());
                }
            }
        }
        let mut risky = Occupancy::new();
        for step in 0..6 {
            for &key in &near {
                risky.set(grid.tile_key_of(key, step), 0.5).unwrap();
            }
        }
        let outside = ParkingSpace::new(
            0,
            grid.dims()[2] - 1,
            Space::from_unsorted(near.iter().map(|k| k.0).collect()),
        );
        let (early, full) = (plan(&risky, &outside, 0.999), plan(&risky, &outside, 2.0));
        assert!(full.cost > 0.0 && early.psafe() < 0.999, "{}", early.psafe());
        assert_eq!(early, full);
        // A bar the full growth's path meets stops it again, at a path that meets it.
        let bar = (-2.0 * full.cost).exp();
        let loose = plan(&risky, &outside, bar);
        assert!(
            loose.psafe() >= bar && loose.vertices < full.vertices,
            "{loose:?}"
        );
    }
}
