"""End-to-end test of `tandem fly` against an independent MAVLink peer
(pymavlink, harness.py): train a tiny policy and a decoupled one, fly 200 s
of flight time at 10x real time over loopback UDP for each deployment kind
(a `.tdp`, a decoupled bundle, a rollout bundle), then check the decision
log against `tandem policy query` (rollout: replayed from the log), the
fallbacks and the garbage counts.

Run: TANDEM_BIN=target/debug/tandem target/ci-venv/bin/python -m pytest tests/fly
"""

import json
import math
import os
import pathlib
import re
import subprocess
import sys
import threading
import tomllib

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from harness import Harness, model_of, relative_state, wrap  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
SCALE = 10.0
FLIGHT_S = 200.0
UAV2_SILENT = (60.0, 90.0)
TARGET_FROZEN = (120.0, 145.0)
STALE_S = 1.0
HOLD_S = 4.0
ROLLOUT_BUDGET_MS = 1.5


def tandem_bin():
    if os.environ.get("TANDEM_BIN"):
        return os.environ["TANDEM_BIN"]
    found = [ROOT / "target" / p / "tandem" for p in ("debug", "release")]
    found = [p for p in found if p.exists()]
    if not found:
        pytest.skip("no tandem binary: build it (cargo build -p tandem-cli) or set TANDEM_BIN")
    return str(max(found, key=lambda p: p.stat().st_mtime))


def tandem(*args, **kw):
    return subprocess.run([tandem_bin(), *args], check=True, capture_output=True, text=True, **kw)


def small_config(path):
    """The tests' one small problem, the `tiny` preset (shared/presets/tiny.toml)."""
    text = tandem("config", "show", "--preset", "tiny").stdout
    path.write_text(text)
    return tomllib.loads(text)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The tiny preset's fitted policy and decoupled (uncoordinated) policy."""
    d = tmp_path_factory.mktemp("fly")
    cfg = small_config(d / "small.toml")
    store = str(d / "store")
    for job, extra in (("fly", []), ("dec", ["--baseline", "uncoordinated"])):
        tandem("train", "--config", str(d / "small.toml"), "--job", job, "--store", store,
               "--workers", "1", "--threads", "1", "--quiet", *extra)
    return d, cfg, store


# What each flight flies: the fitted Q_0 as a `.tdp` beside its config (the
# format of earlier releases), and deployment bundles, which carry their
# config, of the decoupled policy and of rollout on it.
EXPORTS = {
    "tdp": ["fly", "--tdp"],
    "decoupled": ["dec"],
    "rollout": ["--strategy", "rollout", "--base", "dec", "--rollout-futures", "16"],
}


