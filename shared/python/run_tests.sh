#!/usr/bin/env bash
# Builds the `tandem` CLI and the Python wheel, installs the wheel into
# target/ci-venv (the venv .ci/run creates) and runs the pytest suite,
# which checks the package against the CLI. Run from anywhere; extra
# arguments go to pytest. Needs python3 with venv/pip and PyPI (maturin,
# numpy, pytest and jsbsim, the optional extra tandem.rolls records with,
# are installed into the venv on first use).
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$PWD
venv=${TANDEM_VENV:-$root/target/ci-venv}

if [[ ! -x $venv/bin/python ]]; then
  mkdir -p "$(dirname "$venv")"
  python3 -m venv "$venv"
fi
py=$venv/bin/python
if ! "$py" -m pip --version >/dev/null 2>&1; then
  # A venv created --without-pip (.ci/run's fallback) borrows the system pip.
  pip=(python3 -m pip --python "$py")
else
  pip=("$py" -m pip)
fi
if ! "$py" -c 'import maturin, numpy, pytest, jsbsim' >/dev/null 2>&1; then
  "${pip[@]}" install -q --no-compile --disable-pip-version-check --no-input \
    'maturin==1.13.1' 'numpy>=1.21,<3' 'pytest==9.2.0' 'jsbsim==1.3.3'
fi
# The JSBSim tests (tandem[jsbsim], test_rolls.py) fail rather than skip
# when jsbsim is missing: this script installs it, so a skip would hide a
# broken install. Set TANDEM_REQUIRE_JSBSIM=0 to let them skip.
export TANDEM_REQUIRE_JSBSIM=${TANDEM_REQUIRE_JSBSIM:-1}

# The dev profile is optimised in this workspace (Cargo.toml) and is what
# `cargo test --workspace` builds: CI reuses its artifacts.
if [[ -z ${TANDEM_BIN:-} || ! -x $TANDEM_BIN ]]; then
  cargo build -p tandem-cli --bin tandem
  TANDEM_BIN=$root/target/debug/tandem
fi
# The wheel is built from the workspace (shared target dir, Cargo.lock).
rm -rf target/wheels-py
"$venv/bin/maturin" build --quiet -m shared/python/Cargo.toml -i "$py" -o target/wheels-py
"${pip[@]}" install -q --disable-pip-version-check --no-input --no-deps --force-reinstall target/wheels-py/tandem-*.whl

export TANDEM_BIN
# From the tests' directory with the repository's package dir off the path:
# the installed wheel is what is tested, not the source tree.
cd shared/python/tests
exec "$py" -m pytest -q -p no:cacheprovider "$@" .
