#!/usr/bin/env python3
"""Stable-Baselines3 PPO on `magail.DrivingEnv` for a few thousand steps (issue #21; not run
by CI): shows the Gymnasium env works with an off-the-shelf RL library, and scores the
result by magail's own evaluation protocol (`magail.evaluate`, the KL and emergent metrics of
`magail eval`, against the experts on the same held-out seeds).

PPO optimises the env's reward (progress along the track, m per frame), not imitation, so
the scores say how far a short run of a generic RL method gets from the experts' driving.
Setup: `make_vec_env` over 4 DrivingEnv (features, 20 traffic cars, 500-frame episodes,
`clip_actions=True` so the Gaussian's samples are clamped like the learner's), VecNormalize
(observations and rewards), MlpPolicy, n_steps=512, batch 128, seed 0, CPU, one torch thread.

Makes its own venv (default bench/.venv, shared with torch_trpo_compare.py) with torch and
stable-baselines3 from PyPI (the CPU-only torch index is not reachable here, so this is
PyPI's default torch wheel with its CUDA libraries, several GB) and the magail wheel built
from this checkout.

Usage: python3 bench/sb3_ppo_driving.py [--steps 8192] [--eval-episodes 5] [--json out.json]
"""

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from venv_bootstrap import DEFAULT_VENV, ensure_venv  # noqa: E402

REQUIREMENTS = [
    ("torch", [["torch"]]),
    ("stable_baselines3", [["stable-baselines3"]]),
    ("maturin", [["maturin>=1.9.4"]]),
]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=8192)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--venv", default=str(DEFAULT_VENV))
    p.add_argument("--rebuild", action="store_true")
    p.add_argument("--json")
    args = p.parse_args()
    ensure_venv(Path(args.venv), REQUIREMENTS)
    from python_env_compare import ensure_magail

    ensure_magail(args.rebuild)

    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import magail

    torch.set_num_threads(1)
    venv = make_vec_env(
        lambda: magail.DrivingEnv(traffic_cars=20, clip_actions=True), n_envs=4, seed=0
    )
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True)
    model = PPO("MlpPolicy", venv, n_steps=512, batch_size=128, seed=0, device="cpu", verbose=0)
    t = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    train_s = time.perf_counter() - t
    venv.training = False

    def policy(obs):
        actions, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
        return actions

    seeds = magail.eval_seeds(0, args.eval_episodes)
    t = time.perf_counter()
    report = magail.evaluate(policy, seeds, traffic_cars=20)
    eval_s = time.perf_counter() - t
    out = {
        "steps": model.num_timesteps,
        "train_seconds": train_s,
        "train_steps_per_second": model.num_timesteps / train_s,
        "eval_seconds": eval_s,
        "versions": {
            "torch": torch.__version__,
            "stable_baselines3": __import__("stable_baselines3").__version__,
            "numpy": np.__version__,
        },
        **report,
    }
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
