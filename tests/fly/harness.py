"""Two simulated aircraft and a target, speaking MAVLink (pymavlink) over
UDP on loopback to `tandem fly`: an independent peer for its end-to-end
test.

Dynamics (flight seconds, integrated at 20 ms; simple but the models'
own kinematics, SPEC 2):
- each UAV flies a coordinated turn at constant airspeed `uav.airspeed_mean`:
  dx/dt = s cos psi, dy/dt = s sin psi, dpsi/dt = -(g/s) tan(phi), with the
  roll phi following the last commanded roll as a first-order lag of
  0.25 s (within a degree of the setpoint after one 2 s period, like the
  roll library's trajectories);
- the target is a unicycle at constant speed whose turn rate is redrawn
  every Ts from a symmetric triangle on [-wbar, wbar] (SPEC 2.2 with a = 0).

World frame: x east, y north (m) about an origin; headings
counter-clockwise from east. MAVLink: lat/lon in degE7 (equirectangular
about the origin), velocities north/east, compass headings, roll positive
right wing down.

Each UAV has its own UDP socket (as a real aircraft would), so the runtime
answers each at its own address. Scenario knobs (flight seconds) make
UAV 2 fall silent, freeze the target's fix, and send garbage datagrams.
"""

import math
import os
import random
import socket
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

EARTH_RADIUS_M = 6_371_008.8
G = 9.81


def wrap(a):
    """Angle into [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def roll_of_quaternion(q):
    w, x, y, z = q
    return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))


def relative_state(uav, target):
    """SPEC 3: a UAV relative to the target in the target's frame."""
    c, s = math.cos(target["psi"]), math.sin(target["psi"])
    dx, dy = uav["x"] - target["x"], uav["y"] - target["y"]
    return (c * dx + s * dy, -s * dx + c * dy, math.degrees(wrap(uav["psi"] - target["psi"])))


def model_of(cfg, v=8.5):
    """The harness's model from a config (its TOML as a dict): the UAVs'
    airspeed, period and altitudes; the target at speed `v` (m/s) with the
    config's turn limits."""
    return {
        "airspeed": cfg["uav"]["airspeed_mean"],
        "ts": cfg["timing"]["ts"],
        "altitudes": cfg["uav"]["altitudes"],
        "v": v,
        "turn_radius_min": cfg["target"]["turn_radius_min"],
        "turn_rate_max": cfg["target"]["turn_rate_max"],
    }


