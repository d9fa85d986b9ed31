"""The Python package against the CLI on the same inputs, and its errors."""

import math
import warnings

import numpy as np
import pytest

import tandem
from conftest import run


def random_states(rolls, n, seed, spread=120.0):
    """States inside the usual flying envelope, rolls drawn from the set."""
    g = np.random.default_rng(seed)
    s = np.empty((n, 9))
    s[:, [0, 1, 4, 5]] = g.uniform(-spread, spread, (n, 4))
    s[:, [2, 6]] = g.uniform(-180, 180, (n, 2))
    s[:, [3, 7]] = g.choice(rolls, (n, 2))
    s[:, 8] = g.uniform(5.0, 12.0, n)
    return s


def cli_query(trained, row, *extra):
    """(u1, u2), {(U1, U2): q} from `tandem policy query --values`."""
    p = run(
        "policy", "query", "--policy", str(trained.tdp), "--values",
        "--state", ",".join(repr(float(x)) for x in row), *extra,
    )
    u, q = {}, {}
    for line in p.stdout.splitlines():
        f = line.split()
        if f[0] in ("u1", "u2"):
            u[f[0]] = float(f[1])
        elif f[0] == "q":
            q[(float(f[1]), float(f[2]))] = float(f[3])
    return (u["u1"], u["u2"]), q, p.stderr


@pytest.fixture(scope="module")
def policy(trained):
    return tandem.Policy.load(trained.tdp)


def test_properties(trained, policy):
    assert policy.digest == trained.digest
    assert policy.roll_set_deg == [-30.0, -15.0, 0.0, 15.0, 30.0]
    assert policy.horizon is None and policy.config_toml is None
    assert policy.actions.shape == (25, 2)
    full = tandem.Policy.from_store(trained.store, trained.job)
    assert full.digest == trained.digest
    assert full.horizon == 3
    assert "horizon = 3" in full.config_toml
    assert full.config_hash == policy.config_hash
    attached = tandem.Policy.load(trained.tdp, config=trained.config)
    assert attached.horizon == 3 and attached.config_toml == full.config_toml
    assert tandem.STATE_FIELDS == ["x1", "y1", "psi1", "r1", "x2", "y2", "psi2", "r2", "v"]


def test_decide_and_q_values_match_the_cli(trained, policy):
    states = random_states(policy.roll_set_deg, 12, seed=1)
    states[0] = [60, 10, -90, 0, -20, 70, 45, 15, 8.5]  # the README's example
    u = policy.decide(states)
    q = policy.q_values(states)
    assert u.shape == (12, 2) and q.shape == (12, 25)
    acts = [tuple(a) for a in policy.actions]
    for i, row in enumerate(states):
        cu, cq, _ = cli_query(trained, row)
        assert tuple(u[i]) == cu, (i, row)
        allowed = {acts[j]: q[i, j] for j in range(25) if not math.isnan(q[i, j])}
        assert set(allowed) == set(cq), (i, row)
        for a, v in cq.items():
            # The CLI prints 3 decimals.
            assert abs(allowed[a] - v) <= 5e-4 + 1e-12 * abs(v), (i, a, allowed[a], v)
        # decide is the argmin of the allowed values.
        best = min(allowed.values())
        assert allowed[tuple(u[i])] == best
    # One state in, one row out; identical to the batch.
    assert tuple(policy.decide(states[3])) == tuple(u[3])
    assert policy.q_values(states[3]).shape == (25,)


def test_parallel_batches_equal_serial(policy):
    states = random_states(policy.roll_set_deg, 6000, seed=2)
    a = policy.decide(states, parallel=True)
    b = policy.decide(states, parallel=False)
    assert np.array_equal(a, b)
    qa = policy.q_values(states[:3000], parallel=True)
    qb = policy.q_values(states[:3000], parallel=False)
    assert np.array_equal(qa, qb, equal_nan=True)
    # Lists and transposed (non-contiguous) views read as the caller sees them.
    assert np.array_equal(policy.decide(states[:5].tolist()), a[:5])
    assert np.array_equal(policy.decide(np.asfortranarray(states[:50])), a[:50])


