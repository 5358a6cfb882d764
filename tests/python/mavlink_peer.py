#!/usr/bin/env python3
"""An independent MAVLink 2 peer for ShowGuard's telemetry stage (pymavlink).

Sends, at 10 Hz for --duration seconds, HEARTBEAT plus a position stream for --drones
drones (system id i + 1, component 1): GLOBAL_POSITION_INT for even drones,
LOCAL_POSITION_NED for odd ones. Drone i hovers at a fixed ENU position (x, y, z) of a
5 m grid; the geodetic coordinates come from this file's own WGS84 conversion. Drone
--land-drone switches its mode to LAND (ArduCopter custom_mode 9) after --land-at
seconds. Writes the ENU positions it sent to --out (JSON: {"drones": [[x, y, z], ...]}).
"""

import argparse
import json
import math
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

A = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)


def ecef(lat, lon, h):
    lat, lon = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
    return (
        (n + h) * math.cos(lat) * math.cos(lon),
        (n + h) * math.cos(lat) * math.sin(lon),
        (n * (1.0 - E2) + h) * math.sin(lat),
    )


def enu_to_geodetic(origin, e, n, u):
    lat0, lon0, h0 = origin
    x0, y0, z0 = ecef(lat0, lon0, h0)
    sl, cl = math.sin(math.radians(lat0)), math.cos(math.radians(lat0))
    so, co = math.sin(math.radians(lon0)), math.cos(math.radians(lon0))
    x = x0 - so * e - sl * co * n + cl * co * u
    y = y0 + co * e - sl * so * n + cl * so * u
    z = z0 + cl * n + sl * u
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - E2))
    h = 0.0
    for _ in range(8):
        nn = A / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - nn
        lat = math.atan2(z, p * (1.0 - E2 * nn / (nn + h)))
    return math.degrees(lat), math.degrees(lon), h


class Out:
    """A file-like object pymavlink writes frames to: one datagram per frame."""

    def __init__(self, sock, addr):
        self.sock, self.addr = sock, addr

    def write(self, buf):
        self.sock.sendto(bytes(buf), self.addr)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--drones", type=int, default=50)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--land-drone", type=int, default=7)
    ap.add_argument("--land-at", type=float, default=2.0)
    ap.add_argument("--origin", type=float, nargs=3, required=True, metavar=("LAT", "LON", "ALT"))
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out = Out(sock, ("127.0.0.1", a.port))
    links = []
    enu = []
    for i in range(a.drones):
        m = mavlink2.MAVLink(out, srcSystem=i + 1, srcComponent=1)
        links.append(m)
        enu.append(((i % 10) * 5.0 - 22.5, (i // 10) * 5.0 - 10.0, 30.0 + 0.25 * i))
    armed = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    t0 = time.monotonic()
    k = 0
    while True:
        t = time.monotonic() - t0
        if t >= a.duration:
            break
        t_ms = int(t * 1000)
        for i, m in enumerate(links):
            mode = 9 if (i == a.land_drone and t >= a.land_at) else 4
            m.heartbeat_send(
                mavlink2.MAV_TYPE_QUADROTOR,
                mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                armed,
                mode,
                mavlink2.MAV_STATE_ACTIVE,
            )
            e, n, u = enu[i]
            if i % 2 == 0:
                lat, lon, h = enu_to_geodetic(a.origin, e, n, u)
                m.global_position_int_send(
                    t_ms, round(lat * 1e7), round(lon * 1e7), round(h * 1000), round(u * 1000), 0, 0, 0, 65535
                )
            else:
                m.local_position_ned_send(t_ms, n, e, -u, 0.0, 0.0, 0.0)
        k += 1
        time.sleep(max(0.0, t0 + k * 0.1 - time.monotonic()))
    with open(a.out, "w") as f:
        json.dump({"drones": enu}, f)


if __name__ == "__main__":
    main()
