#!/usr/bin/env bash
# Builds the Python package (python/, PyO3 + maturin) and runs its tests (issue #21).
#
#   bash python/test.sh            # venv in $MAGAIL_PY_VENV (default /tmp/magail-py-venv)
#
# Works on a fresh Debian machine with python3: installs python3-venv / python3-dev with apt
# when missing (as root), makes or reuses the venv, installs python/requirements-test.txt
# (no torch), builds the wheel with maturin and installs it, builds the `magail` binary and
# the event-file example the tests start (unless MAGAIL_BIN and MAGAIL_TB_EXAMPLE name
# built ones), then runs pytest. Exits non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
PY=${PYTHON:-python3}
VENV=${MAGAIL_PY_VENV:-/tmp/magail-py-venv}
NICE=(nice -n 19)

# Debian splits venv/ensurepip and the headers out of python3.
if ! "$PY" -c "import venv, ensurepip" >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "== installing python3-venv python3-dev (apt)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv python3-dev >/dev/null
  else
    echo "python3 lacks venv/ensurepip: install python3-venv (as root: apt-get install python3-venv)" >&2
    exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "== creating $VENV"
  "$PY" -m venv "$VENV"
fi
echo "== pip install -r python/requirements-test.txt"
"${NICE[@]}" "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r python/requirements-test.txt

echo "== maturin build --release (python/)"
WHEELS=$(mktemp -d)
trap 'rm -rf "$WHEELS"' EXIT
"${NICE[@]}" "$VENV/bin/maturin" build --release --locked -q \
  -m python/Cargo.toml -i "$VENV/bin/python" -o "$WHEELS"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps "$WHEELS"/magail-*.whl

# The tests start a real learner, a real `magail train`/`eval`, and the example that writes
# TensorBoard events. Given both (e.g. the debug builds `cargo test --workspace` leaves in
# target/debug), they are used as they are; otherwise they are built here, with `-p magail`
# so the feature set (and the build) is the CLI's.
if [ -n "${MAGAIL_BIN:-}" ] && [ -x "${MAGAIL_BIN}" ] \
   && [ -n "${MAGAIL_TB_EXAMPLE:-}" ] && [ -x "${MAGAIL_TB_EXAMPLE}" ]; then
  echo "== using MAGAIL_BIN=$MAGAIL_BIN MAGAIL_TB_EXAMPLE=$MAGAIL_TB_EXAMPLE"
else
  echo "== cargo build --release -p magail (binary + tensorboard_from_metrics example)"
  "${NICE[@]}" cargo build --release --locked -q -p magail --bin magail --example tensorboard_from_metrics
  export MAGAIL_BIN="$REPO/target/release/magail"
  export MAGAIL_TB_EXAMPLE="$REPO/target/release/examples/tensorboard_from_metrics"
fi

echo "== pytest python/tests"
# Run from outside the source tree, so `import magail` is the installed wheel.
cd "$VENV"
"$VENV/bin/python" -m pytest -q -rs -p no:cacheprovider "$REPO/python/tests" "$@"
