"""Roll libraries for Tandem: recorded from a flight model, cut from a flight log.

A roll library holds, for every roll level ``r`` of the config's roll set and
every allowed setpoint ``u`` (``|u - r| <= roll_step_deg``), sampled step
responses ``phi(t)`` over one hold period ``[0, Ts]`` on a uniform grid, each
starting at ``r``. Tandem imports it as CSV (``r_deg,u_deg,traj,t_s,phi_deg``)
below an optional metadata header::

    # tandem-roll-library: aircraft=J3Cub airspeed_mps=22.0 autopilot=roll-hold-v1 seed=1 tool=jsbsim-1.3.3

The CLI keeps the header (it is part of the library's content hash) and
refuses a library whose ``airspeed_mps`` is not the config's
``uav.airspeed_mean`` (docs/aircraft.md).

Two sources, one output (:class:`Library`, written by :meth:`Library.write_csv`):

- :func:`record_jsbsim`: a JSBSim aircraft (``pip install tandem[jsbsim]``)
  flown by :class:`RollHoldAutopilot` (or your controller), under seeded
  Dryden turbulence; :func:`record` does the same for any step-response
  function (your own simulator).
- :func:`cut_log` / :func:`read_log_csv` / :func:`read_mavlink_log`: step
  responses cut out of a flight log of (time, commanded roll, measured roll).

Everything is deterministic given the seed (JSBSim's turbulence included:
its random seed is set per trajectory).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import sys
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

COLUMNS = "r_deg,u_deg,traj,t_s,phi_deg"
HEADER_PREFIX = "# tandem-roll-library:"
#: The importer's tolerance on "the first sample is r", deg (START_TOL_DEG in
#: shared/src/model/roll.rs).
START_TOL_DEG = 0.01
_KEY = re.compile(r"^[A-Za-z0-9_.-]+$")

Pair = Tuple[float, float]


@dataclass(frozen=True)
class RollSpec:
    """What a library must cover: the config's roll set ``uav.roll_set_deg``,
    ``uav.roll_step_deg`` (``Delta``), ``timing.ts`` and the grid step
    (``roll_library.grid_dt``, at most 0.05 s)."""

    roll_set_deg: Tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 30.0)
    roll_step_deg: float = 15.0
    ts: float = 2.0
    grid_dt: float = 0.05

    def __post_init__(self):
        n = self.ts / self.grid_dt
        if not (self.ts > 0 and self.grid_dt > 0 and abs(n - round(n)) < 1e-9 * max(1.0, n)):
            raise ValueError(f"grid_dt = {self.grid_dt} s must divide ts = {self.ts} s")

    @property
    def n_grid(self) -> int:
        """Samples per trajectory (both ends included)."""
        return int(round(self.ts / self.grid_dt)) + 1

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_grid) * self.grid_dt

    def pairs(self) -> List[Pair]:
        """Every ``(r, u)`` with ``u`` in ``U(r)``, in the importer's order."""
        rs = sorted(self.roll_set_deg)
        return [(r, u) for r in rs for u in rs if abs(u - r) <= self.roll_step_deg + 1e-9]

    @classmethod
    def from_config(cls, path: str) -> Tuple["RollSpec", dict]:
        """The spec of a Tandem config file (TOML, e.g. ``tandem config show
        --preset quick > quick.toml``) and its ``[uav]`` table (for
        ``airspeed_mean``). Needs Python 3.11+ (tomllib)."""
        import tomllib

        with open(path, "rb") as f:
            c = tomllib.load(f)
        spec = cls(
            roll_set_deg=tuple(float(x) for x in c["uav"]["roll_set_deg"]),
            roll_step_deg=float(c["uav"]["roll_step_deg"]),
            ts=float(c["timing"]["ts"]),
            grid_dt=float(c["roll_library"]["grid_dt"]),
        )
        return spec, c["uav"]


