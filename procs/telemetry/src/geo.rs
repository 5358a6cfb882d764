//! Geodetic (WGS84 latitude, longitude, altitude) ↔ stage frame (ENU metres) conversions.
//!
//! Exact through Earth-centred, Earth-fixed coordinates (no flat-earth approximation), so
//! the error is that of `f64` arithmetic (nanometres) at any distance from the origin.
//! Altitudes are taken as heights above the ellipsoid offset by the origin's altitude: the
//! geoid undulation is constant over a show's few hundred metres, so AMSL altitudes (as in
//! `GLOBAL_POSITION_INT.alt`) give the right `z`.

use nalgebra::{Point3, Vector3};
use showguard_shared::config::GeoPoint;

/// WGS84 semi-major axis, m.
const A: f64 = 6_378_137.0;
/// WGS84 flattening.
const F: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared.
const E2: f64 = F * (2.0 - F);

/// The origin of the stage frame and the rotation from ECEF to its ENU axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin {
    /// The origin.
    pub geo: GeoPoint,
    ecef: Vector3<f64>,
    sin_lat: f64,
    cos_lat: f64,
    sin_lon: f64,
    cos_lon: f64,
}

/// Used when neither the config nor the show gives an origin (Victoria Harbour).
pub const DEFAULT_ORIGIN: GeoPoint = GeoPoint {
    lat_deg: 22.2855,
    lon_deg: 114.1577,
    alt_m: 0.0,
};

fn ecef(lat_deg: f64, lon_deg: f64, h: f64) -> Vector3<f64> {
    let (sl, cl) = lat_deg.to_radians().sin_cos();
    let (so, co) = lon_deg.to_radians().sin_cos();
    let n = A / (1.0 - E2 * sl * sl).sqrt();
    Vector3::new((n + h) * cl * co, (n + h) * cl * so, (n * (1.0 - E2) + h) * sl)
}

impl Origin {
    /// The frame with origin `geo` (z = 0 at `geo.alt_m`).
    pub fn new(geo: GeoPoint) -> Self {
        let (sin_lat, cos_lat) = geo.lat_deg.to_radians().sin_cos();
        let (sin_lon, cos_lon) = geo.lon_deg.to_radians().sin_cos();
        Self {
            geo,
            ecef: ecef(geo.lat_deg, geo.lon_deg, geo.alt_m),
            sin_lat,
            cos_lat,
            sin_lon,
            cos_lon,
        }
    }

    /// The stage-frame position of a geodetic point (degrees, degrees, metres).
    pub fn to_enu(&self, lat_deg: f64, lon_deg: f64, alt_m: f64) -> Point3<f64> {
        let d = ecef(lat_deg, lon_deg, alt_m) - self.ecef;
        let e = -self.sin_lon * d.x + self.cos_lon * d.y;
        let n = -self.sin_lat * self.cos_lon * d.x - self.sin_lat * self.sin_lon * d.y + self.cos_lat * d.z;
        let u = self.cos_lat * self.cos_lon * d.x + self.cos_lat * self.sin_lon * d.y + self.sin_lat * d.z;
        Point3::new(e, n, u)
    }

    /// The geodetic point `(lat_deg, lon_deg, alt_m)` of a stage-frame position.
    pub fn to_geodetic(&self, p: &Point3<f64>) -> (f64, f64, f64) {
        let (e, n, u) = (p.x, p.y, p.z);
        let d = Vector3::new(
            -self.sin_lon * e - self.sin_lat * self.cos_lon * n + self.cos_lat * self.cos_lon * u,
            self.cos_lon * e - self.sin_lat * self.sin_lon * n + self.cos_lat * self.sin_lon * u,
            self.cos_lat * n + self.sin_lat * u,
        );
        let x = self.ecef + d;
        let lon = x.y.atan2(x.x);
        let r = (x.x * x.x + x.y * x.y).sqrt();
        // Fixed-point iteration on the latitude; converges to machine precision in a few
        // rounds near the surface.
        let mut lat = x.z.atan2(r * (1.0 - E2));
        let mut h = 0.0;
        for _ in 0..6 {
            let s = lat.sin();
            let nn = A / (1.0 - E2 * s * s).sqrt();
            h = r / lat.cos() - nn;
            lat = x.z.atan2(r * (1.0 - E2 * nn / (nn + h)));
        }
        (lat.to_degrees(), lon.to_degrees(), h)
    }

    /// ENU velocity from north-east-down components.
    pub fn ned_to_enu(n: f64, e: f64, d: f64) -> Vector3<f64> {
        Vector3::new(e, n, -d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn origin() -> Origin {
        Origin::new(GeoPoint {
            lat_deg: 47.397742,
            lon_deg: 8.545594,
            alt_m: 488.0,
        })
    }

    #[test]
    fn origin_is_zero_and_axes_point_east_north_up() {
        let o = origin();
        let p = o.to_enu(o.geo.lat_deg, o.geo.lon_deg, o.geo.alt_m);
        assert!(p.coords.norm() < 1e-6, "{p}");
        // 1e-5 degrees of latitude ≈ 1.11 m north.
        let n = o.to_enu(o.geo.lat_deg + 1e-5, o.geo.lon_deg, o.geo.alt_m);
        assert!((n.y - 1.1119).abs() < 1e-3 && n.x.abs() < 1e-6, "{n}");
        let e = o.to_enu(o.geo.lat_deg, o.geo.lon_deg + 1e-5, o.geo.alt_m);
        assert!(e.x > 0.74 && e.x < 0.76 && e.y.abs() < 1e-6, "{e}");
        let u = o.to_enu(o.geo.lat_deg, o.geo.lon_deg, o.geo.alt_m + 50.0);
        assert!((u.z - 50.0).abs() < 1e-6, "{u}");
    }

    proptest! {
        /// ENU → geodetic → ENU is exact to a micrometre anywhere within 5 km and at any
        /// origin away from the poles.
        #[test]
        fn enu_geodetic_round_trip(
            lat in -80.0f64..80.0, lon in -180.0f64..180.0, alt in -100.0f64..3000.0,
            x in -5000.0f64..5000.0, y in -5000.0f64..5000.0, z in -50.0f64..500.0,
        ) {
            let o = Origin::new(GeoPoint { lat_deg: lat, lon_deg: lon, alt_m: alt });
            let p = Point3::new(x, y, z);
            let (la, lo, h) = o.to_geodetic(&p);
            let q = o.to_enu(la, lo, h);
            prop_assert!((p - q).norm() < 1e-6, "{p} -> {q}");
        }

        /// The MAVLink integer encoding (1e-7 degrees, millimetres) keeps positions within
        /// 2 cm.
        #[test]
        fn deg_e7_quantisation_within_two_centimetres(
            lat in -70.0f64..70.0, lon in -180.0f64..180.0,
            x in -2000.0f64..2000.0, y in -2000.0f64..2000.0, z in 0.0f64..300.0,
        ) {
            let o = Origin::new(GeoPoint { lat_deg: lat, lon_deg: lon, alt_m: 10.0 });
            let p = Point3::new(x, y, z);
            let (la, lo, h) = o.to_geodetic(&p);
            let q = o.to_enu(
                (la * 1e7).round() / 1e7,
                (lo * 1e7).round() / 1e7,
                (h * 1e3).round() / 1e3,
            );
            prop_assert!((p - q).norm() < 0.02, "{p} -> {q}");
        }
    }
}
