"""LearnerClient against a real `magail learner --preset tiny` on loopback."""

import os
import queue
import subprocess
import threading
import time

import numpy as np
import pytest

import magail

TOKEN = "py-test-token"


class Learner:
    """A learner child process, stopped (SIGTERM, then SIGKILL) when the test ends."""

    def __init__(self, binary, run_dir):
        self.proc = subprocess.Popen(
            [
                str(binary), "learner", "--preset", "tiny", "--listen", "127.0.0.1:0",
                "--run-dir", str(run_dir), "--max-eval-episodes", "4",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env={**os.environ, "NO_COLOR": "1", "MAGAIL_TOKEN": TOKEN},
        )
        self.lines: queue.Queue = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.proc.stdout:
            self.log.append(line.rstrip())
            self.lines.put(line.rstrip())

    def wait_line(self, prefix, limit):
        deadline = time.monotonic() + limit
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line.startswith(prefix):
                return line[len(prefix):].strip()
        pytest.fail(f"no line {prefix!r} within {limit}s:\n" + "\n".join(self.log))

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def learner(magail_bin, tmp_path_factory):
    ln = Learner(magail_bin, tmp_path_factory.mktemp("learner"))
    try:
        addr = ln.wait_line("listening on ", 60)
        client = magail.LearnerClient(f"http://{addr}", token=TOKEN)
        # Version 1 (the BC-pretrained policy) is published once pretraining is over; with
        # no actors the learner then waits in COLLECTING.
        deadline = time.monotonic() + 300
        while client.status()["policy_version"] < 1:
            assert time.monotonic() < deadline, "no policy published:\n" + "\n".join(ln.log)
            assert ln.proc.poll() is None, "learner exited:\n" + "\n".join(ln.log)
            time.sleep(0.5)
        yield addr, client
        client.close()
    finally:
        ln.stop()


def test_status(learner):
    _, c = learner
    s = c.status()
    assert s["policy_version"] >= 1 and s["phase"] == "PHASE_COLLECTING"
    assert s["batch_episodes_needed"] > 0 and s["connected_actors"] == 0
    assert isinstance(s["counters"]["accepted"], int) and s["learner_instance"]


def test_evaluate_returns_kl_and_emergent_metrics(learner):
    _, c = learner
    r = c.evaluate(episodes=2, seed=5, frames=100)
    assert r["policy_version"] >= 1 and r["episodes"] == 2 and r["frames"] == 200
    assert set(r["kl"]) == {"speed", "acceleration", "turn_rate", "jerk", "inverse_ttc"}
    assert all(v is None or v >= 0 for v in r["kl"].values())
    assert set(r["policy"]) == set(r["expert"]) == {
        "lane_changes", "offroad_frames", "collisions", "hard_brakes", "distance_km",
    }
    assert r["expert"]["distance_km"] > 0
    with pytest.raises(magail.client.LearnerError, match="INVALID_ARGUMENT"):
        c.evaluate(episodes=50)


def test_snapshot_downloads_into_numpy(learner):
    addr, c = learner
    snap = c.snapshot(timeout=60)
    assert snap.version >= 1
    assert snap.metadata["format"] == "magail-snapshot"
    assert snap.tensors and all(isinstance(v, np.ndarray) for v in snap.tensors.values())
    assert all(np.isfinite(v).all() for v in snap.tensors.values())
    assert any(v.ndim == 2 for v in snap.tensors.values())
    # Already holding it: nothing newer arrives before the deadline.
    with pytest.raises(magail.client.LearnerError, match="DEADLINE_EXCEEDED"):
        c.snapshot(have_version=snap.version, timeout=1.5)


def test_token_is_required(learner):
    addr, _ = learner
    for token in (None, "wrong"):
        with magail.LearnerClient(f"http://{addr}", token=token) as c:
            with pytest.raises(magail.client.LearnerError, match="UNAUTHENTICATED"):
                c.status()


def test_bad_client_arguments():
    for url in ("ftp://x:1", "http://host", "nonsense"):
        with pytest.raises(ValueError, match="URL"):
            magail.LearnerClient(url)
    with pytest.raises(ValueError, match="https"):
        magail.LearnerClient("http://127.0.0.1:1", tls_ca="ca.pem")
    with pytest.raises(magail.client.LearnerError, match="UNAVAILABLE"):
        magail.LearnerClient("http://127.0.0.1:1").status(timeout=2)