@dataclass
class Library:
    """Step responses per ``(r, u)`` (deg, on ``spec.times``) and metadata."""

    spec: RollSpec
    responses: Dict[Pair, List[np.ndarray]] = field(default_factory=dict)
    meta: Dict[str, str] = field(default_factory=dict)

    def check(self) -> None:
        """The importer's rules that do not need a config's trajectory count:
        every pair present, one count for all, samples on the grid, finite,
        within (-90, 90), starting within START_TOL_DEG of r."""
        counts = set()
        for r, u in self.spec.pairs():
            trs = self.responses.get((r, u), [])
            if not trs:
                raise ValueError(f"no trajectory for (r, u) = ({r}, {u}) deg")
            counts.add(len(trs))
            for j, phi in enumerate(trs):
                what = f"trajectory {j} of ({r} -> {u} deg)"
                if phi.shape != (self.spec.n_grid,):
                    raise ValueError(f"{what} has {phi.shape} samples, expected ({self.spec.n_grid},)")
                if not np.all(np.isfinite(phi)) or np.any(np.abs(phi) >= 90):
                    raise ValueError(f"{what} has a sample that is not finite or not within (-90, 90)")
                if abs(phi[0] - r) > START_TOL_DEG:
                    raise ValueError(f"{what} starts at {phi[0]}, not within {START_TOL_DEG} deg of r = {r}")
        if len(counts) > 1:
            raise ValueError(f"trajectory counts differ between (r, u) pairs: {sorted(counts)}")
        for k, v in self.meta.items():
            if not _KEY.match(k) or not v or any(ch.isspace() for ch in str(v)) or "=" in k:
                raise ValueError(f"metadata {k!r}={v!r}: keys are [A-Za-z0-9_.-], values non-empty without spaces")

    @property
    def trajectories(self) -> int:
        return len(next(iter(self.responses.values()), []))

    def to_csv(self) -> str:
        """Tandem's CSV, the metadata header first (keys sorted, as the CLI
        writes it back); ``repr`` floats round-trip exactly."""
        self.check()
        out = []
        if self.meta:
            out.append(HEADER_PREFIX + "".join(f" {k}={self.meta[k]}" for k in sorted(self.meta)))
        out.append(COLUMNS)
        t = self.spec.times
        for r, u in self.spec.pairs():
            for j, phi in enumerate(self.responses[(r, u)]):
                out.extend(f"{_num(r)},{_num(u)},{j},{_num(t[i])},{_num(phi[i])}" for i in range(len(phi)))
        return "\n".join(out) + "\n"

    def write_csv(self, path: str) -> None:
        with open(path, "w", encoding="utf-8", newline="\n") as f:
            f.write(self.to_csv())


def _num(x: float) -> str:
    """Shortest round-trip text, integers without a trailing ``.0`` (as the CLI prints)."""
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


def read_csv(path: str, spec: RollSpec) -> Library:
    """Reads a library CSV (with or without the metadata header) onto
    ``spec``'s grid; a light reader for analysis, not the importer (use the
    CLI, ``tandem roll-library --config``, for the full checks)."""
    meta: Dict[str, str] = {}
    rows: Dict[Tuple[Pair, int], List[Tuple[float, float]]] = {}
    seen_header = False
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s:
                continue
            if not seen_header:
                if s.startswith(HEADER_PREFIX):
                    for tok in s[len(HEADER_PREFIX):].split():
                        k, _, v = tok.partition("=")
                        meta[k] = v
                    continue
                if s.startswith("#"):
                    continue
                if s.replace(" ", "") != COLUMNS:
                    raise ValueError(f"{path}, line {n}: header must be `{COLUMNS}`")
                seen_header = True
                continue
            r, u, j, t, phi = s.split(",")
            rows.setdefault(((float(r), float(u)), int(j)), []).append((float(t), float(phi)))
    lib = Library(spec, meta=meta)
    for (pair, _), samples in sorted(rows.items()):
        samples.sort()
        lib.responses.setdefault(pair, []).append(np.array([p for _, p in samples]))
    return lib


