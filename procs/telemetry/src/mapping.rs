//! Which show drone a MAVLink source is: (link, system id, component id) ↔ drone.
//!
//! One byte of system id caps a network at about 250 drones, so ShowGuard (like Skybrush)
//! spreads a fleet over several links (UDP ports): by default drone `i` is system id
//! `1 + i % sysids_per_link`, component `compid`, on link `i / sysids_per_link`; explicit
//! `telemetry.map` entries override single drones.

use showguard_shared::config::TelemetryConfig;
use std::collections::HashMap;

/// A MAVLink source address: link index, system id, component id.
pub type Address = (usize, u8, u8);

/// The bidirectional mapping.
#[derive(Debug, Clone, Default)]
pub struct Mapping {
    by_addr: HashMap<Address, u32>,
    by_drone: Vec<Option<Address>>,
}

impl Mapping {
    /// The mapping of `n_drones` show drones over `links` links.
    pub fn new(cfg: &TelemetryConfig, n_drones: usize, links: usize) -> Self {
        let per = cfg.sysids_per_link.clamp(1, 255) as usize;
        let mut m = Self {
            by_addr: HashMap::new(),
            by_drone: vec![None; n_drones],
        };
        for i in 0..n_drones {
            let link = i / per;
            if link < links {
                m.set(i as u32, (link, (1 + i % per) as u8, cfg.compid));
            }
        }
        for e in &cfg.map {
            if (e.drone as usize) < n_drones && e.link < links {
                m.set(e.drone, (e.link, e.sysid, e.compid));
            }
        }
        m
    }

    fn set(&mut self, drone: u32, addr: Address) {
        if let Some(old) = self.by_drone[drone as usize].take() {
            self.by_addr.remove(&old);
        }
        if let Some(other) = self.by_addr.insert(addr, drone) {
            self.by_drone[other as usize] = None;
        }
        self.by_drone[drone as usize] = Some(addr);
    }

    /// The drone of a source.
    pub fn drone(&self, addr: Address) -> Option<u32> {
        self.by_addr.get(&addr).copied()
    }

    /// The address of a drone.
    pub fn address(&self, drone: u32) -> Option<Address> {
        self.by_drone.get(drone as usize).copied().flatten()
    }

    /// Drones without an address (more drones than the links can carry).
    pub fn unmapped(&self) -> usize {
        self.by_drone.iter().filter(|a| a.is_none()).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use showguard_shared::config::DroneLink;

    #[test]
    fn default_spreads_over_links_and_explicit_entries_override() {
        let mut cfg = TelemetryConfig::default();
        let m = Mapping::new(&cfg, 600, 3);
        assert_eq!(m.address(0), Some((0, 1, 1)));
        assert_eq!(m.address(249), Some((0, 250, 1)));
        assert_eq!(m.address(250), Some((1, 1, 1)));
        assert_eq!(m.address(599), Some((2, 100, 1)));
        assert_eq!(m.drone((1, 1, 1)), Some(250));
        assert_eq!(m.unmapped(), 0);
        let m = Mapping::new(&cfg, 600, 2);
        assert_eq!(m.unmapped(), 100);
        cfg.map.push(DroneLink {
            drone: 5,
            link: 1,
            sysid: 200,
            compid: 7,
        });
        // Takes the address of drone 449 (link 1, sysid 200, compid 1)? No: compid differs.
        cfg.map.push(DroneLink {
            drone: 6,
            link: 0,
            sysid: 1,
            compid: 1,
        });
        let m = Mapping::new(&cfg, 600, 3);
        assert_eq!(m.address(5), Some((1, 200, 7)));
        assert_eq!(m.drone((0, 6, 1)), None);
        assert_eq!(m.drone((0, 1, 1)), Some(6));
        assert_eq!(m.address(0), None, "drone 0 lost its address to drone 6");
    }
}
