"""`tandem.rolls`: libraries recorded with JSBSim and cut from logs, checked
by the CLI's importer (`tandem roll-library --config`, which runs every
rule a training job does)."""

import os
import re

import numpy as np
import pytest

from tandem import rolls
from conftest import run, tiny_toml

SPEC = rolls.RollSpec()  # the tiny preset's roll set, Delta, Ts and grid
TINY_TRAJ = 10  # roll_library.trajectories in tiny.toml


def test_spec_matches_the_tiny_preset():
    text = tiny_toml(seed=1)
    assert "roll_set_deg = [-30.0, -15.0, 0.0, 15.0, 30.0]" in text
    assert re.search(r"^roll_step_deg = 15.0\b", text, re.M)
    assert re.search(r"^ts = 2.0\b", text, re.M) and re.search(r"^grid_dt = 0.05\b", text, re.M)
    assert re.search(rf"^trajectories = {TINY_TRAJ}\b", text, re.M)
    assert len(SPEC.pairs()) == 13 and SPEC.n_grid == 41


def config_with_file(path, csv, trajectories, airspeed=None):
    """The tiny preset naming `csv` as its library (and another airspeed)."""
    text = tiny_toml(seed=1)
    text, n = re.subn(r"^trajectories = \d+", f"trajectories = {trajectories}", text, count=1, flags=re.M)
    assert n == 1
    text = text.replace("[roll_library]\n", f'[roll_library]\nfile = "{csv}"\n', 1)
    if airspeed is not None:
        text, n = re.subn(r"^airspeed_mean = [0-9.]+", f"airspeed_mean = {airspeed}", text, count=1, flags=re.M)
        assert n == 1
    path.write_text(text)
    return str(path)


def cli_import(tmp_path, csv, trajectories, airspeed=None, check=True):
    cfg = config_with_file(tmp_path / "cfg.toml", csv, trajectories, airspeed)
    out = tmp_path / "imported.csv"
    return run("roll-library", "--config", cfg, "--out", str(out), check=check), out


def require_jsbsim():
    """JSBSim is an optional extra: its tests skip without it locally, and
    fail in CI, which sets TANDEM_REQUIRE_JSBSIM=1 (.ci/run, run_tests.sh)."""
    try:
        import jsbsim  # noqa: F401
    except ImportError:
        if os.environ.get("TANDEM_REQUIRE_JSBSIM") == "1":
            pytest.fail("jsbsim is not importable, and TANDEM_REQUIRE_JSBSIM=1 forbids skipping its tests")
        pytest.skip("jsbsim is not installed (pip install 'tandem[jsbsim]'); CI fails here instead")


@pytest.fixture(scope="module")
def j3cub():
    """A small J3Cub library at 22 m/s: 2 trajectories per pair (about 5 s)."""
    require_jsbsim()
    return rolls.record_jsbsim(SPEC, trajectories=2, seed=5, conditions=rolls.Conditions(airspeed_mps=22.0))


def test_jsbsim_library_passes_the_importer_with_its_header(j3cub, tmp_path):
    csv = tmp_path / "j3cub.csv"
    j3cub.write_csv(str(csv))
    head = csv.read_text().splitlines()[0]
    assert head.startswith("# tandem-roll-library: ")
    meta = dict(tok.split("=", 1) for tok in head.split(": ", 1)[1].split())
    assert meta["aircraft"] == "J3Cub" and meta["airspeed_mps"] == "22"
    assert meta["autopilot"] == "roll-hold-v1" and meta["seed"] == "5"
    assert re.fullmatch(r"jsbsim-1\.3\.\d+", meta["tool"]), meta
    assert meta["turbulence"].startswith("dryden-sev1")
    assert float(meta["start_offset_max_deg"]) <= 0.3 + 1e-9  # settle_tol_deg
    p, out = cli_import(tmp_path, csv, trajectories=2, airspeed=22.0)
    assert re.fullmatch(r"sha256 [0-9a-f]{64}\n", p.stdout), p.stdout
    # The CLI keeps the header (sorted as written) and the samples.
    back = rolls.read_csv(str(out), SPEC)
    assert back.meta == j3cub.meta
    for k, trs in j3cub.responses.items():
        for a, b in zip(trs, back.responses[k]):
            assert np.array_equal(a, b), k
    # Steps look like a roll loop: settled near u by Ts, not instant.
    st = rolls.step_stats(j3cub)
    assert 0.4 < st["t90_s"] < 1.5 and abs(st["overshoot_at_ts_deg"]) < 3 and 0 < st["spread_deg"] < 3, st


