#!/usr/bin/env python3
"""imitation's BC and GAIL on magail's expert demos through the Gymnasium env (issue #21;
optional, not run by CI), scored by magail's own protocol (`magail.evaluate`: KL and
emergent metrics against the experts on held-out seeds).

Demos: `magail demos generate --per-style N` (default 10 per style, 500 frames), read with
`magail.load_demos` and converted by `Demos.to_imitation()` (the final observation of each
episode comes from replaying the scripted expert). Observations are standardised with the
demos' mean and standard deviation, in the trajectories and in the env alike.
- BC: `imitation.algorithms.bc.BC` (its default MLP policy), `--bc-epochs` epochs.
- GAIL: `imitation.algorithms.adversarial.gail.GAIL` with SB3 PPO as the generator
  (MlpPolicy, n_steps 512, batch 128) over 4 `DrivingEnv`, `BasicRewardNet` with a
  RunningNorm input layer, `--gail-steps` environment steps.
Both act with their deterministic (mean) action at evaluation, like magail's neural policies.

imitation 1.0.1 pins gymnasium 0.29 and stable-baselines3 2.2, so this script uses its own
venv (default bench/.venv-imitation) with `imitation==1.0.1` and numpy < 2 (gymnasium 0.29
predates numpy 2), torch from PyPI, and the magail wheel built from this checkout.

Usage: python3 bench/imitation_compare.py [--magail target/release/magail] [--per-style 10]
       [--bc-epochs 5] [--gail-steps 16384] [--eval-episodes 5] [--json out.json]
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from venv_bootstrap import ensure_venv  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
REQUIREMENTS = [
    ("imitation", [["imitation==1.0.1", "numpy<2"]]),
    ("maturin", [["maturin>=1.9.4"]]),
]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--magail", default=str(REPO / "target" / "release" / "magail"))
    p.add_argument("--per-style", type=int, default=10)
    p.add_argument("--bc-epochs", type=int, default=5)
    p.add_argument("--gail-steps", type=int, default=16384)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--venv", default=str(HERE / ".venv-imitation"))
    p.add_argument("--rebuild", action="store_true")
    p.add_argument("--json")
    args = p.parse_args()
    ensure_venv(Path(args.venv), REQUIREMENTS)
    from python_env_compare import ensure_magail

    ensure_magail(args.rebuild)

    import gymnasium as gym
    import numpy as np
    import torch
    from imitation.algorithms import bc
    from imitation.algorithms.adversarial.gail import GAIL
    from imitation.data import rollout
    from imitation.rewards.reward_nets import BasicRewardNet
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    import magail

    torch.set_num_threads(1)
    out: dict = {"versions": {"torch": torch.__version__, "gymnasium": gym.__version__}}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "demos.bin"
        cmd = [args.magail, "demos", "generate", "--per-style", str(args.per_style), "--out", str(path)]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        demos = magail.load_demos(path)
        trajs = demos.to_imitation()
    sim = demos.meta["sim"]
    mean = demos.obs.mean(0)
    std = demos.obs.std(0) + 1e-3
    box = gym.spaces.Box(-np.inf, np.inf, (magail.N_FEATURES,), np.float32)

    class Standardise(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = box

        def observation(self, o):
            return ((o - mean) / std).astype(np.float32)

    def make_env():
        return Standardise(magail.DrivingEnv(config=sim, clip_actions=True))

    from imitation.data.types import Trajectory

    trajs = [
        Trajectory(((t.obs - mean) / std).astype(np.float32), t.acts, t.infos, t.terminal)
        for t in trajs
    ]
    transitions = rollout.flatten_trajectories(trajs)
    rng = np.random.default_rng(0)
    venv = DummyVecEnv([make_env for _ in range(4)])
    venv.seed(0)
    seeds = magail.eval_seeds(0, args.eval_episodes)

    def scored(policy):
        def act(obs):
            a, _ = policy.predict(((obs - mean) / std).astype(np.float32), deterministic=True)
            return a

        return magail.evaluate(act, seeds, config=sim)

    t = time.perf_counter()
    bc_trainer = bc.BC(
        observation_space=box, action_space=venv.action_space, demonstrations=transitions, rng=rng
    )
    bc_trainer.train(n_epochs=args.bc_epochs)
    out["bc"] = {"train_seconds": time.perf_counter() - t, **scored(bc_trainer.policy)}

    t = time.perf_counter()
    learner = PPO("MlpPolicy", venv, n_steps=512, batch_size=128, seed=0, device="cpu")
    reward_net = BasicRewardNet(venv.observation_space, venv.action_space, normalize_input_layer=RunningNorm)
    gail = GAIL(
        demonstrations=trajs,
        demo_batch_size=1024,
        gen_replay_buffer_capacity=2048,
        n_disc_updates_per_round=4,
        venv=venv,
        gen_algo=learner,
        reward_net=reward_net,
        allow_variable_horizon=True,
    )
    gail.train(args.gail_steps)
    out["gail"] = {"train_seconds": time.perf_counter() - t, **scored(learner.policy)}
    out["demos"] = {"episodes": len(demos), "frames": int(demos.lengths.sum())}
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
