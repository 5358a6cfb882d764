//! The demo's observer on the bus: every message of the pipeline, with the time it was
//! received, as the record the report is drawn from.

use anyhow::Result;
use showguard_shared::Trajectory;
use showguard_shared::ipc::{
    Bus, DroneSample, FleetHeader, IncidentHeader, OccupancyHeader, OccupancyItem, PlanHeader, PlanPoint,
    RolloutHeader, RolloutPoint, monotonic_ns, plans_of, status, topic,
};
use showguard_shared::show::{DroneId, Show};
use showguard_telemetry::formation::lit_slot;

/// One fleet snapshot as published by the telemetry stage.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Show step.
    pub step: u32,
    /// Received, CLOCK_MONOTONIC ns.
    pub recv_ns: u64,
    /// Every drone.
    pub drones: Vec<DroneSample>,
}

impl Frame {
    /// Drones whose status is `s`.
    pub fn count(&self, s: u8) -> usize {
        self.drones.iter().filter(|d| d.status == s).count()
    }
}

/// A plan (formation or recovery) as received.
#[derive(Debug, Clone)]
pub struct PlanRec {
    /// Its header.
    pub header: PlanHeader,
    /// Received, ns.
    pub recv_ns: u64,
    /// Per drone, its trajectory.
    pub plans: Vec<(DroneId, Trajectory)>,
}

/// Everything seen on the bus.
#[derive(Debug, Default)]
pub struct Record {
    /// Fleet snapshots, in order.
    pub frames: Vec<Frame>,
    /// Incidents with their receipt time.
    pub incidents: Vec<(IncidentHeader, u64)>,
    /// Rollout headers with their receipt time.
    pub rollouts: Vec<(RolloutHeader, u64)>,
    /// Occupancy headers with their receipt time.
    pub occupancy: Vec<(OccupancyHeader, u64)>,
    /// The newest occupancy message in full.
    pub last_occupancy: Option<(OccupancyHeader, Vec<OccupancyItem>)>,
    /// Formation plans.
    pub plans: Vec<PlanRec>,
    /// Recovery plans.
    pub recoveries: Vec<PlanRec>,
}

impl Record {
    /// Incidents without a plan or a recovery plan covering them.
    pub fn unanswered(&self) -> usize {
        let covered = |recs: &[PlanRec], id: u64| {
            recs.iter()
                .any(|r| (r.header.first_incident_id..=r.header.incident_id).contains(&id))
        };
        self.incidents
            .iter()
            .filter(|(h, _)| {
                !(covered(&self.plans, h.incident_id) && covered(&self.recoveries, h.incident_id))
            })
            .count()
    }

    /// Whether there was an incident and every incident has a plan and a recovery plan
    /// covering it.
    pub fn all_answered(&self) -> bool {
        !self.incidents.is_empty() && self.unanswered() == 0
    }

    /// The step by which every drone of the recovery plans has joined its slot (lit).
    pub fn recovery_end_step(&self, show: &Show) -> Option<u32> {
        self.recoveries
            .iter()
            .flat_map(|r| {
                r.plans
                    .iter()
                    .filter_map(|(_, t)| lit_slot(show, t).map(|(_, s)| s))
            })
            .max()
    }

    /// The newest fleet snapshot.
    pub fn last_frame(&self) -> Option<&Frame> {
        self.frames.last()
    }

    /// Failed drones still in the air in the newest snapshot.
    pub fn airborne_failed(&self) -> usize {
        self.last_frame().map_or(0, |f| f.count(status::FAILED))
    }
}

/// The subscribers of every topic.
pub struct Observer {
    _bus: Bus,
    fleet: showguard_shared::ipc::Sub<FleetHeader, DroneSample>,
    incidents: showguard_shared::ipc::Sub<IncidentHeader, showguard_shared::ipc::WindowSample>,
    rollouts: showguard_shared::ipc::Sub<RolloutHeader, RolloutPoint>,
    occupancy: showguard_shared::ipc::Sub<OccupancyHeader, OccupancyItem>,
    plans: showguard_shared::ipc::Sub<PlanHeader, PlanPoint>,
    recoveries: showguard_shared::ipc::Sub<PlanHeader, PlanPoint>,
    /// The newest occupancy, held in place (millions of tiles: copied once, at the end).
    newest_occupancy: Option<showguard_shared::ipc::Received<OccupancyHeader, OccupancyItem>>,
}

/// What one [`Observer::poll`] brought that the fleet must fly.
pub type NewPlans = Vec<(DroneId, Trajectory, bool)>;

impl Observer {
    /// Subscribes in `namespace` (before the stages start, so nothing is missed).
    pub fn new(namespace: &str) -> Result<Self> {
        let bus = Bus::with_namespace("demo-observer", namespace)?;
        Ok(Self {
            fleet: bus.subscriber(topic::FLEET)?,
            incidents: bus.subscriber(topic::INCIDENT)?,
            rollouts: bus.subscriber(topic::ROLLOUTS)?,
            occupancy: bus.subscriber(topic::OCCUPANCY)?,
            plans: bus.subscriber(topic::PLAN)?,
            recoveries: bus.subscriber(topic::RECOVERY)?,
            newest_occupancy: None,
            _bus: bus,
        })
    }

    /// Takes everything pending into `rec`; returns the plans received (drone,
    /// trajectory, whether from the recovery stage), in order.
    pub fn poll(&mut self, rec: &mut Record) -> Result<NewPlans> {
        let now = monotonic_ns();
        for (h, items) in self.fleet.take_all()? {
            rec.frames.push(Frame {
                step: h.step,
                recv_ns: now,
                drones: items,
            });
        }
        for (h, _) in self.incidents.take_all()? {
            rec.incidents.push((h, now));
        }
        for (h, _) in self.rollouts.take_all()? {
            rec.rollouts.push((h, now));
        }
        let (headers, newest) = self.occupancy.take_newest_in_place()?;
        rec.occupancy.extend(headers.into_iter().map(|h| (h, now)));
        if newest.is_some() {
            self.newest_occupancy = newest;
        }
        let mut new = Vec::new();
        for (sub, recovery) in [(&self.plans, false), (&self.recoveries, true)] {
            for (h, items) in sub.take_all()? {
                let plans: Vec<(DroneId, Trajectory)> = plans_of(&items)
                    .into_iter()
                    .map(|(d, t)| (DroneId(d), t))
                    .collect();
                new.extend(plans.iter().map(|(d, t)| (*d, t.clone(), recovery)));
                let r = PlanRec {
                    header: h,
                    recv_ns: now,
                    plans,
                };
                if recovery {
                    rec.recoveries.push(r);
                } else {
                    rec.plans.push(r);
                }
            }
        }
        Ok(new)
    }

    /// Copies the newest occupancy into `rec` (call once, at the end).
    pub fn finish(&mut self, rec: &mut Record) {
        if let Some(r) = self.newest_occupancy.take() {
            rec.last_occupancy = Some((r.header(), r.to_vec()));
        }
    }
}
