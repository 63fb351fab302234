#!/usr/bin/env python3
"""Frames/s through Python (issue #21): `magail.DrivingEnv` (one world) and
`magail.VecDrivingEnv` (N worlds stepped in lockstep in Rust, GIL released), side by side with
highway-env's `highway-v0` as `bench/highway_env_compare.py` configures it (not run by CI).

Every figure is `env.step` with uniformly random actions from the action space, timed around
the step call only (drawing the actions and resetting a single env after its episode ends are
not timed; the vectorised env resets finished worlds inside `step`, so its resets are timed).
magail: 20 traffic cars, layout `circuit`, 500-frame episodes, features or camera
observation. Random steering loses the car off the road within a few hundred frames, so
episodes are shorter than 500 frames and resets frequent — on both simulators. The median of
`--repeats` repeats (after one warm-up) is reported. Target (issue #21): vectorised >= 100 000
frames/s on one core (threads=1).

The script makes its own venv (default bench/.venv) with highway-env and maturin, builds the
magail wheel from this checkout (python/) into it, and re-executes itself there.

Usage: python3 bench/python_env_compare.py [--frames 20000] [--num-envs 8 64] [--repeats 3]
       [--rebuild] [--skip-highway] [--json out.json]
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from venv_bootstrap import DEFAULT_VENV, ensure_venv, running_in  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
REQUIREMENTS = [
    ("highway_env", [["highway-env"]]),
    ("maturin", [["maturin>=1.9.4"]]),
    ("numpy", [["numpy"]]),
]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=20000, help="frames per repeat (magail)")
    p.add_argument("--highway-frames", type=int, default=1000, help="frames per repeat (highway-env)")
    p.add_argument("--num-envs", type=int, nargs="+", default=[8, 64])
    p.add_argument("--magail", default=str(REPO / "target" / "release" / "magail"),
                   help="the CLI, for `magail bench sim` as the same-moment Rust-only reference")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--venv", default=str(DEFAULT_VENV))
    p.add_argument("--rebuild", action="store_true", help="rebuild the magail wheel first")
    p.add_argument("--skip-highway", action="store_true")
    p.add_argument("--json", help="also write the results here")
    return p.parse_args()


def ensure_magail(rebuild: bool):
    """Builds python/ with maturin and installs it into this venv when needed."""
    ok = subprocess.run([sys.executable, "-c", "import magail"], capture_output=True).returncode == 0
    if ok and not rebuild:
        return
    with tempfile.TemporaryDirectory() as out:
        cmd = [
            "nice", "-n", "19", str(Path(sys.executable).with_name("maturin")), "build",
            "--release", "--locked", "-m", str(REPO / "python" / "Cargo.toml"),
            "-i", sys.executable, "-o", out,
        ]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        wheel = next(Path(out).glob("magail-*.whl"))
        # The wheel itself afresh, its dependencies only where missing (a forced reinstall
        # of those would upgrade what another package pins, e.g. imitation's gymnasium).
        pip = [sys.executable, "-m", "pip", "install", "-q"]
        subprocess.run([*pip, "--force-reinstall", "--no-deps", str(wheel)], check=True)
        subprocess.run([*pip, str(wheel)], check=True)


def median_rate(run_once, repeats):
    rates = [run_once() for _ in range(repeats + 1)][1:]  # the first is a warm-up
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates), "all": rates}


def time_single(obs, frames, repeats):
    import magail

    env = magail.DrivingEnv(obs=obs, traffic_cars=20)
    env.action_space.seed(0)
    state = {"seed": 0, "resets": 0}

    def once():
        env.reset(seed=state["seed"])
        state["seed"] += 1
        elapsed = 0.0
        for _ in range(frames):
            a = env.action_space.sample()
            t = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            elapsed += time.perf_counter() - t
            if term or trunc:
                env.reset(seed=state["seed"])
                state["seed"] += 1
                state["resets"] += 1
        return frames / elapsed

    r = median_rate(once, repeats)
    r["resets"] = state["resets"]
    return r


def time_vector(obs, num_envs, frames, repeats, threads):
    import magail

    env = magail.VecDrivingEnv(num_envs, obs=obs, traffic_cars=20, threads=threads)
    env.action_space.seed(0)
    steps = max(1, frames // num_envs)
    state = {"ended": 0}

    def once():
        env.reset(seed=1000)
        elapsed = 0.0
        for _ in range(steps):
            a = env.action_space.sample()
            t = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            elapsed += time.perf_counter() - t
            state["ended"] += int(term.sum() + trunc.sum())
        return steps * num_envs / elapsed

    r = median_rate(once, repeats)
    r["episodes_ended"] = state["ended"]
    return r


def main():
    args = parse_args()
    ensure_venv(Path(args.venv), REQUIREMENTS)
    assert running_in(Path(args.venv))
    ensure_magail(args.rebuild)
    import magail

    load_before = os.getloadavg()
    results = {}
    if not args.skip_highway:
        from highway_env_compare import time_highway

        hw = time_highway(1, args.highway_frames, args.repeats)
        results["highway-env highway-v0 (Kinematics), single env"] = {
            "median": hw["frames_per_sec_median"],
            "min": min(hw["frames_per_sec"]),
            "max": max(hw["frames_per_sec"]),
            "resets": hw["resets_on_crash"],
            "version": hw["highway_env"],
        }
    results["magail DrivingEnv, features"] = time_single("features", args.frames, args.repeats)
    for n in args.num_envs:
        for threads in (1, 2):
            results[f"magail VecDrivingEnv({n}), features, threads={threads}"] = time_vector(
                "features", n, args.frames, args.repeats, threads
            )
    results["magail DrivingEnv, camera"] = time_single("camera", args.frames // 4, args.repeats)
    for n in args.num_envs:
        results[f"magail VecDrivingEnv({n}), camera, threads=1"] = time_vector(
            "camera", n, args.frames // 4, args.repeats, 1
        )
    if Path(args.magail).exists():
        from highway_env_compare import run_magail

        ours = run_magail(args.magail, 4, args.repeats)
        fig = next(f for f in ours["figures"] if f["name"].startswith("features observation"))
        results["Rust only: magail bench sim, features + step (expert actions)"] = {
            k: fig[k] for k in ("median", "min", "max")
        }
    load_after = os.getloadavg()

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    print()
    print(f"machine: {os.cpu_count()} cores, {cpu}; Python {platform.python_version()}, magail {magail.__version__}")
    print(f"load average (1 min) before / after: {load_before[0]:.2f} / {load_after[0]:.2f}")
    hw_rate = results.get("highway-env highway-v0 (Kinematics), single env", {}).get("median")
    for name, r in results.items():
        ratio = f"  ({r['median'] / hw_rate:,.0f}x highway-env)" if hw_rate and "magail" in name else ""
        print(f"  {name}: {r['median']:,.0f} frames/s (min {r['min']:,.0f}, max {r['max']:,.0f}){ratio}")
    vec = max(
        results[f"magail VecDrivingEnv({n}), features, threads=1"]["median"] for n in args.num_envs
    )
    print(f"  target: vectorised >= 100,000 frames/s on one core: {'met' if vec >= 1e5 else 'NOT met'}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"results": results, "loadavg_before": load_before, "loadavg_after": load_after,
                 "cpu": cpu, "num_envs": args.num_envs},
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