@pytest.fixture(scope="module", params=list(EXPORTS))
def flight(request, trained):
    d, cfg, store = trained
    kind = request.param
    policy = str(d / f"{kind}.bundle")
    export = tandem("policy", "export", *EXPORTS[kind], "--store", store, "--out", policy).stdout
    config = ["--config", str(d / "small.toml")] if kind == "tdp" else []
    # These flights test the link, the modes and the replay: the tiny
    # preset's policy (not one to fly) wanders a few hundred metres beyond
    # its small domain, which the default --domain-margin-m would refuse
    # (that refusal has its own tests in fly/runtime.rs). Clamped, it flies.
    config += ["--domain-margin-m", "100000"]
    if kind == "rollout":
        # 0.15 ms of wall time at 10x: about a round or three of 4 futures
        # per action, so decisions stop part-way and replay from the count.
        config += ["--decision-budget-ms", str(ROLLOUT_BUDGET_MS)]

    log = d / f"{kind}.jsonl"
    proc = subprocess.Popen(
        [tandem_bin(), "fly", "--policy", policy, *config,
         "--listen", "127.0.0.1:0", "--log", str(log), "--time-scale", str(SCALE),
         "--duration-s", str(FLIGHT_S), "--origin", "47,8",
         "--stale-s", str(STALE_S), "--hold-s", str(HOLD_S)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()
    m = re.search(r"listening on 127\.0\.0\.1:(\d+)", first)
    assert m, f"no listening line: {first!r}"
    stderr = [first]
    reader = threading.Thread(target=lambda: stderr.extend(proc.stderr), daemon=True)
    reader.start()

    h = Harness(int(m.group(1)), model_of(cfg), scale=SCALE, uav2_silent=UAV2_SILENT,
                target_frozen=TARGET_FROZEN, garbage_until=FLIGHT_S - 5.0)
    h.run(FLIGHT_S + 5.0, alive=lambda: proc.poll() is None)
    out, _ = proc.communicate(timeout=30)
    reader.join(timeout=5)
    assert proc.returncode == 0, "".join(stderr)
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    return {
        "decisions": [x for x in lines if "seq" in x],
        "summary": lines[-1],
        "harness": h,
        "policy": policy,
        "kind": kind,
        "config": str(d / "small.toml"),
        "export": export,
        "stdout": out,
        "stderr": "".join(stderr),
    }


def in_window(t, w, pad_before=0.0, pad_after=0.0):
    return w[0] - pad_before <= t < w[1] + pad_after


def normal_time(t):
    """Away from the scripted outages (and the start)."""
    return t > 3.0 and not in_window(t, UAV2_SILENT, 1.0, 3.0) and not in_window(t, TARGET_FROZEN, 1.0, 3.0)


def test_policy_decisions_match_policy_query(flight):
    """Every decision replays from the log: the deployment file's own
    controller (`tandem policy query`) on the logged state gives the action
    flown; a rollout decision from its sequence number (its futures'
    stream) and the futures it scored, bit for bit (the gain too)."""
    pol = [d for d in flight["decisions"] if d["mode"] == "policy"]
    assert len(pol) >= 40, f"only {len(pol)} policy decisions"
    for d in pol:
        state = ",".join(repr(float(x)) for x in d["state"])
        replay = []
        if flight["kind"] == "rollout":
            assert d["futures"] is not None and 0 <= d["futures"] <= 16, d
            replay = ["--decision", str(d["seq"]), "--futures", str(d["futures"])]
        out = tandem("policy", "query", "--policy", flight["policy"], "--state", state, *replay).stdout
        u = re.findall(r"(?m)^u([12]) (\S+)$", out)
        got = [float(v) for _, v in u]
        assert got == d["action"], f"seq {d['seq']}: fly {d['action']} query {got} for {state}"
        if flight["kind"] == "tdp":
            assert d["q_margin"] is not None and d["q_margin"] >= 0.0
        if flight["kind"] == "rollout":
            base = [float(v) for v in re.search(r"(?m)^base (\S+) (\S+)$", out).groups()]
            assert base == d["base_action"], (d, out)
            gain = re.search(r"(?m)^gain (\S+) se (\S+)$", out).groups()
            if d["gain"] is not None:
                assert float(gain[0]) == d["gain"] and float(gain[1]) == d["gain_se"], (d, out)
            assert d["scoring_ms"] is not None


def test_rollout_scores_futures_within_its_budget(flight):
    """The anytime rollout scores rounds of futures inside its budget and
    says how it did; the other kinds score none."""
    s = flight["summary"]
    assert s["controller"] == {"tdp": "fitted", "decoupled": "decoupled",
                               "rollout": "rollout(decoupled)"}[flight["kind"]], s
    assert f"bundle {s['controller']}" in flight["export"] or flight["kind"] == "tdp"
    pol = [d for d in flight["decisions"] if d["mode"] == "policy"]
    if flight["kind"] != "rollout":
        assert all(d["futures"] is None for d in pol)
        return
    scored = [d["futures"] for d in pol]
    # Rounds of 4 per action, at most the bundle's N = 16.
    assert all(f % 4 == 0 for f in scored) and max(scored) >= 4, scored
    sc = s["scoring_ms"]
    assert sc["budget"] == ROLLOUT_BUDGET_MS and sc["overruns"] >= 0 and sc["max"] >= sc["p50"], sc


def test_commands_received_are_the_decisions(flight):
    h = flight["harness"]
    got = {}
    for _, j, roll, boot_ms, mask, sysid in h.commands:
        assert sysid == (1, 2)[j]
        # Body rates ignored, throttle ignored (no --thrust), attitude used.
        assert mask == 0b0100_0111
        got.setdefault((j, boot_ms), set()).add(round(roll, 3))
    sent = [d for d in flight["decisions"] if d["action"] is not None]
    assert sent
    for d in sent:
        for j in range(2):
            rolls = got.get((j, d["time_boot_ms"]))
            assert rolls == {float(d["action"][j])}, f"seq {d['seq']} uav{j + 1}: {rolls} vs {d['action']}"


def test_logged_states_are_the_aircrafts_true_states(flight):
    """The runtime's frames and signs agree with the harness's truth: each
    logged state is checked against the true poses of the very fixes it
    names (`fix_ms`, the senders' timestamps), so how old a fix was or
    how the host scheduled the harness does not enter the comparison."""
    sent = flight["harness"].sent
    # The senders' clocks (harness.py): UAV 2 boots 3e9 ms ahead, the
    # tracker stamps 1e12 + ms.
    offsets = {"uav1": 0, "uav2": 3_000_000_000, "target": 10**12}
    checked = 0
    for d in flight["decisions"]:
        if d["mode"] != "policy":
            continue
        at = {src: sent[d["fix_ms"][src] - off] for src, off in offsets.items()}
        target = at["target"][1]
        s = d["state"]
        err = 0.0
        for j, src in enumerate(("uav1", "uav2")):
            x, y, psi = relative_state(at[src][0][j], target)
            err = max(err, abs(s[4 * j] - x), abs(s[4 * j + 1] - y),
                      math.degrees(abs(wrap(math.radians(s[4 * j + 2] - psi)))))
        err = max(err, abs(s[8] - target["v"]) * 10)
        # Metres, degrees and decimetres per second. Quantisation on the
        # wire (1e-7 deg positions, cm/s velocities, centidegree compass)
        # leaves about 0.02 (measured); a frame, sign or projection
        # mistake is metres to tens of metres.
        assert err < 0.5, f"seq {d['seq']}: state {s} is {err:.2f} from the truth of fixes {d['fix_ms']}"
        checked += 1
    assert checked >= 40


def test_lost_telemetry_holds_then_falls_back(flight):
    ds = flight["decisions"]
    lost = [d for d in ds if in_window(d["t"], UAV2_SILENT)]
    modes = [d["mode"] for d in lost]
    assert "hold" in modes and "fallback" in modes, modes
    last_policy = max(d["t"] for d in ds if d["mode"] == "policy" and d["t"] < UAV2_SILENT[1])
    for d in lost:
        if d["mode"] == "hold":
            assert d["t"] - last_policy <= HOLD_S + 1e-6
            assert "uav2 fix" in d["reason"]
        if d["mode"] == "fallback":
            # UAV 1 and the target are fresh: UAV 1 flies standoff, UAV 2 loiters.
            assert d["fallback"] == ["standoff", "loiter"], d
    first_fb = min(d["t"] for d in lost if d["mode"] == "fallback")
    assert first_fb <= UAV2_SILENT[0] + STALE_S + HOLD_S + 2 * 2.0 + 0.5
    # Back to the policy once UAV 2 reports again. On a loaded CI machine a
    # telemetry burst can arrive later than --stale-s (0.1 s of wall time
    # at 10x): the runtime then holds for that one decision, as it should.
    after = [d for d in ds if UAV2_SILENT[1] + 1.0 < d["t"] < UAV2_SILENT[1] + 10.0]
    modes = [d["mode"] for d in after]
    assert modes and modes[-1] == "policy" and "fallback" not in modes, modes
    late = [d["reason"] for d in after if d["mode"] == "hold"]
    assert len(late) <= 1 and all(" old" in r for r in late), late


def test_frozen_target_fix_goes_stale(flight):
    ds = [d for d in flight["decisions"] if in_window(d["t"], TARGET_FROZEN, 0.0, 0.0)]
    fb = [d for d in ds if d["mode"] == "fallback"]
    assert fb, [d["mode"] for d in ds]
    for d in fb:
        assert d["fallback"] == ["loiter", "loiter"], d
        assert "target fix" in d["reason"]
    # The fix kept arriving, but with its old timestamp: only repeats.
    assert flight["summary"]["repeated_fixes"] > 0


def test_garbage_is_ignored_and_counted(flight):
    s = flight["summary"]
    h = flight["harness"]
    assert h.garbage_sent >= 45
    assert s["garbage_datagrams"] == h.garbage_sent, (s, h.garbage_sent)
    # The garbage never disturbed normal operation.
    normal = [d["mode"] for d in flight["decisions"] if normal_time(d["t"])]
    assert normal.count("policy") >= 0.95 * len(normal), normal


def test_latency_is_reported(flight):
    s = flight["summary"]["latency_ms"]
    assert s["n"] > 0 and s["p50"] is not None and s["p99"] >= s["p50"]
    assert "latency telemetry->command" in flight["stdout"]
    print(flight["stdout"])


def test_bad_flags_and_configs_are_named(flight, tmp_path):
    cfg = flight["config"]
    base = [tandem_bin(), "fly", "--policy", flight["policy"],
            "--log", str(tmp_path / "x.jsonl"), "--duration-s", "1"]
    cases = [
        (["--config", cfg, "--listen", "127.0.0.1:0", "--time-scale", "0"], "--time-scale = 0"),
        (["--config", cfg, "--hold-s", "-1"], "--hold-s = -1"),
        (["--config", cfg, "--thrust", "2"], "--thrust = 2"),
        (["--config", cfg, "--fallback-roll-deg", "7"], "--fallback-roll-deg 7"),
        (["--config", cfg, "--uav2-sysid", "3"], "must differ"),
        (["--config", cfg, "--origin", "95,8"], "LAT = `95`"),
        (["--config", cfg, "--listen", "nowhere"], "--listen `nowhere`"),
        # The preset is not the config the policy was trained with.
        (["--preset", "quick", "--listen", "127.0.0.1:0"],
         "is not the policy's" if flight["kind"] == "tdp" else "is not the bundle's"),
        (["--config", cfg, "--decision-budget-ms", "-1"], "--decision-budget-ms = -1"),
        (["--config", cfg, "--own-sysid", "2"], "must differ (system id 2"),
        (["--config", cfg, "--follow-margin-deg", "0"], "--follow-margin-deg = 0"),
        (["--config", cfg, "--level-s", "-2"], "--level-s = -2"),
    ]
    for extra, want in cases:
        r = subprocess.run(base + extra, capture_output=True, text=True, timeout=30)
        assert r.returncode != 0, (extra, r.stderr)
        assert want in r.stderr, (extra, r.stderr)
    r = subprocess.run([tandem_bin(), "fly", "--policy", str(tmp_path / "none.tdp"), "--config", cfg],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "--policy" in r.stderr, r.stderr


def test_a_reversed_roll_raises_an_alarm_then_hands_the_aircraft_back(trained):
    """UAV 1's autopilot flies the opposite of every commanded roll: the
    runtime notices within a few periods, says so (stderr, log, STATUSTEXT
    to the ground station), commands it wings level for --level-s, then
    sends it nothing, while UAV 2 keeps flying the fallback."""
    d, cfg, store = trained
    policy = str(d / "reversed.bundle")
    tandem("policy", "export", "fly", "--store", store, "--out", policy)
    log = d / "reversed.jsonl"
    level_s, flight_s = 6.0, 60.0
    proc = subprocess.Popen(
        [tandem_bin(), "fly", "--policy", policy, "--listen", "127.0.0.1:0", "--log", str(log),
         "--time-scale", str(SCALE), "--duration-s", str(flight_s), "--origin", "47,8",
         "--level-s", str(level_s)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()
    m = re.search(r"listening on 127\.0\.0\.1:(\d+)", first)
    assert m, f"no listening line: {first!r}"
    h = Harness(int(m.group(1)), model_of(cfg), scale=SCALE, garbage_every_s=0.0, reversed_roll=(0,))
    h.run(flight_s + 5.0, alive=lambda: proc.poll() is None)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, first + err
    assert "ALARM: uav1: roll does not follow" in err, err
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    ds = [x for x in lines if "seq" in x]
    raised = [x for x in ds if x["alarms"]]
    assert len(raised) == 1 and lines[-1]["alarms"] == 1, raised
    t_alarm = raised[0]["t"]
    assert t_alarm < 20.0, f"noticed only at {t_alarm} s"
    after = [x for x in ds if x["t"] >= t_alarm]
    assert all(x["mode"] == "fallback" for x in after), [x["mode"] for x in after]
    kinds = [x["fallback"][0] for x in after]
    assert kinds[0] == "level" and kinds[-1] == "handback", kinds
    assert all(x["action"][0] == 0.0 for x in after if x["fallback"][0] == "level")
    # The ground station heard it from both links.
    assert any("tandem: uav1" in text for _, _, text in h.statustexts), h.statustexts
    # After the wings-level phase (and a resend period of slack) UAV 1 gets
    # no setpoints; UAV 2 still does.
    quiet_from = t_alarm + level_s + 1.0
    assert not [c for c in h.commands if c[1] == 0 and c[0] > quiet_from + 0.5]
    assert [c for c in h.commands if c[1] == 1 and c[0] > quiet_from + 0.5]