def test_jsbsim_library_at_another_airspeed_is_refused(j3cub, tmp_path):
    csv = tmp_path / "j3cub.csv"
    j3cub.write_csv(str(csv))
    p, _ = cli_import(tmp_path, csv, trajectories=2, airspeed=18.0, check=False)
    assert p.returncode != 0
    assert "airspeed_mps = 22 m/s" in p.stderr and "uav.airspeed_mean = 18 m/s" in p.stderr, p.stderr


def test_jsbsim_recording_is_deterministic_given_the_seed():
    require_jsbsim()
    step = rolls.JSBSimRecorder(conditions=rolls.Conditions(airspeed_mps=22.0)).step_response(SPEC)
    a = step(0.0, 15.0, 7)
    step(-30.0, -15.0, 8)  # another response flown in between changes nothing
    assert np.array_equal(a, step(0.0, 15.0, 7))
    assert not np.array_equal(a, step(0.0, 15.0, 9))  # the turbulence is seeded
    calm = rolls.JSBSimRecorder(conditions=rolls.Conditions(turbulence=False)).step_response(SPEC)
    assert np.array_equal(calm(0.0, 15.0, 1), calm(0.0, 15.0, 2))


def test_own_controller_callback_and_weight(tmp_path):
    require_jsbsim()
    calls = []

    def hold(fdm, phi_cmd_deg):  # a user's controller: the default one, counted
        calls.append(phi_cmd_deg)
        ap(fdm, phi_cmd_deg)

    ap = rolls.RollHoldAutopilot()
    hold.reset = ap.reset
    hold.name = "my-hold"
    rec = rolls.JSBSimRecorder(conditions=rolls.Conditions(turbulence=False, weight_kg=(60, 90)), autopilot=hold)
    phi = rec.step_response(SPEC)(15.0, 30.0, 3)
    assert calls and calls[-1] == 30.0 and abs(phi[-1] - 30.0) < 3
    m = rec.metadata()
    assert m["autopilot"] == "my-hold" and m["pilot_weight_kg"] == "60-90" and m["turbulence"] == "off"


def synthetic(tmp_path):
    """The default (synthetic) library of the tiny preset, via the CLI."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny_toml(seed=1))
    out = tmp_path / "synthetic.csv"
    h = run("roll-library", "--config", str(cfg), "--out", str(out)).stdout.split()[1]
    return rolls.read_csv(str(out), SPEC), h


def synthetic_log(lib, rng):
    """A flight log that flies every response of `lib` once, in a shuffled
    order: a gap (no roll level commanded), `r` held for Ts at exactly r,
    then the response to `u` over Ts; log times are the cutter's grid."""
    items = [(p, j) for p, trs in lib.responses.items() for j in range(len(trs))]
    order = rng.permutation(len(items))
    t, cmd, meas = [], [], []
    t0 = 0.0
    for k in order:
        (r, u), j = items[k]
        phi = lib.responses[(r, u)][j]
        for i in range(3):  # the gap: 7 deg off any level
            t.append(t0 + i * SPEC.grid_dt), cmd.append(r + 7.0), meas.append(r)
        # The cutter's own sums (hold start + k Ts, step + grid), so the
        # resampling hits the log's samples bit for bit.
        h0 = t0 + 3 * SPEC.grid_dt
        t_step = h0 + SPEC.ts
        grid = SPEC.times
        t.extend(h0 + grid[:-1]), cmd.extend([r] * (len(grid) - 1)), meas.extend([r] * (len(grid) - 1))
        t.extend(t_step + grid), cmd.extend([u] * len(grid)), meas.extend(phi)
        t0 = t_step + SPEC.ts + SPEC.grid_dt
    return np.array(t), np.array(cmd), np.array(meas), [items[k] for k in order]


