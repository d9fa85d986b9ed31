"""Fixtures: the `tandem` CLI and a small policy trained with it.

The policy is the tests' one small problem, the `tiny` preset
(shared/presets/tiny.toml, which the Rust tests read too) with seed 11,
trained with `tandem train` into a temporary store and exported with
`tandem policy export --tdp` (the `.tdp` of earlier releases; the
deployment bundles are exported in test_controller.py), once per session.
"""

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
TINY = REPO / "shared" / "presets" / "tiny.toml"


def tandem_bin() -> str:
    b = os.environ.get("TANDEM_BIN") or str(REPO / "target" / "debug" / "tandem")
    if not os.access(b, os.X_OK):
        pytest.exit(f"no tandem binary at {b}: build it (cargo build -p tandem-cli) or set TANDEM_BIN", 2)
    return b


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Runs the CLI; its stdout and stderr as text."""
    p = subprocess.run([tandem_bin(), *args], capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"tandem {' '.join(args)} failed ({p.returncode}):\n{p.stderr}")
    return p


def tiny_toml(seed: int) -> str:
    """The `tiny` preset with another seed."""
    text, n = re.subn(r"^seed\s*=.*$", f"seed = {seed}", TINY.read_text(), count=1, flags=re.M)
    assert n == 1, "tiny.toml has no seed line"
    return text


class Trained:
    """A trained job: its store, job name, config file and exported file."""

    def __init__(self, root: Path):
        self.root = root
        self.store = str(root / "store")
        self.job = "small"
        self.config = root / "small.toml"
        self.tdp = root / "small.tdp"
        self.digest = ""


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> Trained:
    t = Trained(tmp_path_factory.mktemp("trained"))
    t.config.write_text(tiny_toml(seed=11))
    run("train", "--config", str(t.config), "--job", t.job, "--store", t.store, "--quiet")
    out = run("policy", "export", t.job, "--tdp", "--store", t.store, "--out", str(t.tdp)).stdout
    m = re.search(r"^digest (\w+)$", out, flags=re.M)
    assert m, out
    t.digest = m.group(1)
    return t