def _seed(*parts) -> int:
    """A 32-bit seed from (seed, purpose, ids): SHA-256, so nearby seeds
    give unrelated streams and the result does not depend on Python's hash."""
    h = hashlib.sha256("\0".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


# --------------------------------------------------------------------------
# Recording from a simulator

StepResponse = Callable[[float, float, int], np.ndarray]


def record(
    step_response: StepResponse,
    spec: RollSpec,
    trajectories: int,
    seed: int,
    meta: Optional[Dict[str, str]] = None,
) -> Library:
    """Calls ``step_response(r_deg, u_deg, seed) -> phi_deg`` (samples on
    ``spec.times``, ``phi[0]`` the roll held before the step) ``trajectories``
    times per allowed pair, each with its own seed derived from ``seed``,
    ``r``, ``u`` and the trajectory index. The residual start offset
    ``phi[0] - r`` is subtracted from the whole response (a constant shift
    that keeps its shape) and ``phi[0]`` set to ``r`` exactly; the largest
    offset removed is written as ``start_offset_max_deg``."""
    if trajectories < 1:
        raise ValueError("trajectories must be at least 1")
    lib = Library(spec, meta=dict(meta or {}))
    worst = 0.0
    for r, u in spec.pairs():
        out = []
        for j in range(trajectories):
            phi = np.asarray(step_response(r, u, _seed(seed, "roll", r, u, j)), dtype=float)
            if phi.shape != (spec.n_grid,):
                raise ValueError(f"step_response({r}, {u}) returned {phi.shape} samples, expected ({spec.n_grid},)")
            off = phi[0] - r
            worst = max(worst, abs(off))
            phi = phi - off
            phi[0] = r
            out.append(phi)
        lib.responses[(r, u)] = out
    lib.meta.setdefault("seed", str(seed))
    lib.meta["start_offset_max_deg"] = f"{worst:.4f}"
    lib.check()
    return lib


@dataclass
class Conditions:
    """The flight conditions of a JSBSim recording.

    ``turbulence``: Dryden turbulence (JSBSim's MIL-F-8785C model,
    ``atmosphere/turb-type`` 3) with ``severity`` its probability-of-
    exceedance index (1 = light ... 7) and ``wind_20ft_mps`` the wind at 20 ft
    that sets its low-altitude intensity; the turbulence is seeded per
    trajectory. ``weight_kg``: the pilot station's point mass, fixed, or a
    ``(lo, hi)`` range drawn uniformly per trajectory (seeded); None keeps
    the aircraft file's."""

    airspeed_mps: float = 22.0
    altitude_m: float = 300.0
    turbulence: bool = True
    severity: int = 1
    wind_20ft_mps: float = 7.5
    weight_kg: Optional[object] = None

    def tag(self) -> str:
        t = f"dryden-sev{self.severity}-w20ft{self.wind_20ft_mps:g}" if self.turbulence else "off"
        return t


class RollHoldAutopilot:
    """The roll-hold autopilot: bank hold on the ailerons, sideslip on the
    rudder, altitude on the elevator and airspeed on the throttle, each
    around the trimmed controls (angles in rad, rates in rad/s, JSBSim's
    normalised commands: aileron + rolls right, elevator + pitches down).

    - aileron ``= a0 + kp e + ki int(e) - kd p + kff (phi_c - phi0)``,
      ``e = phi_c - phi``: PID on the bank error, the integrator running only
      within ``int_band_deg`` of the setpoint (no windup during a step), with
      a feed-forward on the bank setpoint (the J3Cub holds a bank with
      opposite aileron, about -0.35 per rad in its turn trims, so the
      integrator need not find it after every step);
    - rudder ``= r0 - kbeta beta - kr (r - r_turn) - kari (aileron - a0)``:
      coordination (beta to 0; a weak loop let adverse yaw build 4 deg of
      sideslip whose decay rolled the J3Cub 2 deg past its setpoint), an
      optional yaw damper about the steady turn rate ``r_turn = g tan(phi) /
      V`` and an optional aileron-rudder interconnect (both off by default);
    - elevator ``= e0 - ktheta (theta_c - theta) - kbank dn + kq (q -
      r_turn sin(phi))``, ``theta_c = theta0 + kh (h_c - h) - khd hdot + khi
      int(h_c - h)``: altitude through pitch, a feed-forward on the extra load
      factor ``dn = 1/cos(phi) - 1/cos(phi0)`` of a level turn, pitch rate
      damped about the turn's own (damping all of it pushed the nose down);
    - throttle ``= t0 + kv E + kvi int(E) + kbank_t dn``, ``E = (V_c - V) +
      g (h_c - h) / V_c``: PI on total energy, so a descent that trades
      height for speed adds power.

    ``reset`` takes the references (``a0, e0, r0, t0, theta0, phi0``, the
    altitude and the airspeed) from the trim, which :class:`JSBSimRecorder`
    does in a coordinated level turn at the start bank ``r``. The defaults
    were chosen for the J3Cub at 22 m/s (without turbulence, 15-deg steps:
    time to 90% 0.72 s, within 0.6 deg of the setpoint at 2 s; airspeed
    held within 0.05 m/s); another aircraft or speed may need its own.
    """

    name = "roll-hold-v1"

    def __init__(self, kp=5.0, ki=1.0, kd=0.3, kff=-0.35, kbeta=10.0, kr=0.0,
                 kh=0.01, khd=0.02, khi=0.002, ktheta=2.0, kbank=2.5, kbank_t=0.6, kq=0.4, kv=0.08, kvi=0.03,
                 int_band_deg=2.0, kari=0.0):
        self.int_band = math.radians(int_band_deg)
        self.g = dict(kp=kp, ki=ki, kd=kd, kff=kff, kbeta=kbeta, kr=kr, kh=kh, khd=khd,
                      khi=khi, ktheta=ktheta, kbank=kbank, kbank_t=kbank_t, kq=kq, kv=kv, kvi=kvi, kari=kari)

    def reset(self, fdm, dt: float) -> None:
        """At trim: the trimmed controls, altitude and airspeed are the holds' references."""
        self.dt = dt
        self.a0 = fdm["fcs/aileron-cmd-norm"]
        self.e0 = fdm["fcs/elevator-cmd-norm"]
        self.r0 = fdm["fcs/rudder-cmd-norm"]
        self.t0 = fdm["fcs/throttle-cmd-norm"]
        self.theta0 = math.radians(fdm["attitude/theta-deg"])
        self.phi0 = math.radians(fdm["attitude/phi-deg"])
        self.h_c = fdm["position/h-sl-ft"] * 0.3048
        self.v_c = fdm["velocities/vt-fps"] * 0.3048
        self.i_phi = 0.0
        self.i_v = 0.0
        self.i_h = 0.0

    def __call__(self, fdm, phi_cmd_deg: float) -> None:
        g = self.g
        phi = math.radians(fdm["attitude/phi-deg"])
        phi_c = math.radians(phi_cmd_deg)
        e = phi_c - phi
        if abs(e) < self.int_band:  # conditional integration: no windup during a step
            self.i_phi = min(max(self.i_phi + e * self.dt, -0.5), 0.5)
        p = fdm["velocities/p-rad_sec"]
        ail = self.a0 + g["kp"] * e + g["ki"] * self.i_phi - g["kd"] * p + g["kff"] * (phi_c - self.phi0)
        v = fdm["velocities/vt-fps"] * 0.3048
        beta = math.radians(fdm["aero/beta-deg"])
        r_turn = 9.80665 * math.tan(phi) / max(v, 1.0)
        rud = (self.r0 - g["kbeta"] * beta - g["kr"] * (fdm["velocities/r-rad_sec"] - r_turn * math.cos(phi))
               - g["kari"] * (ail - self.a0))
        # Extra load factor of a level turn at this bank over the trimmed one.
        load = 1 / math.cos(phi) - 1 / math.cos(self.phi0)
        eh = self.h_c - fdm["position/h-sl-ft"] * 0.3048
        hdot = fdm["velocities/h-dot-fps"] * 0.3048
        self.i_h = min(max(self.i_h + eh * self.dt, -50.0), 50.0)
        theta_c = self.theta0 + g["kh"] * eh - g["khd"] * hdot + g["khi"] * self.i_h
        theta = math.radians(fdm["attitude/theta-deg"])
        # Pitch rate damped about the steady turn's (a banked turn pitches
        # the body at r_turn sin(phi): damping it all pushed the nose down).
        q_turn = r_turn * math.sin(phi)
        elev = (self.e0 - g["ktheta"] * (theta_c - theta) - g["kbank"] * load
                + g["kq"] * (fdm["velocities/q-rad_sec"] - q_turn))
        ev = self.v_c - v
        # Throttle on total energy: speed error plus altitude error (as speed
        # squared / 2g), so a descent that trades height for speed adds power.
        e_energy = ev + 9.80665 * eh / max(self.v_c, 1.0)
        self.i_v = min(max(self.i_v + e_energy * self.dt, -20.0), 20.0)
        thr = self.t0 + g["kv"] * e_energy + g["kvi"] * self.i_v + g["kbank_t"] * load
        clip = lambda x, lo=-1.0: min(max(x, lo), 1.0)
        fdm["fcs/aileron-cmd-norm"] = clip(ail)
        fdm["fcs/rudder-cmd-norm"] = clip(rud)
        fdm["fcs/elevator-cmd-norm"] = clip(elev)
        fdm["fcs/throttle-cmd-norm"] = clip(thr, 0.0)


class _quiet_stdout:
    """Silences file descriptor 1 (JSBSim's C++ prints to it) for a block."""

    def __enter__(self):
        sys.stdout.flush()
        self.saved = os.dup(1)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.close(null)

    def __exit__(self, *exc):
        os.dup2(self.saved, 1)
        os.close(self.saved)
        return False


class JSBSimRecorder:
    """Step responses of a JSBSim aircraft flown by an autopilot.

    Each response: the aircraft is trimmed in a coordinated level turn at
    bank ``r`` (JSBSim's turn trim) at ``conditions.airspeed_mps`` (true
    airspeed) and ``altitude_m``, the turbulence is switched on, the
    autopilot holds bank ``r`` for at least ``settle_min_s`` and until the
    bank is within ``settle_tol_deg`` of ``r`` with roll rate under
    ``settle_rate_dps`` (at most ``settle_max_s``, else an error), then the
    setpoint steps to ``u`` at t = 0 and the bank is sampled on the grid
    over ``[0, Ts]``. The simulation step is ``grid_dt / substeps``.

    ``autopilot``: a :class:`RollHoldAutopilot` (the default) or your own
    controller, any callable ``(fdm, phi_cmd_deg) -> None`` that sets
    ``fdm``'s ``fcs/*-cmd-norm`` properties, with an optional
    ``reset(fdm, dt)`` called at trim and an optional ``name`` written to
    the header.
    """

    def __init__(self, aircraft: str = "J3Cub", conditions: Optional[Conditions] = None,
                 autopilot=None, substeps: int = 6, settle_min_s: float = 2.0,
                 settle_max_s: float = 30.0, settle_tol_deg: float = 0.3, settle_rate_dps: float = 1.0,
                 root_dir: Optional[str] = None):
        try:
            import jsbsim
        except ImportError as e:  # the optional extra
            raise ImportError("JSBSim is not installed: pip install 'tandem[jsbsim]' (or pip install jsbsim)") from e
        self.jsbsim = jsbsim
        self.aircraft = aircraft
        self.conditions = conditions or Conditions()
        self.autopilot = autopilot if autopilot is not None else RollHoldAutopilot()
        self.substeps = substeps
        self.settle = (settle_min_s, settle_max_s, settle_tol_deg, settle_rate_dps)
        self.root_dir = root_dir
        self._fdm = None

    def _new_fdm(self, dt: float):
        self.jsbsim.FGJSBBase().debug_lvl = 0  # no start-up banner per FDM
        fdm = self.jsbsim.FGFDMExec(self.root_dir)
        fdm.set_debug_level(0)
        if not fdm.load_model(self.aircraft):
            raise ValueError(f"JSBSim could not load aircraft {self.aircraft!r}")
        fdm.set_dt(dt)
        return fdm

    def metadata(self) -> Dict[str, str]:
        c = self.conditions
        m = {
            "aircraft": self.aircraft,
            "airspeed_mps": f"{c.airspeed_mps:g}",
            "altitude_m": f"{c.altitude_m:g}",
            "autopilot": str(getattr(self.autopilot, "name", type(self.autopilot).__name__)).replace(" ", "_"),
            "turbulence": c.tag(),
            "tool": f"jsbsim-{self.jsbsim.__version__}",
        }
        if c.weight_kg is not None:
            w = c.weight_kg
            m["pilot_weight_kg"] = f"{w:g}" if isinstance(w, (int, float)) else f"{w[0]:g}-{w[1]:g}"
        return m

    def step_response(self, spec: RollSpec) -> StepResponse:
        """The ``step_response(r, u, seed)`` function :func:`record` calls."""
        dt = spec.grid_dt / self.substeps
        self.flown: List[float] = []  # true airspeed on the recorded grid, m/s
        self._new_fdm(dt)  # fail here, not in the first trajectory, on a bad aircraft name
        c = self.conditions
        settle_min, settle_max, tol, rate_tol = self.settle

        def run(r: float, u: float, seed: int) -> np.ndarray:
            # A fresh FDM per response (20 ms): run_ic does not reset every
            # state (the turbulence filters), and a response must depend on
            # its own seed only, not on the one flown before it.
            fdm = self._new_fdm(dt)
            rng = np.random.default_rng(seed)
            fdm["simulation/randomseed"] = seed
            fdm["atmosphere/randomseed"] = seed
            if c.weight_kg is not None:
                w = c.weight_kg
                kg = float(w) if isinstance(w, (int, float)) else rng.uniform(w[0], w[1])
                fdm["inertia/pointmass-weight-lbs[0]"] = kg / 0.45359237
            fdm["ic/h-sl-ft"] = c.altitude_m / 0.3048
            fdm["ic/vt-fps"] = c.airspeed_mps / 0.3048
            fdm["ic/psi-true-deg"] = 0.0
            fdm["ic/gamma-deg"] = 0.0
            fdm["ic/phi-deg"] = r  # trimmed in a level turn at bank r
            fdm["atmosphere/turb-type"] = 0
            fdm.run_ic()
            fdm["propulsion/set-running"] = -1
            fdm["fcs/mixture-cmd-norm"] = 1.0
            for prop in ("fcs/aileron-cmd-norm", "fcs/elevator-cmd-norm", "fcs/rudder-cmd-norm"):
                fdm[prop] = 0.0
            try:
                with _quiet_stdout():  # the turn trim prints its solution
                    fdm["simulation/do_simple_trim"] = 5  # JSBSim's tTurn: a coordinated level turn
            except Exception as e:  # JSBSim raises on a failed trim
                raise RuntimeError(f"JSBSim could not trim {self.aircraft} at {c.airspeed_mps} m/s: {e}") from e
            if c.turbulence:
                fdm["atmosphere/turb-type"] = 3
                fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = c.wind_20ft_mps / 0.3048
                fdm["atmosphere/turbulence/milspec/severity"] = c.severity
            ap = self.autopilot
            if hasattr(ap, "reset"):
                ap.reset(fdm, dt)
            t, ok = 0.0, False
            while t < settle_max:
                ap(fdm, r)
                fdm.run()
                t += dt
                if (t >= settle_min and abs(fdm["attitude/phi-deg"] - r) <= tol
                        and abs(math.degrees(fdm["velocities/p-rad_sec"])) <= rate_tol):
                    ok = True
                    break
            if not ok:
                raise RuntimeError(
                    f"bank {r} deg did not settle within {tol} deg and {rate_tol} deg/s in {settle_max} s "
                    f"({self.aircraft}, {c.airspeed_mps} m/s, seed {seed}): the autopilot cannot hold it"
                )
            phi = np.empty(spec.n_grid)
            phi[0] = fdm["attitude/phi-deg"]
            for i in range(1, spec.n_grid):
                for _ in range(self.substeps):
                    ap(fdm, u)
                    fdm.run()
                phi[i] = fdm["attitude/phi-deg"]
                self.flown.append(fdm["velocities/vt-fps"] * 0.3048)
            return phi

        return run


def record_jsbsim(
    spec: RollSpec,
    trajectories: int,
    seed: int,
    aircraft: str = "J3Cub",
    conditions: Optional[Conditions] = None,
    autopilot=None,
    **recorder_args,
) -> Library:
    """A library recorded with JSBSim: ``trajectories`` step responses per
    allowed pair of ``spec`` (see :class:`JSBSimRecorder`), with the metadata
    header (aircraft, airspeed, autopilot, turbulence, seed, tool version).

        >>> from tandem import rolls
        >>> lib = rolls.record_jsbsim(rolls.RollSpec(), trajectories=100, seed=1,
        ...                           conditions=rolls.Conditions(airspeed_mps=22.0))
        >>> lib.write_csv("j3cub-22.csv")
    """
    rec = JSBSimRecorder(aircraft, conditions, autopilot, **recorder_args)
    lib = record(rec.step_response(spec), spec, trajectories, seed, rec.metadata())
    # What the holds achieved while the responses were recorded (the header's
    # airspeed_mps is the trim speed the CLI checks).
    v = np.array(rec.flown)
    lib.meta["airspeed_flown_mps"] = f"{v.mean():.2f}"
    lib.meta["airspeed_flown_range_mps"] = f"{v.min():.2f}..{v.max():.2f}"
    return lib


# --------------------------------------------------------------------------
# Cutting a flight log


def cut_log(
    t: Sequence[float],
    commanded_deg: Sequence[float],
    measured_deg: Sequence[float],
    spec: RollSpec,
    meta: Optional[Dict[str, str]] = None,
    level_tol_deg: float = 0.5,
    start_tol_deg: float = 1.0,
    trajectories: Optional[int] = None,
) -> Library:
    """Step responses cut out of a flight log.

    ``t`` (s, increasing), the commanded roll and the measured roll (deg),
    one row per log sample. The command is read as piecewise constant: a
    segment is a run of samples whose command is within ``level_tol_deg`` of
    one roll level (anything else, NaN included, is no level and separates
    segments). A segment is *held* from its first sample until the first
    sample of the next segment. Cuts:

    - a step ``r -> u`` (``u != r``, ``|u - r| <= roll_step_deg``): a
      segment at ``r`` held at least ``Ts``, directly followed by one at
      ``u`` that lasts at least ``Ts``; the step time ``t_step`` is the first
      sample of ``u``;
    - a hold ``r -> r``: every ``Ts`` after the first of a segment at ``r``
      (``t_step = t_first + k Ts``, ``k >= 1``) while the segment lasts
      another ``Ts``.

    Each response is the measured roll linearly resampled at ``t_step + i
    grid_dt`` over ``[0, Ts]``. A response whose measured roll at
    ``t_step`` is more than ``start_tol_deg`` from ``r`` is skipped (the
    aircraft had not settled at ``r``); otherwise the offset is subtracted
    from the whole response, so it starts at ``r`` as the importer requires.

    ``trajectories``: keep the first ``n`` responses of each pair (a library
    needs one count for all pairs); None keeps the smallest count found. A
    pair with no response, or fewer than ``n``, is an error naming it.
    """
    t = np.asarray(t, float)
    cmd = np.asarray(commanded_deg, float)
    meas = np.asarray(measured_deg, float)
    if not (t.shape == cmd.shape == meas.shape) or t.ndim != 1 or len(t) < 2:
        raise ValueError("t, commanded_deg and measured_deg must be 1-d arrays of one length (at least 2)")
    inc = np.diff(t) > 0
    if not np.all(inc):
        i = int(np.argmin(inc))
        raise ValueError(f"t must increase: t[{i + 1}] = {t[i + 1]} after t[{i}] = {t[i]}")
    ts = spec.ts
    eps = 1e-9 * ts

    def level(c: float) -> Optional[float]:
        if not math.isfinite(c):
            return None
        best = min(spec.roll_set_deg, key=lambda x: abs(x - c))
        return best if abs(best - c) <= level_tol_deg else None

    # Segments of one commanded level: [level, first index, last index].
    segs: List[List] = []
    for i, c in enumerate(cmd):
        lv = level(c)
        if segs and segs[-1][0] == lv:
            segs[-1][2] = i
        else:
            segs.append([lv, i, i])
    found: Dict[Pair, List[np.ndarray]] = {}
    skipped = 0
    grid = spec.times

    def cut(r: float, u: float, t_step: float) -> None:
        nonlocal skipped
        phi = np.interp(t_step + grid, t, meas)
        if abs(phi[0] - r) > start_tol_deg:
            skipped += 1
            return
        phi = phi + (r - phi[0])
        phi[0] = r
        found.setdefault((r, u), []).append(phi)

    for a, b in zip(segs, segs[1:]):
        r, u = a[0], b[0]
        if r is None or u is None or u == r or abs(u - r) > spec.roll_step_deg + 1e-9:
            continue
        t_step = t[b[1]]
        if t_step - t[a[1]] >= ts - eps and t[b[2]] >= t_step + ts - eps:
            cut(r, u, t_step)
    for lv, i0, i1 in segs:
        if lv is None:
            continue
        k = 1
        while t[i0] + (k + 1) * ts <= t[i1] + eps:
            cut(lv, lv, t[i0] + k * ts)
            k += 1
    missing = [p for p in spec.pairs() if not found.get(p)]
    if missing:
        raise ValueError(
            f"the log holds no response for (r, u) = {', '.join(f'({r:g} -> {u:g} deg)' for r, u in missing)}: "
            f"each needs r commanded for at least Ts = {ts} s, then u for at least Ts, starting within "
            f"{start_tol_deg} deg of r ({skipped} cut(s) skipped for their start)"
        )
    n = trajectories if trajectories is not None else min(len(v) for v in found.values())
    short = [f"({r:g} -> {u:g} deg): {len(found[(r, u)])}" for r, u in spec.pairs() if len(found[(r, u)]) < n]
    if short:
        raise ValueError(f"{n} trajectories per pair asked, but the log has fewer for {', '.join(short)}")
    lib = Library(spec, meta=dict(meta or {}))
    lib.responses = {p: found[p][:n] for p in spec.pairs()}
    lib.meta.setdefault("source", "log")
    lib.check()
    return lib


def read_log_csv(path: str, spec: RollSpec, columns: Tuple[str, str, str] = ("t_s", "cmd_deg", "phi_deg"),
                 **cut_args) -> Library:
    """:func:`cut_log` on a CSV with a header row naming ``columns``
    (time in s, commanded roll, measured roll in deg; other columns ignored)."""
    with open(path, encoding="utf-8") as f:
        head = [h.strip() for h in f.readline().split(",")]
        try:
            idx = [head.index(c) for c in columns]
        except ValueError:
            raise ValueError(f"{path}: header {head} lacks one of the columns {list(columns)}") from None
        data = []
        for n, line in enumerate(f, 2):
            if not line.strip():
                continue
            fs = line.split(",")
            try:
                data.append([float(fs[i]) for i in idx])
            except (ValueError, IndexError):
                raise ValueError(f"{path}, line {n}: expected numbers in columns {list(columns)}") from None
    a = np.array(data).reshape(-1, 3)
    cut_args.setdefault("meta", {"source": "log-csv"})
    return cut_log(a[:, 0], a[:, 1], a[:, 2], spec, **cut_args)


def read_mavlink_log(path: str) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, commanded roll, measured roll) from a MAVLink telemetry log (a
    ``.tlog``, needs pymavlink): measured roll from ATTITUDE, the command from
    ATTITUDE_TARGET (or SET_ATTITUDE_TARGET) quaternions, held until the
    next one, sampled at each ATTITUDE message; times from the message
    timestamps. Feed the result to :func:`cut_log`."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(path)
    t, cmd, meas = [], [], []
    current = None
    try:
        while True:
            msg = m.recv_match(type=["ATTITUDE", "ATTITUDE_TARGET", "SET_ATTITUDE_TARGET"])
            if msg is None:
                break
            if msg.get_type() in ("ATTITUDE_TARGET", "SET_ATTITUDE_TARGET"):
                w, x, y, z = msg.q
                current = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
            elif current is not None:
                t.append(getattr(msg, "_timestamp", 0.0))
                cmd.append(current)
                meas.append(math.degrees(msg.roll))
    finally:
        m.close()
    return np.array(t), np.array(cmd), np.array(meas)


