//! Point-mass flight dynamics, the position controller, the wind, and the guidance of the
//! three failure responses.
//!
//! A drone is a point mass with thrust (bounded by the thrust-to-weight ratio and a maximum
//! tilt), gravity and quadratic drag relative to the air. A PD position controller with
//! acceleration feed-forward tracks a [`Reference`]: the show trajectory while healthy, a
//! kinematic "carrot" that moves within ArduPilot's speed and acceleration limits while in
//! LAND or RTL. A dropped drone has no thrust at all.

use crate::params::{Airframe, ArduPilot, Controller, G, SimParams, Tumble, WindParams};
use nalgebra::{Point3, Vector2, Vector3};
use rand::{Rng, RngExt};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Position and velocity of a point mass.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BodyState {
    /// Position, ENU metres.
    pub p: Point3<f64>,
    /// Velocity, m/s.
    pub v: Vector3<f64>,
}

/// What the controller tracks: position, velocity and feed-forward acceleration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Position.
    pub p: Point3<f64>,
    /// Velocity.
    pub v: Vector3<f64>,
    /// Acceleration.
    pub a: Vector3<f64>,
}

fn normal3<R: Rng + ?Sized>(rng: &mut R) -> Vector3<f64> {
    Vector3::new(
        StandardNormal.sample(rng),
        StandardNormal.sample(rng),
        StandardNormal.sample(rng),
    )
}

/// The wind over the stage: a mean plus Ornstein–Uhlenbeck gusts (uniform in space).
#[derive(Debug, Clone, PartialEq)]
pub struct Wind {
    params: WindParams,
    gust: Vector3<f64>,
}

impl Wind {
    /// Wind at rest gusts (the gust state starts at a random stationary sample).
    pub fn new<R: Rng + ?Sized>(params: WindParams, rng: &mut R) -> Self {
        let s = params.gust_sigma;
        let g = normal3(rng);
        Self {
            params,
            gust: Vector3::new(g.x * s, g.y * s, g.z * s / 3.0),
        }
    }

    /// The mean wind (east, north), m/s: the wind without its gusts.
    pub fn mean(&self) -> [f64; 2] {
        self.params.mean
    }

    /// Current wind velocity, m/s.
    pub fn velocity(&self) -> Vector3<f64> {
        Vector3::new(self.params.mean[0], self.params.mean[1], 0.0) + self.gust
    }

    /// Advances the gusts by `h` seconds (exact OU discretisation).
    pub fn advance<R: Rng + ?Sized>(&mut self, h: f64, rng: &mut R) {
        let tau = self.params.gust_tau.max(1e-6);
        let decay = (-h / tau).exp();
        let s = self.params.gust_sigma * (1.0 - decay * decay).sqrt();
        let n = normal3(rng);
        self.gust = self.gust * decay + Vector3::new(n.x * s, n.y * s, n.z * s / 3.0);
    }
}

/// Acceleration of drag, `−k |v − w| (v − w)`.
fn drag(k: f64, v: &Vector3<f64>, wind: &Vector3<f64>) -> Vector3<f64> {
    let air = v - wind;
    -air * (k * air.norm())
}

/// Thrust acceleration that makes the body follow `r`; `horizontal = false` keeps the
/// attitude level (no horizontal thrust: a drone without GPS drifts with the wind).
pub fn control(
    s: &BodyState,
    r: &Reference,
    wind: &Vector3<f64>,
    air: &Airframe,
    ctl: &Controller,
    horizontal: bool,
) -> Vector3<f64> {
    let kp = ctl.omega * ctl.omega;
    let kd = 2.0 * ctl.zeta * ctl.omega;
    let a_des = r.a + (r.p - s.p) * kp + (r.v - s.v) * kd;
    let mut thrust = a_des + Vector3::new(0.0, 0.0, G) - drag(air.drag_k(), &s.v, wind);
    if !horizontal {
        thrust.x = 0.0;
        thrust.y = 0.0;
    }
    // Rotors only push "up" in the body frame: bounded tilt and total thrust.
    thrust.z = thrust.z.max(0.0);
    let xy = thrust.xy().norm();
    let max_xy = thrust.z * air.max_tilt.tan();
    if xy > max_xy && xy > 0.0 {
        let f = max_xy / xy;
        thrust.x *= f;
        thrust.y *= f;
    }
    let max = air.thrust_to_weight * G;
    let n = thrust.norm();
    if n > max {
        thrust *= max / n;
    }
    thrust
}

