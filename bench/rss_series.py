#!/usr/bin/env python3
"""Resident memory of the learner over time, under `magail bench load` (issue #22, item 7).

Usage: python3 bench/rss_series.py [--every 5] [--csv rss.csv] -- \
           target/release/magail bench load --preset quick --config bc1.toml \
           --clients 64 --seconds 600

Runs the command, finds its `magail learner` child and samples that process's VmRSS, VmHWM,
RssAnon and thread count from /proc every `--every` seconds (Linux only). The load phase
starts when the command prints "serving policy version" (after setup and BC); the summary
covers that phase only: the highest RSS of its first and second half, the least-squares slope
of RSS over the second half (MiB per minute) and the rise from the first half's maximum to the
second half's. A bounded learner plateaus: second-half max ≈ first-half max and a slope near
0. The command's own output is passed through; the series goes to `--csv`. Exits with the
command's status. Not run by CI.
"""
import argparse
import os
import subprocess
import sys
import threading
import time

from peak_rss import children  # the child-process lookup, shared


def status(pid):
    fields = {}
    try:
        for line in open(f"/proc/{pid}/status"):
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM", "RssAnon", "RssFile"):
                fields[k] = int(v.split()[0]) / 1024.0
            elif k == "Threads":
                fields[k] = int(v)
    except OSError:
        return None
    return fields


def learner_of(root):
    for pid in children(root):
        try:
            argv = open(f"/proc/{pid}/cmdline").read().split("\0")
        except OSError:
            continue
        if "learner" in argv:
            return pid
    return None


def slope(points):
    """Least-squares slope of (t, y) points, per unit of t."""
    n = len(points)
    if n < 2:
        return 0.0
    mt = sum(t for t, _ in points) / n
    my = sum(y for _, y in points) / n
    var = sum((t - mt) ** 2 for t, _ in points)
    return sum((t - mt) * (y - my) for t, y in points) / var if var else 0.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--every", type=float, default=5.0)
    ap.add_argument("--csv", default="rss_series.csv")
    ap.add_argument("cmd", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    if not cmd:
        sys.exit(__doc__)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    t_start = time.monotonic()
    load_t0 = [None]

    def relay():
        for line in proc.stdout:
            sys.stdout.write(line)
            sys.stdout.flush()
            if "serving policy version" in line and load_t0[0] is None:
                load_t0[0] = time.monotonic()

    threading.Thread(target=relay, daemon=True).start()
    series = []  # (seconds since start, seconds since load start or None, fields)
    pid = None
    with open(a.csv, "w") as out:
        out.write("t_s,load_t_s,vmrss_mib,vmhwm_mib,rssanon_mib,rssfile_mib,threads\n")
        while proc.poll() is None:
            if pid is None or status(pid) is None:
                pid = learner_of(proc.pid)
            f = status(pid) if pid else None
            if f and "VmRSS" in f:
                now = time.monotonic()
                lt = None if load_t0[0] is None else now - load_t0[0]
                series.append((now - t_start, lt, f))
                out.write(
                    f"{now - t_start:.1f},{'' if lt is None else f'{lt:.1f}'},{f['VmRSS']:.1f},"
                    f"{f.get('VmHWM', 0):.1f},{f.get('RssAnon', 0):.1f},"
                    f"{f.get('RssFile', 0):.1f},{f.get('Threads', 0)}\n"
                )
                out.flush()
            time.sleep(a.every)
    load = [(lt, f["VmRSS"]) for _, lt, f in series if lt is not None]
    print(f"rss_series: exit status {proc.returncode}; {len(series)} samples, {len(load)} in the load phase; csv {a.csv}")
    if len(load) >= 4:
        end = load[-1][0]
        first = [p for p in load if p[0] <= end / 2]
        second = [p for p in load if p[0] > end / 2]
        m1, m2 = max(y for _, y in first), max(y for _, y in second)
        print(
            f"rss_series: load phase {end:.0f} s; RSS at start {load[0][1]:.0f} MiB, at end {load[-1][1]:.0f} MiB; "
            f"first-half max {m1:.0f} MiB, second-half max {m2:.0f} MiB ({m2 - m1:+.0f} MiB); "
            f"second-half slope {slope(second) * 60:+.2f} MiB/min; whole-run slope {slope(load) * 60:+.2f} MiB/min"
        )
        for q in range(4):
            part = [y for t, y in load if q * end / 4 <= t <= (q + 1) * end / 4]
            if part:
                print(f"rss_series: quarter {q + 1}: max {max(part):.0f} MiB, min {min(part):.0f} MiB")
    sys.exit(proc.returncode)


if __name__ == "__main__":
    main()
