"""Shared fixtures: the `magail` binary (python/test.sh builds it and sets MAGAIL_BIN) and one
tiny training run that several tests read."""

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _binary(env: str, rel: str) -> Path:
    p = Path(os.environ.get(env, REPO / rel))
    if not p.is_file():
        pytest.fail(f"{p} not found: build it (python/test.sh does) or set {env}")
    return p


@pytest.fixture(scope="session")
def magail_bin() -> Path:
    return _binary("MAGAIL_BIN", "target/release/magail")


@pytest.fixture(scope="session")
def tb_example() -> Path:
    return _binary("MAGAIL_TB_EXAMPLE", "target/release/examples/tensorboard_from_metrics")


def run(cmd, timeout=600, **kw):
    """Runs a command with a bounded time; its output is shown when it fails."""
    r = subprocess.run(
        [str(c) for c in cmd],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "NO_COLOR": "1"},
        **kw,
    )
    assert r.returncode == 0, f"{cmd} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    return r


@pytest.fixture(scope="session")
def tiny_run(magail_bin, tmp_path_factory) -> Path:
    """`magail train --algo ma-gail --preset tiny`: demos.bin, metrics.jsonl, eval.json and
    eval-frames.csv of a real (seconds-long) run."""
    d = tmp_path_factory.mktemp("tiny-run")
    run([magail_bin, "train", "--algo", "ma-gail", "--preset", "tiny", "--run-dir", d])
    for f in ("config.json", "demos.bin", "metrics.jsonl", "eval.json", "eval-frames.csv"):
        assert (d / f).is_file(), f"the run left no {f}"
    return d


@pytest.fixture(scope="session")
def tiny_config(tiny_run) -> dict:
    return json.loads((tiny_run / "config.json").read_text())
