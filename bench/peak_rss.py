#!/usr/bin/env python3
"""Peak resident memory (VmHWM) of every process of a `magail` command and its children.

Usage: python3 bench/peak_rss.py target/release/magail launch --preset quick --config bc1.toml \
           --actors 2 --iterations 3 --run-dir /tmp/peak-rss

Polls /proc every 0.3 s (Linux only) while the command runs and prints, per child process, its
role (learner, actor NAME, launch) and the highest VmHWM seen. The command's output goes to
peak_rss.log in the current directory. Not run by CI.
"""
import os
import subprocess
import sys
import time


def children(root):
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            stat = open(f"/proc/{pid}/stat").read()
            if int(stat.rsplit(")", 1)[1].split()[1]) == root:
                out.append(int(pid))
        except OSError:
            pass
    return out


def role(pid):
    argv = open(f"/proc/{pid}/cmdline").read().split("\0")
    name = next((r for r in ("learner", "actor", "launch", "train") if r in argv), "?")
    if "--name" in argv:
        name += " " + argv[argv.index("--name") + 1]
    return name


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    proc = subprocess.Popen(sys.argv[1:], stdout=open("peak_rss.log", "w"), stderr=subprocess.STDOUT)
    peak = {}
    while proc.poll() is None:
        for pid in children(proc.pid) + [proc.pid]:
            try:
                name = role(pid)
                for line in open(f"/proc/{pid}/status"):
                    if line.startswith("VmHWM"):
                        mib = int(line.split()[1]) // 1024
                        peak[(name, pid)] = max(peak.get((name, pid), 0), mib)
            except OSError:
                pass
        time.sleep(0.3)
    print(f"exit status {proc.returncode}")
    for (name, pid), mib in sorted(peak.items()):
        print(f"{name:<16} pid {pid:<8} peak RSS {mib} MiB")
    sys.exit(proc.returncode)


if __name__ == "__main__":
    main()
