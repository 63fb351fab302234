#!/usr/bin/env bash
# The project's tests, on a fresh machine as on a developer's: provisions what the tests start
# (the Prometheus server of tests/deploy_e2e.rs, from Debian's package `prometheus`), then runs
# `cargo test --workspace --locked` (extra arguments go to it), then the Python package's tests
# when the checkout has them (python/test.sh). `.ci/run` calls exactly this script.
set -euo pipefail
cd "$(dirname "$0")/.."

# Prometheus: tests/deploy_e2e.rs scrapes a running learner with the real server.
if [[ ! -x /usr/bin/prometheus ]]; then
  echo "== installing Debian's prometheus package (for tests/deploy_e2e.rs)"
  sudo=()
  [[ $(id -u) == 0 ]] || sudo=(sudo)
  if ! command -v apt-get >/dev/null 2>&1 || { [[ ${#sudo[@]} -gt 0 ]] && ! command -v sudo >/dev/null 2>&1; }; then
    echo "tests/deploy_e2e.rs starts a real Prometheus server: install /usr/bin/prometheus (Debian: apt-get install prometheus) and run this again" >&2
    exit 1
  fi
  export DEBIAN_FRONTEND=noninteractive
  "${sudo[@]}" apt-get update -qq
  "${sudo[@]}" apt-get install -y -qq --no-install-recommends prometheus >/dev/null
fi

echo "== cargo test --workspace --locked $*"
cargo test --workspace --locked "$@"

if [[ -f python/test.sh ]]; then
  echo "== python/test.sh"
  # The Python tests start the binary and the event-file example `cargo test` just built.
  MAGAIL_BIN=${MAGAIL_BIN:-$PWD/target/debug/magail} \
    MAGAIL_TB_EXAMPLE=${MAGAIL_TB_EXAMPLE:-$PWD/target/debug/examples/tensorboard_from_metrics} \
    bash python/test.sh
fi
