#!/usr/bin/env python3
"""imitation's BC and GAIL on magail's expert demos through the Gymnasium env (issue #21;
optional, not run by CI), scored by magail's own protocol (`magail.evaluate`: KL and
emergent metrics against the experts on the report's held-out seeds).

Protocol, the same as `magail report --preset quick` (RESULTS.md):
- Demos: the preset's, `magail demos generate --preset quick --seed 0` (3 styles × 50 × 500
  frames; byte-identical to the `demos.bin` that `magail train --preset quick` and the
  report record), or `--demos FILE`. Read with `magail.load_demos`, converted by
  `Demos.to_imitation()` (the final observation of each episode comes from replaying the
  scripted expert). Observations are standardised with the demos' mean and standard
  deviation, in the trajectories and in the env alike.
- Evaluation: `magail.evaluate` on `magail.eval_seeds(0, 20)` (the report's seeds: its
  config's seed 0 and `eval_episodes = 20`), 500 frames, the deterministic (mean) action, the
  experts' three styles on the same seeds as the reference — what `magail eval` computes.
- Budget: our quick preset's GAIL sample budget, iterations × batch episodes × episode frames
  (20 × 8 × 500 = 80 000 environment steps; read from `magail learner --preset quick --check`
  and the demos' sim config), times `--budget-x`. imitation's GAIL runs whole rounds of
  n_steps × n_envs = 2 048 steps, so it takes the largest whole number of rounds within the
  budget (79 872 steps at 1×); the steps taken are in the output.
- BC: `imitation.algorithms.bc.BC`, its default policy (MLP 32-32) and batch size (32),
  `--bc-epochs` epochs over all demos (default 8, our quick preset's `bc.epochs`). BC takes no
  environment steps, so `--budget-x` scales its epochs (8 × x).
- GAIL: `imitation.algorithms.adversarial.gail.GAIL` (logistic discriminator:
  `BasicRewardNet` with a RunningNorm input layer), SB3 PPO as the generator (MlpPolicy, SB3's
  defaults but n_steps 512 over 4 `DrivingEnv`s and batch 128), from scratch (no BC start;
  our GAIL variants start from BC).
- `--seed` seeds torch, numpy, PPO and the training envs (the demos and the evaluation seeds
  stay the report's).

imitation 1.0.1 pins gymnasium 0.29 and stable-baselines3 2.2, so this script uses its own
venv (default bench/.venv-imitation) with `imitation==1.0.1` and numpy < 2 (gymnasium 0.29
predates numpy 2), torch from PyPI, and the magail wheel built from this checkout.

Usage: python3 bench/imitation_compare.py [--magail target/release/magail] [--algo bc|gail|both]
       [--seed 0] [--budget-x 1] [--bc-epochs 8] [--gail-steps N] [--demos FILE] [--json out.json]
"""

import argparse
import json
import re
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


