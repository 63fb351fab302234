#!/usr/bin/env python3
"""A userspace stand-in for `tc qdisc ... netem delay D loss P` on one routed link.

Usage (inside a router network namespace, as root):
    python3 bench/netem_tun.py --dev tun1 --delay-ms 25 --loss 0.01 --seed 1 --ready FILE

Creates the TUN device DEV (no packet-info header, so the kernel segments GSO packets to the
MTU before they reach it) and forwards every IP packet it receives back into the kernel through
the same device after DELAY, dropping each packet with probability LOSS (a seeded RNG, so a
run's losses are reproducible up to timing). Routing decides which packets go through it
(bench/netns_scenario.sh sends both directions of one learner–actor link through one device,
so the round trip gets 2 × DELAY); packets written back arrive with the input interface DEV
and take the main routing table to their destination. Like netem, the queue is FIFO (a fixed
delay keeps the order) and holds at most --limit packets (1000, netem's default); more are
dropped and counted.

SIGUSR1 cuts the link (every packet dropped: a partition, like `netem loss 100%`), SIGUSR2
heals it, SIGTERM prints the counters (packets in, lost, cut, overflowed, forwarded) on stdout
and exits. Needed where the kernel has no sch_netem (this machine's has none).
"""
import argparse
import collections
import fcntl
import os
import random
import select
import signal
import struct
import sys
import time

TUNSETIFF = 0x400454CA
IFF_TUN = 0x0001
IFF_NO_PI = 0x1000


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dev", required=True)
    ap.add_argument("--delay-ms", type=float, default=25.0)
    ap.add_argument("--loss", type=float, default=0.01)
    ap.add_argument("--limit", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--ready", help="file written once the device exists")
    a = ap.parse_args()

    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", a.dev.encode(), IFF_TUN | IFF_NO_PI))
    rng = random.Random(a.seed)
    delay = a.delay_ms / 1000.0
    queue = collections.deque()  # (release time, packet)
    state = {"cut": False, "stop": False}
    n = collections.Counter()

    def cut(_s, _f):
        state["cut"] = True
        print(f"{time.strftime('%T')} {a.dev}: link cut", flush=True)

    def heal(_s, _f):
        state["cut"] = False
        print(f"{time.strftime('%T')} {a.dev}: link healed", flush=True)

    def stop(_s, _f):
        state["stop"] = True

    signal.signal(signal.SIGUSR1, cut)
    signal.signal(signal.SIGUSR2, heal)
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    if a.ready:
        with open(a.ready, "w") as f:
            f.write(f"{os.getpid()}\n")
    print(f"{a.dev}: delay {a.delay_ms} ms, loss {a.loss:.2%}, limit {a.limit}", flush=True)

    while not state["stop"]:
        now = time.monotonic()
        while queue and queue[0][0] <= now:
            _, pkt = queue.popleft()
            try:
                os.write(fd, pkt)
                n["forwarded"] += 1
            except OSError:
                n["write_errors"] += 1
        timeout = max(0.0, queue[0][0] - now) if queue else 0.5
        try:
            readable, _, _ = select.select([fd], [], [], timeout)
        except InterruptedError:
            continue
        if not readable:
            continue
        while True:
            try:
                pkt = os.read(fd, 65536)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            n["in"] += 1
            if state["cut"]:
                n["cut"] += 1
            elif a.loss > 0 and rng.random() < a.loss:
                n["lost"] += 1
            elif len(queue) >= a.limit:
                n["overflow"] += 1
            else:
                queue.append((time.monotonic() + delay, pkt))
    print(
        f"{a.dev}: packets in {n['in']}, lost {n['lost']} ({n['lost'] / max(1, n['in'] - n['cut']):.2%} of those not cut), "
        f"cut {n['cut']}, overflow {n['overflow']}, forwarded {n['forwarded']}, "
        f"write errors {n['write_errors']}",
        flush=True,
    )
    sys.exit(0)


if __name__ == "__main__":
    main()
