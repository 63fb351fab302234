#!/usr/bin/env python3
"""Wasted work of standalone actors: one `magail learner` and N `magail actor` processes (default
lockstep, as an operator would start them) on 127.0.0.1, until the learner finishes.

Usage: python3 bench/standalone_actors.py target/release/magail --actors 2 --iterations 5 \
           [--preset quick] [--config bc1.toml] [--run-dir /tmp/standalone]

Every 0.2 s it reads the learner's phase from its /metrics and each actor's CPU time from
/proc/PID/stat (Linux only), and reports at the end:
  - episodes accepted, rejected as QUEUE_FULL and as STALE_VERSION (learner /metrics),
    and those rejections as a share of accepted;
  - the actors' CPU (cores, summed over actors) while the learner trains (phase 3) and while
    it collects (phase 2).
Ports are ephemeral loopback ports. Not run by CI.
"""
import argparse
import os
import re
import subprocess
import sys
import time
import urllib.request

TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid):
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / TICK
    except OSError:
        return None


def scrape(url):
    try:
        return urllib.request.urlopen(url, timeout=2).read().decode()
    except OSError:
        return ""


def sample(text, series):
    for line in text.splitlines():
        if line.startswith(series + " "):
            return float(line.split()[-1])
    return 0.0


def wait_line(proc, prefix, limit=120):
    deadline = time.time() + limit
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(prefix):
            return line[len(prefix):].strip()
    sys.exit(f"no line starting with {prefix!r} within {limit} s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("magail")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--config")
    ap.add_argument("--run-dir", default="/tmp/magail-standalone")
    a = ap.parse_args()
    env = dict(os.environ, MAGAIL_TOKEN="standalone-bench", NO_COLOR="1")
    largs = [a.magail, "--log", "warn", "learner", "--preset", a.preset, "--iterations",
             str(a.iterations), "--run-dir", a.run_dir, "--listen", "127.0.0.1:0",
             "--metrics-addr", "127.0.0.1:0", "--serve-after-training", "30"]
    if a.config:
        largs += ["--config", a.config]
    learner = subprocess.Popen(largs, stdout=subprocess.PIPE, text=True, env=env)
    addr = wait_line(learner, "listening on ")
    metrics = wait_line(learner, "metrics on ")
    actors = [subprocess.Popen([a.magail, "--log", "warn", "actor", "--learner", f"http://{addr}",
                                "--name", f"actor-{k}"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, env=env)
              for k in range(1, a.actors + 1)]
    cpu = {2: 0.0, 3: 0.0}
    wall = {2: 0.0, 3: 0.0}
    last_t, last_cpu = time.time(), [cpu_seconds(p.pid) or 0.0 for p in actors]
    try:
        while True:
            time.sleep(0.2)
            text = scrape(metrics)
            phase = int(sample(text, "magail_phase"))
            now = time.time()
            cur = [cpu_seconds(p.pid) for p in actors]
            if phase in cpu and all(c is not None for c in cur):
                cpu[phase] += sum(c - l for c, l in zip(cur, last_cpu))
                wall[phase] += now - last_t
            last_t, last_cpu = now, [c if c is not None else l for c, l in zip(cur, last_cpu)]
            if phase == 5 or learner.poll() is not None:
                break
        text = scrape(metrics)
    finally:
        for p in actors:
            p.terminate()
        learner.terminate()
        for p in actors + [learner]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    accepted = sample(text, "magail_trajectories_accepted_total")
    full = sample(text, 'magail_trajectories_rejected_total{reason="QUEUE_FULL"}')
    stale = sample(text, 'magail_trajectories_rejected_total{reason="STALE_VERSION"}')
    print(f"{a.actors} standalone actor(s), preset {a.preset}, {a.iterations} iterations")
    print(f"  accepted {accepted:.0f}, QUEUE_FULL {full:.0f}, STALE_VERSION {stale:.0f}: "
          f"{100 * (full + stale) / max(accepted, 1):.1f} % of accepted")
    for phase, name in ((2, "collecting"), (3, "training (update)")):
        w = wall[phase]
        print(f"  actors' CPU while {name}: {cpu[phase]:.2f} CPU-s over {w:.1f} s wall "
              f"= {cpu[phase] / max(w, 1e-9):.2f} cores")


if __name__ == "__main__":
    main()
