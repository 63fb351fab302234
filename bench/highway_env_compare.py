#!/usr/bin/env python3
"""Side-by-side simulator benchmark: highway-env against `magail bench sim`, in one run
(issue #9; not run by CI).

highway-env side: `highway-v0` configured as close to magail's default traffic as it allows:
20 other vehicles, 3 lanes, simulation and policy frequency both 10 Hz (one physics step per
frame, like magail's 0.1 s frame), the "Kinematics" observation (a feature vector per nearby
vehicle, magail's nearest equivalent to its 73 features) and "ContinuousAction" (steering and
acceleration), rendering off. Episodes last `--frames` frames (magail: 500) unless the ego
vehicle crashes first, in which case the environment is reset and the count goes on. Timed:
`env.step` with uniformly random actions (the observation is built inside `step`), excluding
resets, for `--episodes` episodes per repeat; the median over repeats is reported.

magail side: `magail bench sim --cars 20 --episodes E --repeats R --json FILE` with the same
episode count and repeats, figure "features observation + step" (the simulator replays expert
actions, 500 frames per episode, features observation each frame).

Prints both frames/s and the ratio magail / highway-env (issue target: >= 1000).

Usage: python3 bench/highway_env_compare.py [--magail target/release/magail]
       [--episodes 4] [--frames 500] [--repeats 3] [--venv bench/.venv] [--json out.json]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from venv_bootstrap import DEFAULT_VENV, ensure_venv  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
REQUIREMENTS = [("highway_env", [["highway-env"]])]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--magail", default=str(REPO / "target" / "release" / "magail"))
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--venv", default=str(DEFAULT_VENV))
    p.add_argument("--json", help="also write both results here")
    return p.parse_args()


def highway_config(frames):
    return {
        "vehicles_count": 20,
        "lanes_count": 3,
        "simulation_frequency": 10,
        "policy_frequency": 10,
        # highway-v0 counts its episode length in seconds of simulated time: at 10 Hz,
        # `frames` frames are frames / 10 s.
        "duration": frames / 10,
        "observation": {"type": "Kinematics"},
        "action": {"type": "ContinuousAction"},
        "offscreen_rendering": True,
    }


def time_highway(episodes, frames, repeats):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    env = gym.make("highway-v0", render_mode=None)
    cfg = highway_config(frames)
    env.unwrapped.configure(cfg)
    env.reset(seed=0)
    env.action_space.seed(0)
    rates, crashes = [], 0
    seed = 1
    for _ in range(repeats + 1):  # the first repeat is a warm-up
        steps, elapsed = 0, 0.0
        for _ in range(episodes):
            done_frames = 0
            env.reset(seed=seed)
            seed += 1
            while done_frames < frames:
                a = env.action_space.sample()
                t = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(a)
                elapsed += time.perf_counter() - t
                done_frames += 1
                steps += 1
                if terminated or truncated:
                    crashes += int(terminated)
                    env.reset(seed=seed)
                    seed += 1
        rates.append(steps / elapsed)
    rates = rates[1:]
    import highway_env as he

    return {
        "highway_env": getattr(he, "__version__", "unknown"),
        "frames_per_repeat": episodes * frames,
        "frames_per_sec": rates,
        "frames_per_sec_median": statistics.median(rates),
        "resets_on_crash": crashes,
        "config": {k: v for k, v in env.unwrapped.config.items() if k in cfg},
    }


def run_magail(binary, episodes, repeats):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "sim.json"
        cmd = [
            binary,
            "bench",
            "sim",
            "--cars",
            "20",
            "--episodes",
            str(episodes),
            "--repeats",
            str(repeats),
            "--json",
            str(out),
        ]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        return json.loads(out.read_text())


def main():
    args = parse_args()
    ensure_venv(Path(args.venv), REQUIREMENTS)
    if not Path(args.magail).exists():
        sys.exit(f"{args.magail} not found: build it with `cargo build --release -p magail`")
    load_before = os.getloadavg()
    hw = time_highway(args.episodes, args.frames, args.repeats)
    ours = run_magail(args.magail, args.episodes, args.repeats)
    load_after = os.getloadavg()
    fig = next(f for f in ours["figures"] if f["name"].startswith("features observation"))
    ratio = fig["median"] / hw["frames_per_sec_median"]

    print()
    print(f"machine: {ours['machine']['cores']} cores, {ours['machine']['cpu']}")
    print(
        f"load average (1 min) before / after: {load_before[0]:.2f} / {load_after[0]:.2f}"
    )
    r = hw["frames_per_sec"]
    print(
        f"  highway-env {hw['highway_env']} highway-v0 (20 vehicles, 3 lanes, 10 Hz, "
        f"Kinematics, ContinuousAction), {hw['frames_per_repeat']} frames per repeat: "
        f"{hw['frames_per_sec_median']:.0f} frames/s (min {min(r):.0f}, max {max(r):.0f}; "
        f"{hw['resets_on_crash']} crash resets)"
    )
    print(
        f"  magail bench sim (20 cars, features + step), {ours['frames_per_repeat']} "
        f"frames per repeat: {fig['median']:.0f} frames/s "
        f"(min {fig['min']:.0f}, max {fig['max']:.0f})"
    )
    print(f"  ratio magail / highway-env frames/s: {ratio:.0f} (target >= 1000)")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "highway_env": hw,
                    "magail": ours,
                    "ratio": ratio,
                    "loadavg_before": load_before,
                    "loadavg_after": load_after,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
