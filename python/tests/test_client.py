"""LearnerClient against a real `magail learner --preset tiny` on loopback."""

import gc
import os
import queue
import re
import shutil
import subprocess
import threading
import time
import warnings

import numpy as np
import pytest

import magail

TOKEN = "py-test-token"


class Learner:
    """A learner child process, stopped (SIGTERM, then SIGKILL) when the test ends."""

    def __init__(self, binary, run_dir, extra=(), token_env=True):
        env = {k: v for k, v in os.environ.items() if k != "MAGAIL_TOKEN"}
        env["NO_COLOR"] = "1"
        if token_env:
            env["MAGAIL_TOKEN"] = TOKEN
        self.proc = subprocess.Popen(
            [
                str(binary), "learner", "--preset", "tiny", "--listen", "127.0.0.1:0",
                "--run-dir", str(run_dir), "--max-eval-episodes", "4", *map(str, extra),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        self.lines: queue.Queue = queue.Queue()
        self.log: list[str] = []
        self._pump_thread = threading.Thread(target=self._pump, daemon=True)
        self._pump_thread.start()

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
        # The pipe is ours to close: left to the garbage collector, its ResourceWarning lands
        # in whichever later test happens to record warnings (test_env's checker did).
        self._pump_thread.join(timeout=10)
        self.proc.stdout.close()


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


def test_a_stopped_learner_leaves_no_pipe_for_the_garbage_collector(magail_bin, tmp_path):
    # An unclosed pipe's ResourceWarning surfaces in whichever later test records warnings.
    ln = Learner(magail_bin, tmp_path / "run")
    try:
        ln.wait_line("listening on ", 60)
    finally:
        ln.stop()
    assert ln.proc.stdout.closed
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        del ln
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], caught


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


# --- TLS: LearnerClient(url, token, tls_ca) against a learner serving --tls-cert/--tls-key ---

OPENSSL_CNF = """\
[req]
distinguished_name = dn
prompt = no
[dn]
CN = unused
[ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
[leaf]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth
subjectAltName = IP:127.0.0.1, DNS:localhost
authorityKeyIdentifier = keyid
"""


def _openssl(*args, cwd):
    r = subprocess.run(
        ["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60,
        env={**os.environ, "OPENSSL_CONF": str(cwd / "openssl.cnf")},
    )
    assert r.returncode == 0, f"openssl {' '.join(args)} exited {r.returncode}:\n{r.stderr}"


def _make_pki(d):
    """A CA, a server certificate for 127.0.0.1 / localhost signed by it (P-256, PKCS#8 key),
    and an unrelated CA; all made by the `openssl` CLI."""
    (d / "openssl.cnf").write_text(OPENSSL_CNF)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for name, cn in (("ca", "magail test CA"), ("other-ca", "someone else's CA")):
        _openssl(
            "req", "-config", "openssl.cnf", "-x509", *ec, "-keyout", f"{name}.key",
            "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={cn}", "-extensions", "ca",
            cwd=d,
        )
    _openssl(
        "req", "-config", "openssl.cnf", "-new", *ec, "-keyout", "learner.key",
        "-out", "learner.csr", "-subj", "/CN=magail learner", cwd=d,
    )
    _openssl(
        "x509", "-req", "-in", "learner.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-set_serial", "2", "-days", "2", "-extfile", "openssl.cnf", "-extensions", "leaf",
        "-out", "learner.pem", cwd=d,
    )
    return {n: d / f"{n}.pem" for n in ("ca", "other-ca", "learner")} | {"key": d / "learner.key"}


TLS_TOKEN = "tls-test-token"


@pytest.fixture(scope="module")
def tls_learner(magail_bin, tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip(
            "SKIPPED LOUDLY: the `openssl` CLI is not installed, so no certificate can be made "
            "for the TLS test of LearnerClient (apt-get install openssl)"
        )
    pki = _make_pki(tmp_path_factory.mktemp("pki"))
    # The token by flag this time (the other learner takes MAGAIL_TOKEN).
    ln = Learner(
        magail_bin,
        tmp_path_factory.mktemp("tls-learner"),
        ["--tls-cert", pki["learner"], "--tls-key", pki["key"], "--auth-token", TLS_TOKEN],
        token_env=False,
    )
    try:
        addr = ln.wait_line("listening on ", 60)
        yield addr, pki, ln
    finally:
        ln.stop()


def _status_within(client, ln, limit=30):
    """status(), retried for at most `limit` s while the learner comes up; the last error
    is raised."""
    deadline = time.monotonic() + limit
    while True:
        try:
            return client.status(timeout=5)
        except magail.client.LearnerError:
            if time.monotonic() > deadline or ln.proc.poll() is not None:
                raise
            time.sleep(0.5)


def test_tls_status_with_the_ca_and_token(tls_learner):
    addr, pki, ln = tls_learner
    port = addr.rsplit(":", 1)[1]
    for host in ("127.0.0.1", "localhost"):  # the certificate names both
        with magail.LearnerClient(
            f"https://{host}:{port}", token=TLS_TOKEN, tls_ca=str(pki["ca"])
        ) as c:
            s = _status_within(c, ln)
            assert s["learner_instance"] and s["policy_version"] >= 0, s


def test_tls_without_the_ca_fails_the_handshake(tls_learner):
    addr, pki, ln = tls_learner
    # Without tls_ca the system's roots are trusted, which do not include our CA; with
    # someone else's CA the chain does not verify either.
    for ca in (None, str(pki["other-ca"])):
        with magail.LearnerClient(f"https://{addr}", token=TLS_TOKEN, tls_ca=ca) as c:
            with pytest.raises(magail.client.LearnerError) as e:
                c.status(timeout=5)
        assert e.value.code.name == "UNAVAILABLE", e.value
        assert re.search(r"(?i)certificate|handshake|ssl", e.value.details), e.value
    # Plain HTTP/2 to the TLS port is refused too, never answered.
    with magail.LearnerClient(f"http://{addr}", token=TLS_TOKEN) as c:
        with pytest.raises(magail.client.LearnerError, match="UNAVAILABLE"):
            c.status(timeout=5)
    assert ln.proc.poll() is None, "the learner died:\n" + "\n".join(ln.log)


def test_tls_with_a_wrong_token_is_unauthenticated(tls_learner):
    addr, pki, ln = tls_learner
    with magail.LearnerClient(f"https://{addr}", token=TLS_TOKEN, tls_ca=str(pki["ca"])) as c:
        _status_within(c, ln)  # the channel itself works
    for token in ("wrong-token", None):
        with magail.LearnerClient(f"https://{addr}", token=token, tls_ca=str(pki["ca"])) as c:
            with pytest.raises(magail.client.LearnerError) as e:
                c.status(timeout=5)
        assert e.value.code.name == "UNAUTHENTICATED", e.value