# --------------------------------------------------------------------------
# Comparing libraries


def step_stats(lib: Library) -> Dict[str, float]:
    """Over the steps (``u != r``) of a library: mean time to 90% of the step
    (s, linear between samples), mean overshoot past ``u`` at Ts (deg,
    signed in the step's direction: positive = past the setpoint), and the
    spread (deg: std across trajectories of phi, averaged over the grid and
    the pairs, steps and holds alike)."""
    t90, over, spread = [], [], []
    times = lib.spec.times
    for (r, u), trs in lib.responses.items():
        a = np.array(trs)
        spread.append(float(a.std(axis=0, ddof=1).mean()) if len(trs) > 1 else 0.0)
        if u == r:
            continue
        s = math.copysign(1.0, u - r)
        for phi in trs:
            frac = (phi - r) / (u - r)
            k = int(np.argmax(frac >= 0.9)) if np.any(frac >= 0.9) else None
            if k is None:
                t90.append(float("nan"))
            elif k == 0:
                t90.append(0.0)
            else:
                f0, f1 = frac[k - 1], frac[k]
                t90.append(float(times[k - 1] + (0.9 - f0) / (f1 - f0) * (times[k] - times[k - 1])))
            over.append(float(s * (phi[-1] - u)))
    return {"t90_s": float(np.nanmean(t90)), "overshoot_at_ts_deg": float(np.mean(over)),
            "spread_deg": float(np.mean(spread)), "steps": len(over)}