def test_out_of_domain_warns_and_strict_refuses(trained, policy):
    far = [900.0, 10, -90, 0, -20, 70, 45, 15, 8.5]
    cu, _, err = cli_query(trained, far)
    assert "warning: --state x1 = 900 m is outside the policy's domain" in err
    with pytest.warns(tandem.DomainWarning, match=r"states\[1, x1\] = 900 m is outside the policy's domain"):
        u = policy.decide([[60, 10, -90, 0, -20, 70, 45, 15, 8.5], far])
    assert tuple(u[1]) == cu
    with pytest.raises(ValueError, match=r"states\[0, x1\] = 900 m .*\(strict\)"):
        policy.decide([far], strict=True)
    assert run("policy", "query", "--policy", str(trained.tdp), "--strict",
               "--state", ",".join(map(str, far)), check=False).returncode != 0
    d = policy.out_of_domain([[60, 10, -90, 0, -20, 70, 45, 15, 8.5], far])
    assert list(d["row"]) == [1] and list(d["field"]) == ["x1"] and d["value"][0] == 900.0
    assert d["lo"][0] <= d["clamped"][0] <= d["hi"][0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.decide([[60, 10, -90, 0, -20, 70, 45, 15, 8.5]])  # inside: no warning


def test_cost_matches_the_cli():
    pairs = [((70, 0, 40), (0, 70, 45)), ((-35.5, 12, 60), (80, -3, 50)), ((5, 5, 100), (5, 5, 100))]
    for a, b in pairs:
        out = run("cost", "--uav1", ",".join(map(str, a)), "--uav2", ",".join(map(str, b))).stdout
        cli = dict((k, float(v)) for k, v in (line.split() for line in out.splitlines()))
        py = tandem.cost(a, b)
        assert py == cli, (a, b)
    batch = tandem.cost([p[0] for p in pairs], [p[1] for p in pairs], preset="paper")
    for i, (a, b) in enumerate(pairs):
        one = tandem.cost(a, b, preset="paper")
        assert batch["fused"][i] == one["fused"] and batch["uav2"][i] == one["uav2"]
    # One position against many.
    many = tandem.cost((70, 0, 40), [p[1] for p in pairs])
    assert many["uav1"].shape == (3,) and np.all(many["uav1"] == many["uav1"][0])


@pytest.mark.parametrize("strategy", ["coordinated", "standoff", "greedy"])
def test_simulate_matches_the_cli(trained, tmp_path, strategy):
    out = tmp_path / "sim.csv"
    run("simulate", "--job", trained.job, "--store", trained.store, "--steps", "25",
        "--seed", "7", "--strategy", strategy, "--out", str(out))
    cli = tandem.read_table(out)
    py = tandem.simulate(tandem.Policy.from_store(trained.store, trained.job),
                         steps=25, seed=7, strategy=strategy)
    assert list(py) == list(cli)
    for k in cli:
        assert np.array_equal(py[k], cli[k]), k
    # The exported file with its config flies the same run.
    tdp = tandem.simulate(tandem.Policy.load(trained.tdp), config=trained.config,
                          steps=25, seed=7, strategy=strategy)
    for k in cli:
        assert np.array_equal(tdp[k], cli[k]), k


def test_simulate_rollout_and_pandas_shape(trained):
    p = tandem.Policy.load(trained.tdp, config=trained.config)
    r = tandem.simulate(p, steps=3, seed=1, strategy="rollout", rollout_futures=4, rollout_horizon=2)
    assert {len(v) for v in r.values()} == {4}
    assert r["step"].dtype == np.int64 and r["cost"].dtype == np.float64
    s = tandem.simulate(steps=3, seed=1, strategy="standoff", preset="quick")
    assert s["cost"].shape == (4,)


def test_eval_outputs(trained, tmp_path):
    d = tmp_path / "eval"
    run("eval", "--job", trained.job, "--store", trained.store, "--runs", "4",
        "--transient-runs", "2", "--out", str(d), "--quiet", "--threads", "2")
    s = tandem.read_summary(d)
    runs = tandem.read_runs(d / "runs.csv")
    names = list(s["strategies"]["name"])
    assert names[0] == "coordinated" and "standoff" in names and "greedy" in names
    assert s["plan"]["runs"] == 4 and s["labels"]["policy_digest"] == trained.digest
    assert runs["run"].dtype == np.int64 and len(runs["strategy"]) == 4 * len(names)
    for i, name in enumerate(names):
        mine = runs["mean_cost"][runs["strategy"] == name]
        assert len(mine) == 4
        assert mine.mean() == pytest.approx(s["strategies"]["mean"][i], rel=1e-12)
    assert set(s["paired"]["baseline"]) == set(names[1:])
    with pytest.raises(FileNotFoundError, match="summary.json"):
        tandem.read_summary(tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"strategies": []}')
    with pytest.raises(ValueError, match="`paired` is missing"):
        tandem.read_summary(bad)


def test_bad_inputs_name_the_field(trained, policy, tmp_path):
    good = [60, 10, -90, 0, -20, 70, 45, 15, 8.5]
    cases = [
        (np.zeros((3, 8)), ValueError, r"states: expected shape \(n, 9\).*got \[3, 8\]"),
        ([good[:3] + [7.0] + good[4:]], ValueError, r"states\[0, r1\] = 7 deg is not in the roll set"),
        ([good, good[:7] + [20.0, 8.5]], ValueError, r"states\[1, r2\] = 20 deg"),
        ([good[:8] + [0.0]], ValueError, r"states\[0, v\] = 0 must be a positive target speed"),
        ([good[:8] + [-3.0]], ValueError, r"states\[0, v\] = -3"),
        ([good[:1] + [float("nan")] + good[2:]], ValueError, r"states\[0, y1\] = NaN is not finite"),
        ([["a"] * 9], TypeError, r"states: expected a numeric array"),
    ]
    for states, exc, msg in cases:
        for f in (policy.decide, policy.q_values, policy.out_of_domain):
            with pytest.raises(exc, match=msg):
                f(states)
    # Files.
    with pytest.raises(FileNotFoundError, match="policy file"):
        tandem.Policy.load(tmp_path / "missing.tdp")
    raw = bytearray(trained.tdp.read_bytes())
    raw[len(raw) // 2] ^= 0x40
    (tmp_path / "bad.tdp").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum does not match"):
        tandem.Policy.load(tmp_path / "bad.tdp")
    (tmp_path / "junk.tdp").write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="not a tandem policy file"):
        tandem.Policy.load(tmp_path / "junk.tdp")
    with pytest.raises(ValueError, match="config hash .* is not the policy's"):
        tandem.Policy.load(trained.tdp, preset="quick")
    # Read bounded and header first: /dev/zero fails on its magic at once.
    with pytest.raises(ValueError, match="not a tandem policy file"):
        tandem.Policy.load("/dev/zero")
    # Schema 2 (no checksum): refused unless accepted.
    good = trained.tdp.read_bytes()
    old = good[:8] + (2).to_bytes(4, "little") + good[12:-32]
    (tmp_path / "legacy.tdp").write_bytes(old)
    with pytest.raises(ValueError, match="schema 2, which has no checksum.*accept_unchecked=True"):
        tandem.Policy.load(tmp_path / "legacy.tdp")
    legacy = tandem.Policy.load(tmp_path / "legacy.tdp", accept_unchecked=True)
    assert legacy.digest == tandem.Policy.load(trained.tdp).digest
    with pytest.raises(FileNotFoundError, match="no store here"):
        tandem.Policy.from_store(tmp_path / "nostore", "small")
    with pytest.raises(ValueError, match="job = `nope`: not found"):
        tandem.Policy.from_store(trained.store, "nope")
    with pytest.raises(ValueError, match="only local stores"):
        tandem.Policy.from_store("s3://bucket/x", "small")
    # cost
    with pytest.raises(ValueError, match=r"uav1\[H\] = 0 must be positive"):
        tandem.cost((1, 2, 0), (3, 4, 5))
    with pytest.raises(ValueError, match=r"uav2\[1, X\] = inf is not finite"):
        tandem.cost((1, 2, 3), [(1, 2, 3), (float("inf"), 0, 3)])
    with pytest.raises(ValueError, match=r"uav1: expected shape \(n, 3\)"):
        tandem.cost((1, 2), (3, 4, 5))
    with pytest.raises(ValueError, match="uav1, uav2: 2 and 3 rows"):
        tandem.cost(np.ones((2, 3)), np.ones((3, 3)))
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        tandem.cost((1, 2, 3), (3, 4, 5), config=tmp_path / "nope.toml")
    with pytest.raises(ValueError, match="preset: unknown preset `huge`"):
        tandem.cost((1, 2, 3), (3, 4, 5), preset="huge")
    # simulate
    with pytest.raises(ValueError, match="steps = 0"):
        tandem.simulate(policy, config=trained.config, steps=0, seed=1)
    with pytest.raises(ValueError, match=r"steps = 100001: must be in \[1, 100000\]"):
        tandem.simulate(policy, config=trained.config, steps=100_001, seed=1)
    with pytest.raises(ValueError, match="seed = -1"):
        tandem.simulate(policy, config=trained.config, steps=3, seed=-1)
    with pytest.raises(ValueError, match="strategy = `best`"):
        tandem.simulate(policy, config=trained.config, steps=3, seed=1, strategy="best")
    with pytest.raises(ValueError, match="rollout_futures: "):
        tandem.simulate(policy, config=trained.config, steps=3, seed=1, strategy="rollout", rollout_futures=1)
    with pytest.raises(ValueError, match="config hash"):
        tandem.simulate(policy, preset="quick", steps=3, seed=1)
    with pytest.raises(ValueError, match="uncoordinated: the baseline job is read from the policy's store"):
        tandem.simulate(policy, config=trained.config, steps=3, seed=1, strategy="uncoordinated",
                        uncoordinated="u")
    with pytest.raises(ValueError, match="needs uncoordinated=JOB"):
        tandem.simulate(policy, config=trained.config, steps=3, seed=1, strategy="uncoordinated")