def test_log_cut_round_trip_recovers_the_library(tmp_path):
    lib, h = synthetic(tmp_path)
    assert lib.trajectories == TINY_TRAJ and not lib.meta
    t, cmd, meas, flown = synthetic_log(lib, np.random.default_rng(4))
    cut = rolls.cut_log(t, cmd, meas, SPEC)
    # Responses come out in log order: the flown order within each pair.
    for (r, u), trs in cut.responses.items():
        want = [lib.responses[(r, u)][j] for (p, j) in flown if p == (r, u)]
        assert len(trs) == len(want) == TINY_TRAJ
        for a, b in zip(trs, want):
            assert np.array_equal(a, b), (r, u)
    # Put back in the library's order and without the header, the cut
    # library is the synthetic one bit for bit: the CLI prints its hash.
    for (r, u) in cut.responses:
        order = [j for (p, j) in flown if p == (r, u)]
        cut.responses[(r, u)] = [trs for _, trs in sorted(zip(order, cut.responses[(r, u)]), key=lambda x: x[0])]
    assert cut.meta == {"source": "log"}
    cut.meta = {}
    cut.write_csv(str(tmp_path / "cut.csv"))
    p, _ = cli_import(tmp_path, tmp_path / "cut.csv", trajectories=TINY_TRAJ)
    assert p.stdout.split()[1] == h
    # The same through the log CSV reader, with the header kept this time.
    log = tmp_path / "log.csv"
    log.write_text("t_s,cmd_deg,phi_deg,other\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r},1\n" for a, b, c in zip(t, cmd, meas)))
    lib2 = rolls.read_log_csv(str(log), SPEC, trajectories=4)
    assert lib2.trajectories == 4 and lib2.meta == {"source": "log-csv"}
    lib2.write_csv(str(tmp_path / "cut2.csv"))
    p, _ = cli_import(tmp_path, tmp_path / "cut2.csv", trajectories=4)
    assert p.stdout.split()[1] != h


def test_log_cut_offsets_gaps_and_errors(tmp_path):
    lib, _ = synthetic(tmp_path)
    t, cmd, meas, flown = synthetic_log(lib, np.random.default_rng(5))
    # A small residual at the step (0.4 deg) is subtracted; the shape stays.
    cut = rolls.cut_log(t, cmd, meas + 0.4, SPEC)
    for (r, u), trs in cut.responses.items():
        for phi in trs:
            assert phi[0] == r
    first = [j for (p, j) in flown if p == (-30.0, -15.0)][0]
    assert np.allclose(cut.responses[(-30.0, -15.0)][0], lib.responses[(-30.0, -15.0)][first], atol=1e-9)
    # Off by more than start_tol_deg: not settled at r, skipped, so pairs go missing.
    with pytest.raises(ValueError, match=r"no response for .*\(-30 -> -30 deg\).*skipped for their start"):
        rolls.cut_log(t, cmd, meas + 1.5, SPEC)
    # r held for less than Ts before the step: that step is not a response.
    (r, u), _ = flown[0]
    short = cmd.copy()
    short[(t > 1.0) & (t < 1.3)] = np.nan  # inside the first item's hold (0.15 to 2.15 s)
    with pytest.raises(ValueError) as e:
        rolls.cut_log(t, short, meas, SPEC, trajectories=TINY_TRAJ)
    assert f"({r:g} -> {u:g} deg): {TINY_TRAJ - 1}" in str(e.value)
    with pytest.raises(ValueError, match="must increase"):
        rolls.cut_log(t[::-1], cmd, meas, SPEC)


def test_mavlink_log_is_cut_like_the_csv(tmp_path):
    """A telemetry log (.tlog: 8-byte big-endian microseconds, then the
    packet) of the synthetic log: ATTITUDE's roll measured, ATTITUDE_TARGET's
    quaternion commanded (sent when the command changes)."""
    pytest.importorskip("pymavlink", reason="pymavlink is optional (tests/fly installs it in CI)")
    import struct

    from pymavlink.dialects.v20 import common as mavlink

    lib, _ = synthetic(tmp_path)
    t, cmd, meas, flown = synthetic_log(lib, np.random.default_rng(6))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out, last = bytearray(), None
    for ti, c, p in zip(t, cmd, meas):
        stamp = struct.pack(">Q", int(round((1.7e9 + ti) * 1e6)))
        if c != last:
            h = np.radians(c) / 2
            q = [float(np.cos(h)), float(np.sin(h)), 0.0, 0.0]
            out += stamp + mavlink.MAVLink_attitude_target_message(0, 0, q, 0, 0, 0, 0.5).pack(mav)
            last = c
        out += stamp + mavlink.MAVLink_attitude_message(0, float(np.radians(p)), 0.0, 0.0, 0, 0, 0).pack(mav)
    path = tmp_path / "flight.tlog"
    path.write_bytes(bytes(out))
    lt, lc, lp = rolls.read_mavlink_log(str(path))
    assert len(lt) == len(t) and np.allclose(lt - 1.7e9, t, atol=1e-6)
    cut = rolls.cut_log(lt, lc, lp, SPEC)
    for (r, u), trs in cut.responses.items():
        want = [lib.responses[(r, u)][j] for (p, j) in flown if p == (r, u)]
        assert len(trs) == TINY_TRAJ
        for a, b in zip(trs, want):
            # float32 roll on the wire, microsecond stamps.
            assert np.allclose(a, b, atol=1e-3), (r, u, np.abs(a - b).max())
