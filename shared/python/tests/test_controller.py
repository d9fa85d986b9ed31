"""`tandem.Controller` on deployment bundles of every kind, against the
CLI's controller (`tandem policy query`, which `tandem fly` decides with)."""

import re
import warnings

import numpy as np
import pytest

import tandem
from conftest import run
from test_tandem import random_states

STATE = [60.0, 10.0, -90.0, 0.0, -20.0, 70.0, 45.0, 15.0, 8.5]


@pytest.fixture(scope="module")
def bundles(trained):
    """Bundles of the fitted policy, of a decoupled (uncoordinated) job on
    the same config, and of rollout (8 futures) on each."""
    run("train", "--config", str(trained.config), "--job", "dec", "--store", trained.store,
        "--baseline", "uncoordinated", "--quiet")
    out = {}
    for name, args in {
        "fitted": [trained.job],
        "decoupled": ["dec"],
        "rollout(fitted)": ["--strategy", "rollout", "--base", trained.job, "--rollout-futures", "8"],
        "rollout(decoupled)": ["--strategy", "rollout", "--base", "dec", "--rollout-futures", "8"],
    }.items():
        path = trained.root / f"{name}.bundle"
        stdout = run("policy", "export", *args, "--store", trained.store, "--out", str(path)).stdout
        assert f"bundle {name} (" in stdout, stdout
        out[name] = path
    return out


def cli_decide(path, row, seq):
    p = run("policy", "query", "--policy", str(path), "--decision", str(seq),
            "--state", ",".join(repr(float(x)) for x in row))
    u = dict(re.findall(r"(?m)^(u[12]) (\S+)$", p.stdout))
    return float(u["u1"]), float(u["u2"])


@pytest.mark.parametrize("kind", ["fitted", "decoupled", "rollout(fitted)", "rollout(decoupled)"])
def test_every_kind_decides_as_the_cli(bundles, kind):
    c = tandem.Controller.load(bundles[kind])
    assert c.kind == kind
    assert c.roll_set_deg == [-30.0, -15.0, 0.0, 15.0, 30.0]
    assert (c.rollout is not None) == kind.startswith("rollout")
    states = random_states(c.roll_set_deg, 6, seed=3, spread=60.0)
    with warnings.catch_warnings():
        # Clamped states are the CLI's too (it warns per state).
        warnings.simplefilter("ignore", tandem.DomainWarning)
        got = c.decide(states, first_seq=40)
        one = c.decide(states[2], first_seq=42)
    assert got.shape == (6, 2)
    for i, row in enumerate(states):
        assert tuple(got[i]) == cli_decide(bundles[kind], row, 40 + i), (kind, i)
    # One state gives one row; the same decision number, the same bits.
    assert one.shape == (2,) and tuple(one) == tuple(got[2])


def test_fitted_bundle_is_the_policy(bundles, trained):
    policy = tandem.Policy.load(trained.tdp)
    c = tandem.Controller.load(bundles["fitted"])
    states = random_states(c.roll_set_deg, 300, seed=4, spread=50.0)
    assert np.array_equal(c.decide(states), policy.decide(states))
    # tandem.Policy reads a fitted bundle too (its Q_0 queries).
    assert tandem.Policy.load(bundles["fitted"]).digest == policy.digest
    with pytest.raises(ValueError, match="no fitted Q_0"):
        tandem.Policy.load(bundles["decoupled"])


def test_rollout_futures_replay_and_are_checked(bundles):
    c = tandem.Controller.load(bundles["rollout(decoupled)"])
    assert c.rollout["futures"] == 8
    row = [STATE]
    assert np.array_equal(c.decide(row, first_seq=9), c.decide(row, first_seq=9, futures=8))
    # With fewer than two futures the base (decoupled) action is flown.
    base = tandem.Controller.load(bundles["decoupled"]).decide(row, first_seq=9)
    assert np.array_equal(c.decide(row, first_seq=9, futures=1), base)
    with pytest.raises(ValueError, match="at most 8"):
        c.decide(row, futures=9)
    with pytest.raises(ValueError, match="scores no futures"):
        tandem.Controller.load(bundles["fitted"]).decide(row, futures=2)


def test_damaged_bundles_are_refused(bundles, tmp_path):
    b = bundles["rollout(fitted)"].read_bytes()
    flipped = bytearray(b)
    flipped[len(b) // 3] ^= 0x10
    (tmp_path / "flipped").write_bytes(bytes(flipped))
    (tmp_path / "short").write_bytes(b[: len(b) // 2])
    for name in ("flipped", "short"):
        with pytest.raises(ValueError, match="checksum"):
            tandem.Controller.load(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        tandem.Controller.load(tmp_path / "absent")