/// One semi-implicit Euler step of `h` seconds under `thrust` (plus `extra` acceleration).
pub fn integrate(
    s: &mut BodyState,
    thrust: &Vector3<f64>,
    extra: &Vector3<f64>,
    k: f64,
    wind: &Vector3<f64>,
    h: f64,
) {
    let a = thrust + extra + Vector3::new(0.0, 0.0, -G) + drag(k, &s.v, wind);
    s.v += a * h;
    s.p += s.v * h;
}

/// The failure responses the simulator knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureMode {
    /// Motors stopped: ballistic fall with drag and tumble.
    Drop,
    /// LAND mode; `gps = false` means no position hold (drifts with the wind).
    Land {
        /// Whether GPS still holds the position.
        gps: bool,
    },
    /// Return to launch: climb to RTL_ALT, fly home, land.
    Rtl,
}

impl FailureMode {
    /// The class label (`drop`, `land`, `rtl`), used only by evaluation.
    pub fn class(self) -> FailureClass {
        match self {
            Self::Drop => FailureClass::Drop,
            Self::Land { .. } => FailureClass::Land,
            Self::Rtl => FailureClass::Rtl,
        }
    }
}

/// The three classes of failure trajectories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureClass {
    /// Ballistic fall.
    Drop,
    /// LAND descent.
    Land,
    /// Return to launch.
    Rtl,
}

impl FailureClass {
    /// All classes.
    pub const ALL: [FailureClass; 3] = [Self::Drop, Self::Land, Self::Rtl];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Drop => "drop",
            Self::Land => "land",
            Self::Rtl => "rtl",
        }
    }
}

/// Moves a kinematic carrot toward `target` within speed and acceleration limits.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Carrot {
    p: Point3<f64>,
    v: Vector3<f64>,
    a: Vector3<f64>,
}

struct Limits {
    v_xy: f64,
    a_xy: f64,
    v_up: f64,
    v_dn: f64,
    a_z: f64,
}

impl Limits {
    /// ArduPilot's position-controller limits at altitude `z`: WPNAV speeds and
    /// accelerations, descending at LAND_SPEED_HIGH above LAND_ALT_LOW and LAND_SPEED below.
    fn ardupilot(ap: &ArduPilot, z: f64) -> Self {
        let v_dn = if z > ap.land_alt_low {
            ap.land_speed_high
        } else {
            ap.land_speed
        };
        Self {
            v_xy: ap.wpnav_speed,
            a_xy: ap.wpnav_accel,
            v_up: ap.wpnav_speed_up,
            v_dn,
            a_z: ap.wpnav_accel_z,
        }
    }
}

impl Carrot {
    fn advance(&mut self, target: &Point3<f64>, lim: &Limits, h: f64) {
        // Horizontal: head for the target, braking in time.
        let d = Vector2::new(target.x - self.p.x, target.y - self.p.y);
        let dist = d.norm();
        let speed = lim.v_xy.min((2.0 * lim.a_xy * dist).sqrt());
        let want_xy = if dist > 1e-9 {
            d * (speed / dist)
        } else {
            Vector2::zeros()
        };
        let dv = want_xy - self.v.xy();
        let dv = if dv.norm() > lim.a_xy * h {
            dv * (lim.a_xy * h / dv.norm())
        } else {
            dv
        };
        // Vertical: the same with separate up/down speeds.
        let dz = target.z - self.p.z;
        let vmax = if dz >= 0.0 { lim.v_up } else { lim.v_dn };
        let want_z = dz.signum() * vmax.min((2.0 * lim.a_z * dz.abs()).sqrt());
        let dvz = (want_z - self.v.z).clamp(-lim.a_z * h, lim.a_z * h);
        let new_v = Vector3::new(self.v.x + dv.x, self.v.y + dv.y, self.v.z + dvz);
        self.a = (new_v - self.v) / h;
        self.v = new_v;
        self.p += self.v * h;
    }

    fn reference(&self) -> Reference {
        Reference {
            p: self.p,
            v: self.v,
            a: self.a,
        }
    }
}

/// Phase of a return to launch.
#[derive(Debug, Clone, Copy, PartialEq)]
enum RtlPhase {
    Climb { alt: f64 },
    Return { alt: f64 },
    Loiter { until: f64 },
    Land,
}