class Harness:
    def __init__(self, port, cfg, origin=(47.0, 8.0), seed=7, scale=10.0,
                 sysids=(1, 2, 3), uav2_silent=None, target_frozen=None,
                 garbage_every_s=2.0, garbage_until=math.inf, telemetry_hz=10.0,
                 reversed_roll=()):
        self.scale = scale
        self.origin = origin
        self.cos_lat0 = math.cos(math.radians(origin[0]))
        self.airspeed = cfg["airspeed"]
        self.ts = cfg["ts"]
        self.altitudes = cfg["altitudes"]
        self.target_alt_msl = 100.0
        self.rng = random.Random(seed)
        self.wbar = min(cfg["v"] / cfg["turn_radius_min"], cfg["turn_rate_max"])
        self.uav2_silent = uav2_silent
        self.target_frozen = target_frozen
        self.garbage_every_s = garbage_every_s
        self.garbage_until = garbage_until
        self.telemetry_dt = 1.0 / telemetry_hz
        self.sysids = sysids
        # Aircraft whose autopilot flies the opposite of the commanded roll
        # (a reversed sign): the runtime must notice.
        self.reversed_roll = set(reversed_roll)
        self.statustexts = []  # (sim_t, uav index, text)
        # Target at the origin heading east; UAVs near it (the state of
        # the README's query example).
        self.target = {"x": 0.0, "y": 0.0, "psi": 0.0, "v": cfg["v"], "w": 0.0}
        self.uavs = [
            {"x": 60.0, "y": 10.0, "psi": math.radians(-90), "phi": 0.0, "cmd": 0.0},
            {"x": -20.0, "y": 70.0, "psi": math.radians(45), "phi": math.radians(15), "cmd": math.radians(15)},
        ]
        self.links = [
            mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=s, source_component=1)
            for s in sysids
        ]
        self.garbage_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port = port
        self.commands = []     # (sim_t, uav index, roll deg, time_boot_ms, type_mask, target_system)
        self.truth = []        # (unix time, sim_t, [rel1, rel2], v)
        # Each burst's true poses by its sender timestamp (ms of flight
        # time), so a logged state can be checked against the exact fixes
        # it was built from: {ms: ([uav1, uav2], target)}.
        self.sent = {}
        self.garbage_sent = 0
        self.frozen_fix = None

    def lat_lon(self, x, y):
        k = EARTH_RADIUS_M * math.pi / 180
        return (self.origin[0] + y / k, self.origin[1] + x / (k * self.cos_lat0))

    def step(self, dt):
        t = self.target
        t["x"] += t["v"] * math.cos(t["psi"]) * dt
        t["y"] += t["v"] * math.sin(t["psi"]) * dt
        t["psi"] = wrap(t["psi"] + t["w"] * dt)
        s = self.airspeed
        for u in self.uavs:
            u["phi"] += (u["cmd"] - u["phi"]) * min(1.0, dt / 0.25)
            u["psi"] = wrap(u["psi"] - G / s * math.tan(u["phi"]) * dt)
            u["x"] += s * math.cos(u["psi"]) * dt
            u["y"] += s * math.sin(u["psi"]) * dt

    def in_window(self, window, sim_t):
        return window is not None and window[0] <= sim_t < window[1]

    def send_telemetry(self, sim_t):
        ms = int(sim_t * 1000)
        for j, u in enumerate(self.uavs):
            if j == 1 and self.in_window(self.uav2_silent, sim_t):
                continue
            # Clock skew on purpose: UAV 2's boot clock is 3e9 ms ahead.
            boot = ms + (3_000_000_000 if j == 1 else 0)
            lat, lon = self.lat_lon(u["x"], u["y"])
            vn, ve = self.airspeed * math.sin(u["psi"]), self.airspeed * math.cos(u["psi"])
            compass = (90.0 - math.degrees(u["psi"])) % 360.0
            alt = self.target_alt_msl + self.altitudes[j]
            mav = self.links[j].mav
            mav.global_position_int_send(
                boot, int(round(lat * 1e7)), int(round(lon * 1e7)), int(alt * 1000),
                int(self.altitudes[j] * 1000), int(round(vn * 100)), int(round(ve * 100)), 0,
                int(compass * 100) % 36000)
            mav.attitude_send(boot, u["phi"], 0.0, math.radians(compass), 0.0, 0.0, 0.0)
        t = self.target
        if self.in_window(self.target_frozen, sim_t):
            # The tracker keeps re-sending its last estimate unchanged.
            fix = self.frozen_fix
        else:
            lat, lon = self.lat_lon(t["x"], t["y"])
            vn, ve = t["v"] * math.sin(t["psi"]), t["v"] * math.cos(t["psi"])
            fix = (10**12 + ms, int(round(lat * 1e7)), int(round(lon * 1e7)), vn, ve)
            self.frozen_fix = fix
        stamp, lat7, lon7, vn, ve = fix
        self.links[2].mav.follow_target_send(
            stamp, 0b11, lat7, lon7, self.target_alt_msl, [vn, ve, 0.0], [0.0] * 3,
            [0.0] * 4, [0.0] * 3, [0.0] * 3, 0)
        rels = [relative_state(u, t) for u in self.uavs]
        self.truth.append((time.time(), sim_t, rels, t["v"]))
        self.sent[ms] = ([dict(u) for u in self.uavs], dict(t))

    def send_garbage(self):
        kind = self.garbage_sent % 4
        if kind == 0:
            data = bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(1, 300)))
            # A random datagram could hold a valid frame only by a CRC
            # accident (1 in 65,536 per candidate); make sure it holds no
            # MAVLink start byte at all.
            data = bytes(b for b in data if b not in (0xFD, 0xFE)) or b"\x00"
        elif kind == 1:
            # A real frame cut short.
            msg = self.links[0].mav.attitude_encode(1, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0)
            data = msg.pack(self.links[0].mav)[:10]
        elif kind == 2:
            # A frame with a flipped payload byte: the CRC fails.
            msg = self.links[0].mav.global_position_int_encode(1, 0, 0, 0, 0, 0, 0, 0, 0)
            b = bytearray(msg.pack(self.links[0].mav))
            b[12] ^= 0xFF
            data = bytes(b)
        else:
            data = b"GET / HTTP/1.1\r\nHost: tandem\r\n\r\n"
        self.garbage_sock.sendto(data, ("127.0.0.1", self.port))
        self.garbage_sent += 1

    def poll_commands(self, sim_t):
        for j in range(2):
            while True:
                m = self.links[j].recv_match(type=["SET_ATTITUDE_TARGET", "STATUSTEXT"], blocking=False)
                if m is None:
                    break
                if m.get_type() == "STATUSTEXT":
                    self.statustexts.append((sim_t, j, m.text))
                    continue
                roll = roll_of_quaternion(m.q)
                self.uavs[j]["cmd"] = -roll if j in self.reversed_roll else roll
                self.commands.append((sim_t, j, math.degrees(roll), m.time_boot_ms, m.type_mask, m.target_system))

    def run(self, seconds, alive=lambda: True):
        """Runs `seconds` of flight time (scaled), or until `alive()` fails."""
        t0 = time.monotonic()
        sim_prev = 0.0
        next_tel = 0.0
        next_turn = self.ts
        next_garbage = self.garbage_every_s
        while alive():
            sim_t = (time.monotonic() - t0) * self.scale
            if sim_t >= seconds:
                break
            while sim_prev < sim_t:
                dt = min(0.02, sim_t - sim_prev)
                self.step(dt)
                sim_prev += dt
            if sim_t >= next_turn:
                self.target["w"] = self.rng.triangular(-self.wbar, self.wbar, 0.0)
                next_turn += self.ts
            self.poll_commands(sim_t)
            if sim_t >= next_tel:
                self.send_telemetry(sim_t)
                next_tel += self.telemetry_dt
            if self.garbage_every_s and next_garbage <= sim_t < self.garbage_until:
                self.send_garbage()
                next_garbage += self.garbage_every_s
            time.sleep(0.001)
        # Commands still in flight.
        time.sleep(0.05)
        self.poll_commands(sim_prev)


def main():
    """Flies the harness against a running `tandem fly` (for latency
    measurements by hand): python tests/fly/harness.py --port P --config C."""
    import argparse
    import tomllib

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--port", type=int, required=True, help="the UDP port `tandem fly --listen` uses")
    ap.add_argument("--config", required=True, help="the policy's config TOML (`tandem config show`)")
    ap.add_argument("--seconds", type=float, default=60.0, help="flight seconds to fly")
    ap.add_argument("--scale", type=float, default=1.0, help="as `tandem fly --time-scale`")
    ap.add_argument("--telemetry-hz", type=float, default=10.0, help="telemetry rate, flight time")
    a = ap.parse_args()
    with open(a.config, "rb") as f:
        cfg = tomllib.load(f)
    h = Harness(a.port, model_of(cfg), scale=a.scale, garbage_every_s=0.0, telemetry_hz=a.telemetry_hz)
    h.run(a.seconds)
    print(f"{len(h.commands)} commands received, {len(h.truth)} telemetry bursts sent")


if __name__ == "__main__":
    main()