def preset_gail_budget(magail: str, preset: str, episode_frames: int) -> dict:
    """iterations × batch_episodes × episode_frames of `preset`, as the learner reports it."""
    r = subprocess.run(
        [magail, "learner", "--preset", preset, "--check"], capture_output=True, text=True, check=True
    )
    m = re.search(r"(\d+) GAIL iterations of (\d+) episodes", r.stdout + r.stderr)
    if not m:
        sys.exit(f"cannot read the GAIL budget from `magail learner --check`:\n{r.stdout}{r.stderr}")
    it, ep = int(m.group(1)), int(m.group(2))
    return {
        "preset": preset,
        "iterations": it,
        "batch_episodes": ep,
        "episode_frames": episode_frames,
        "env_steps": it * ep * episode_frames,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--magail", default=str(REPO / "target" / "release" / "magail"))
    p.add_argument("--preset", default="quick")
    p.add_argument("--demos", help="demo file (default: generate the preset's, seed 0)")
    p.add_argument("--algo", choices=["bc", "gail", "both"], default="both")
    p.add_argument("--seed", type=int, default=0, help="training seed (torch, numpy, PPO, envs)")
    p.add_argument("--budget-x", type=float, default=1.0, help="multiple of the preset's budget")
    p.add_argument("--bc-epochs", type=int, help="default: 8 × budget-x")
    p.add_argument("--gail-steps", type=int, help="default: the preset's budget × budget-x")
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=20)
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
    from imitation.data.types import Trajectory
    from imitation.rewards.reward_nets import BasicRewardNet
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    import magail

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    out: dict = {
        "versions": {
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
            "imitation": __import__("imitation").__version__,
            "stable_baselines3": __import__("stable_baselines3").__version__,
        },
        "seed": args.seed,
        "budget_x": args.budget_x,
    }
    with tempfile.TemporaryDirectory() as d:
        path = Path(args.demos) if args.demos else Path(d) / "demos.bin"
        if not args.demos:
            cmd = [args.magail, "demos", "generate", "--preset", args.preset, "--seed", "0",
                   "--out", str(path)]
            print("+", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
        demos = magail.load_demos(path)
        trajs = demos.to_imitation()
    sim = demos.meta["sim"]
    budget = preset_gail_budget(args.magail, args.preset, int(sim["episode_frames"]))
    out["preset_budget"] = budget
    gail_steps = args.gail_steps or int(round(budget["env_steps"] * args.budget_x))
    bc_epochs = args.bc_epochs or int(round(8 * args.budget_x))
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

    trajs = [
        Trajectory(((t.obs - mean) / std).astype(np.float32), t.acts, t.infos, t.terminal)
        for t in trajs
    ]
    transitions = rollout.flatten_trajectories(trajs)
    rng = np.random.default_rng(args.seed)
    venv = DummyVecEnv([make_env for _ in range(4)])
    venv.seed(args.seed)
    seeds = magail.eval_seeds(args.eval_seed, args.eval_episodes)

    def scored(policy):
        def act(obs):
            a, _ = policy.predict(((obs - mean) / std).astype(np.float32), deterministic=True)
            return a

        t = time.perf_counter()
        r = magail.evaluate(act, seeds, config=sim)
        r["eval_seconds"] = time.perf_counter() - t
        return r

    if args.algo in ("bc", "both"):
        t = time.perf_counter()
        bc_trainer = bc.BC(
            observation_space=box, action_space=venv.action_space, demonstrations=transitions,
            rng=rng,
        )
        bc_trainer.train(n_epochs=bc_epochs, log_interval=10**9, progress_bar=False)
        out["bc"] = {
            "epochs": bc_epochs,
            "env_steps": 0,
            "train_seconds": time.perf_counter() - t,
            **scored(bc_trainer.policy),
        }

    if args.algo in ("gail", "both"):
        t = time.perf_counter()
        learner = PPO("MlpPolicy", venv, n_steps=512, batch_size=128, seed=args.seed, device="cpu")
        reward_net = BasicRewardNet(
            venv.observation_space, venv.action_space, normalize_input_layer=RunningNorm
        )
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
        gail.train(gail_steps)
        out["gail"] = {
            "budget_steps": gail_steps,
            "env_steps": int(learner.num_timesteps),
            "train_seconds": time.perf_counter() - t,
            **scored(learner.policy),
        }
    out["demos"] = {"episodes": len(demos), "frames": int(demos.lengths.sum())}
    out["eval"] = {"seed": args.eval_seed, "episodes": len(seeds)}
    print(json.dumps(out, indent=2))
    for algo in ("bc", "gail"):
        if algo in out:
            r = out[algo]["policy"]
            e, k = r["emergent"], r["kl"]
            print(
                f"{algo} seed {args.seed} x{args.budget_x:g}: {e['distance_km']:.3f} km, "
                f"{e['offroad_frames']:.1f} off-road frames, {e['collisions']:.2f} collisions, "
                f"speed KL {k['speed']:.3f}, train {out[algo]['train_seconds']:.0f} s",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