/// The state of a failed drone's response.
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    mode: FailureMode,
    carrot: Carrot,
    /// Drop: Cd·A of the tumbling airframe relative to level flight.
    cd_mult: f64,
    /// Drop: tumble-induced lateral acceleration (OU state).
    lateral: Vector2<f64>,
    /// LAND with GPS / RTL final: where to land.
    land_xy: Vector2<f64>,
    home: Point3<f64>,
    rtl: RtlPhase,
}

impl Guidance {
    /// The response starting from `state`; `home` is the launch point.
    pub fn new<R: Rng + ?Sized>(
        mode: FailureMode,
        state: &BodyState,
        home: Point3<f64>,
        params: &SimParams,
        rng: &mut R,
    ) -> Self {
        let tb = &params.tumble;
        let cd_mult = 1.0 + tb.cd_area_spread * (2.0 * rng.random::<f64>() - 1.0);
        let l: Vector2<f64> = Vector2::new(StandardNormal.sample(rng), StandardNormal.sample(rng));
        let alt = state.p.z.max(params.ardupilot.rtl_alt);
        Self {
            mode,
            carrot: Carrot {
                p: state.p,
                v: state.v,
                a: Vector3::zeros(),
            },
            cd_mult,
            lateral: l * tb.lateral_sigma,
            land_xy: state.p.xy().coords,
            home,
            rtl: RtlPhase::Climb { alt },
        }
    }

    /// The failure mode.
    pub fn mode(&self) -> FailureMode {
        self.mode
    }

    /// Advances the failed drone by `h` seconds at time `t`.
    pub fn step<R: Rng + ?Sized>(
        &mut self,
        s: &mut BodyState,
        wind: &Vector3<f64>,
        params: &SimParams,
        t: f64,
        h: f64,
        rng: &mut R,
    ) {
        let air = &params.airframe;
        let ap = &params.ardupilot;
        match self.mode {
            FailureMode::Drop => {
                let Tumble {
                    lateral_sigma,
                    lateral_tau,
                    ..
                } = params.tumble;
                let decay = (-h / lateral_tau.max(1e-6)).exp();
                let sd = lateral_sigma * (1.0 - decay * decay).sqrt();
                let n = Vector2::new(StandardNormal.sample(rng), StandardNormal.sample(rng));
                self.lateral = self.lateral * decay + n * sd;
                let extra = Vector3::new(self.lateral.x, self.lateral.y, 0.0);
                integrate(s, &Vector3::zeros(), &extra, air.drag_k() * self.cd_mult, wind, h);
            }
            FailureMode::Land { gps } => {
                let target = Point3::new(self.land_xy.x, self.land_xy.y, 0.0);
                let lim = Limits::ardupilot(ap, self.carrot.p.z);
                if !gps {
                    // No position estimate: the carrot only descends; horizontally the
                    // drone keeps a level attitude and goes with the wind.
                    self.carrot.p.x = s.p.x;
                    self.carrot.p.y = s.p.y;
                    self.carrot.v.x = s.v.x;
                    self.carrot.v.y = s.v.y;
                }
                self.carrot.advance(&target, &lim, h);
                let thrust = control(s, &self.carrot.reference(), wind, air, &params.controller, gps);
                integrate(s, &thrust, &Vector3::zeros(), air.drag_k(), wind, h);
            }
            FailureMode::Rtl => {
                let z = self.carrot.p.z;
                let target = match self.rtl {
                    RtlPhase::Climb { alt } => {
                        if z >= alt - 0.05 {
                            self.rtl = RtlPhase::Return { alt };
                        }
                        Point3::new(self.land_xy.x, self.land_xy.y, alt)
                    }
                    RtlPhase::Return { alt } => {
                        let d = (self.home.xy() - self.carrot.p.xy()).norm();
                        if d < 0.2 && self.carrot.v.xy().norm() < 0.2 {
                            self.rtl = RtlPhase::Loiter {
                                until: t + ap.rtl_loit_time,
                            };
                            self.land_xy = self.home.xy().coords;
                        }
                        Point3::new(self.home.x, self.home.y, alt)
                    }
                    RtlPhase::Loiter { until } => {
                        if t >= until {
                            self.rtl = RtlPhase::Land;
                        }
                        self.carrot.p
                    }
                    RtlPhase::Land => Point3::new(self.home.x, self.home.y, self.home.z),
                };
                let lim = Limits::ardupilot(ap, z);
                self.carrot.advance(&target, &lim, h);
                let thrust = control(s, &self.carrot.reference(), wind, air, &params.controller, true);
                integrate(s, &thrust, &Vector3::zeros(), air.drag_k(), wind, h);
            }
        }
    }
}
