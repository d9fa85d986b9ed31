"""Flight benchmark (not in CI): `tandem fly` flying a deployment bundle
against the harness's world (harness.py: two aircraft in coordinated
turns at the commanded roll, a unicycle target turning at random), the
world's mean fused cost beside `tandem simulate`'s for the same policy,
one row per seed.

    target/ci-venv/bin/python tests/fly/bench_world.py --bundle r.bundle \\
        --config quick.toml --store store \\
        --simulate "--job quick --strategy rollout --rollout-base uncoordinated --uncoordinated u15" \\
        --seeds 1,2,3,4,5,6 --seconds 600 --scale 20

The world's cost is the fused trace (`tandem.cost`, the config's camera
model) of the true relative positions at every telemetry burst (10 Hz),
averaged over the flight after `--warmup-s`; simulate's is the mean of its
per-step cost over the same span of steps, on the run seeded like the
flight. The world differs from the model on purpose (constant airspeed and
target speed, a first-order roll response): the gap is what a flight
would see of the model's mismatch, not noise to tune away. Needs the
`tandem` Python package (shared/python/run_tests.sh installs it into
target/ci-venv) and pymavlink.
"""

import argparse
import json
import pathlib
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import tomllib

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from harness import Harness, model_of  # noqa: E402

import tandem  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]


def world_cost(h, cfg_path, altitudes, warmup_s):
    rows = [(rels, sim_t) for _, sim_t, rels, _ in h.truth if sim_t >= warmup_s]
    a = np.array([[r[0][0], r[0][1], altitudes[0]] for r, _ in rows])
    b = np.array([[r[1][0], r[1][1], altitudes[1]] for r, _ in rows])
    return float(np.mean(tandem.cost(a, b, config=str(cfg_path))["fused"]))


def fly(binary, bundle, cfg, seed, seconds, scale, log, extra):
    proc = subprocess.Popen(
        [binary, "fly", "--policy", str(bundle), "--listen", "127.0.0.1:0", "--log", str(log),
         "--time-scale", str(scale), "--duration-s", str(seconds), "--origin", "47,8", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()
    m = re.search(r"listening on 127\.0\.0\.1:(\d+)", first)
    if not m:
        proc.kill()
        sys.exit(f"tandem fly did not start: {first}{proc.stderr.read()}")
    h = Harness(int(m.group(1)), model_of(cfg), seed=seed, scale=scale, garbage_every_s=0.0)
    h.run(seconds + 2.0, alive=lambda: proc.poll() is None)
    _, err = proc.communicate(timeout=60)
    if proc.returncode != 0:
        sys.exit(f"tandem fly failed: {first}{err}")
    lines = [json.loads(x) for x in pathlib.Path(log).read_text().splitlines()]
    return h, lines


def simulate_cost(binary, store, args, seed, steps, warmup_steps):
    with tempfile.TemporaryDirectory() as d:
        out = pathlib.Path(d) / "run.csv"
        subprocess.run([binary, "simulate", "--store", store, *shlex.split(args), "--steps", str(steps),
                        "--seed", str(seed), "--out", str(out)], check=True, capture_output=True, text=True)
        lines = out.read_text().splitlines()
    cols = lines[0].split(",")
    k = cols.index("cost")
    costs = [float(x.split(",")[k]) for x in lines[1 + warmup_steps + 1:]]
    return statistics.fmean(costs)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, help="the deployment file `tandem fly` flies")
    ap.add_argument("--config", required=True, help="its config TOML (the world's aircraft and the camera model)")
    ap.add_argument("--store", required=True, help="the store `tandem simulate` reads the same policy from")
    ap.add_argument("--simulate", required=True, help="`tandem simulate` arguments naming the same strategy")
    ap.add_argument("--seeds", default="1,2,3,4,5,6", help="flight and run seeds, comma-separated")
    ap.add_argument("--seconds", type=float, default=600.0, help="flight seconds per seed")
    ap.add_argument("--warmup-s", type=float, default=60.0, help="flight seconds left out of both means")
    ap.add_argument("--scale", type=float, default=20.0, help="as `tandem fly --time-scale`")
    ap.add_argument("--fly-args", default="", help="more `tandem fly` arguments")
    ap.add_argument("--tandem", default=str(ROOT / "target" / "debug" / "tandem"), help="the CLI binary")
    ap.add_argument("--json", help="write the rows here too")
    a = ap.parse_args()
    with open(a.config, "rb") as f:
        cfg = tomllib.load(f)
    ts = cfg["timing"]["ts"]
    steps, warmup_steps = int(a.seconds / ts), int(a.warmup_s / ts)
    rows = []
    print("| seed | world mean | simulate mean | world / simulate | policy decisions | clamped | fallback |")
    print("|---|---|---|---|---|---|---|")
    for seed in [int(s) for s in a.seeds.split(",")]:
        with tempfile.TemporaryDirectory() as d:
            h, lines = fly(a.tandem, a.bundle, cfg, seed, a.seconds, a.scale, pathlib.Path(d) / "fly.jsonl",
                           shlex.split(a.fly_args))
        ds = [x for x in lines if "seq" in x]
        summary = lines[-1]
        pol = [x for x in ds if x["mode"] == "policy"]
        clamped = sum(1 for x in pol if x["clamped"]) / max(1, len(pol))
        w = world_cost(h, a.config, cfg["uav"]["altitudes"], a.warmup_s)
        s = simulate_cost(a.tandem, a.store, a.simulate, seed, steps, warmup_steps)
        row = {"seed": seed, "world": w, "simulate": s, "policy": len(pol), "clamped": clamped,
               "fallback": summary["decisions"]["fallback"], "controller": summary.get("controller")}
        rows.append(row)
        print(f"| {seed} | {w:.2f} | {s:.2f} | {w / s:.3f} | {len(pol)} | {100 * clamped:.1f}% | {row['fallback']} |",
              flush=True)
    wm, sm = statistics.fmean(r["world"] for r in rows), statistics.fmean(r["simulate"] for r in rows)
    wse = statistics.stdev(r["world"] for r in rows) / len(rows) ** 0.5 if len(rows) > 1 else float("nan")
    sse = statistics.stdev(r["simulate"] for r in rows) / len(rows) ** 0.5 if len(rows) > 1 else float("nan")
    print(f"| mean | {wm:.2f} +- {wse:.2f} | {sm:.2f} +- {sse:.2f} | {wm / sm:.3f} | | "
          f"{100 * statistics.fmean(r['clamped'] for r in rows):.1f}% | |")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
