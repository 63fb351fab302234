#!/usr/bin/env python3
"""Side-by-side learner benchmark: sb3-contrib's TRPO (PyTorch) against `magail bench
learner --mlp-only`, on the same work, in one run (issue #9; not run by CI).

The work, on both sides: one TRPO update from one batch of 8 000 samples of 73-dim
observations and 3-dim continuous actions, with a Gaussian policy whose mean is a 64x64 tanh
MLP (state-independent log-std) and a separate 64x64 tanh value net; advantages normalised;
surrogate gradient, 10 conjugate-gradient iterations on Fisher-vector products of the whole
batch (damping 0.1), a KL line search at max KL 0.01 (at most 10 shrinks), and 10 value-net
steps of Adam (lr 1e-3) on the whole batch (sb3 `batch_size` = 8 000, so each of the 10
critic updates is one full-batch step, as in magail's value fit).

sb3 side: a `TRPO("MlpPolicy", ...)` on a single-environment `DummyVecEnv` whose Box spaces
have those shapes. Its rollout buffer is filled once with seeded synthetic data (standard
normal observations, actions/values/log-probabilities from the policy itself, standard-normal
rewards), the returns and advantages are computed, and then `model.train()` is timed, with the
policy, value net and optimiser restored to their starting state before every repeat (so every
repeat does the same work). Timed: `train()` only, i.e. what magail's figure covers (its
figure also includes the forward pass at the old parameters, which `train()` does too).

magail side: `magail bench learner --mlp-only --json FILE` with the same sample count,
repeats and thread count (default one thread on both sides: `torch.set_num_threads`, and
magail's rayon pool). It measures the update at both `[learner] precision` settings (f64, the
training default, and f32, the MLP fast path).

The two sides alternate in rounds (default 3; each round is `--repeats` sb3 updates, then one
`magail bench learner` run of `--repeats` repeats), so both see the same state of a shared
machine. Prints every round's medians and ratios magail / sb3, and the median over rounds of
the ratio of the faster precision, labelled (issue target: >= 3).

Usage: python3 bench/torch_trpo_compare.py [--magail target/release/magail] [--repeats 5]
       [--rounds 3] [--samples 8000] [--threads 1] [--venv bench/.venv] [--json out.json]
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
OBS_DIM = 73
ACT_DIM = 3

REQUIREMENTS = [
    (
        "torch",
        [
            ["torch", "--index-url", "https://download.pytorch.org/whl/cpu"],
            ["torch"],
        ],
    ),
    ("stable_baselines3", [["stable-baselines3"]]),
    ("sb3_contrib", [["sb3-contrib"]]),
]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--magail", default=str(REPO / "target" / "release" / "magail"))
    p.add_argument("--samples", type=int, default=8000)
    p.add_argument("--repeats", type=int, default=5, help="timed repeats per side per round")
    p.add_argument("--rounds", type=int, default=3, help="alternating sb3 / magail rounds")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--venv", default=str(DEFAULT_VENV))
    p.add_argument("--json", help="also write both results here")
    return p.parse_args()


def build_sb3_model(samples, seed):
    import gymnasium as gym
    import numpy as np
    import torch
    from sb3_contrib import TRPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    class SyntheticEnv(gym.Env):
        """Only its spaces matter: the rollout buffer is filled directly."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}

    model = TRPO(
        "MlpPolicy",
        DummyVecEnv([SyntheticEnv]),
        n_steps=samples,
        batch_size=samples,
        learning_rate=1e-3,
        cg_max_steps=10,
        cg_damping=0.1,
        target_kl=0.01,
        n_critic_updates=10,
        line_search_max_iter=10,
        sub_sampling_factor=1,
        policy_kwargs=dict(
            net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh
        ),
        device="cpu",
        seed=seed,
    )
    model.set_logger(configure(folder=None, format_strings=[]))

    rng = np.random.default_rng(seed)
    buf = model.rollout_buffer
    buf.reset()
    episode_start = np.ones(1, np.float32)
    with torch.no_grad():
        for _ in range(samples):
            obs = rng.standard_normal((1, OBS_DIM)).astype(np.float32)
            actions, values, log_probs = model.policy(torch.as_tensor(obs))
            reward = rng.standard_normal(1).astype(np.float32)
            buf.add(obs, actions.numpy(), reward, episode_start, values, log_probs)
            episode_start = np.zeros(1, np.float32)
        last = model.policy.predict_values(
            torch.as_tensor(rng.standard_normal((1, OBS_DIM)).astype(np.float32))
        )
    buf.compute_returns_and_advantage(last_values=last, dones=np.zeros(1))
    return model


class Sb3Timer:
    """One sb3 model and its buffer, timed in blocks of repeats from the same start."""

    def __init__(self, samples, threads):
        import copy

        import torch

        torch.set_num_threads(threads)
        self.torch = torch
        self.samples = samples
        self.model = build_sb3_model(samples, seed=0)
        self.start_policy = copy.deepcopy(self.model.policy.state_dict())
        self.start_opt = copy.deepcopy(self.model.policy.optimizer.state_dict())
        self.warm = False

    def block(self, repeats):
        model = self.model
        times = []
        # The very first run is a warm-up.
        for k in range(repeats + (0 if self.warm else 1)):
            model.policy.load_state_dict(self.start_policy)
            model.policy.optimizer.load_state_dict(self.start_opt)
            t = time.perf_counter()
            model.train()
            dt = time.perf_counter() - t
            if self.warm or k > 0:
                times.append(dt)
        self.warm = True
        return times

    def summary(self, times):
        return {
            "torch": self.torch.__version__,
            "policy_and_value_params": sum(p.numel() for p in self.model.policy.parameters()),
            "threads": self.torch.get_num_threads(),
            "train_seconds": times,
            "train_seconds_median": statistics.median(times),
            "samples_per_sec_median": self.samples / statistics.median(times),
            "last_kl": self.model.logger.name_to_value.get("train/kl_divergence_loss"),
        }


def run_magail(binary, samples, repeats, threads):
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "learner.json"
        cmd = [
            binary,
            "bench",
            "learner",
            "--mlp-only",
            "--samples",
            str(samples),
            "--repeats",
            str(repeats),
            "--threads",
            str(threads),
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
    timer = Sb3Timer(args.samples, args.threads)
    # Rounds alternate the two sides so both see the same machine: on a shared VM the speed
    # of either drifts by tens of percent within a minute, which a single sb3 block followed by
    # a single magail block turns into the ratio.
    rounds = []
    for _ in range(args.rounds):
        sb3_times = timer.block(args.repeats)
        ours = run_magail(args.magail, args.samples, args.repeats, args.threads)
        works = {w["precision"]: w for w in ours["works"] if w["work"] == "mlp-only"}
        sb3_sps = args.samples / statistics.median(sb3_times)
        rounds.append(
            {
                "sb3_seconds": sb3_times,
                "sb3_samples_per_sec": sb3_sps,
                "magail": ours,
                "ratios": {
                    p: w["samples_per_sec"]["median"] / sb3_sps for p, w in works.items()
                },
            }
        )
    load_after = os.getloadavg()
    all_sb3 = [t for r in rounds for t in r["sb3_seconds"]]
    sb3 = timer.summary(all_sb3)
    precisions = list(rounds[0]["ratios"])
    # `magail bench learner --mlp-only` measures both `[learner] precision` settings; the
    # comparison names each and takes the faster one as magail's figure, labelled. The
    # headline is the median over rounds of each round's ratio.
    ratios = {p: statistics.median(r["ratios"][p] for r in rounds) for p in precisions}
    best = max(ratios, key=ratios.get)
    ratio = ratios[best]
    ours = rounds[-1]["magail"]

    print()
    print(f"machine: {ours['machine']['cores']} cores, {ours['machine']['cpu']}")
    print(
        f"load average (1 min) before / after: {load_before[0]:.2f} / {load_after[0]:.2f}"
    )
    print(
        f"work: one TRPO update, {args.samples} samples, 64x64 tanh policy + value net, "
        f"73-dim obs, 3-dim actions, CG 10, damping 0.1, max KL 0.01, 10 value steps, "
        f"{args.threads} thread(s) on both sides; {args.rounds} alternating rounds of "
        f"{args.repeats} repeats per side"
    )
    print(f"magail's f32 path: {ours.get('f32_kernels', 'matrixmultiply f32 kernels')}")
    for k, r in enumerate(rounds):
        t = r["sb3_seconds"]
        line = (
            f"  round {k + 1}: sb3-contrib TRPO.train() (torch {sb3['torch']}, f32) "
            f"{statistics.median(t):.4f} s (min {min(t):.4f}, max {max(t):.4f})"
        )
        for p in precisions:
            w = next(
                w
                for w in r["magail"]["works"]
                if w["work"] == "mlp-only" and w["precision"] == p
            )
            it = w["iteration_seconds"]
            line += (
                f"; magail {p} {it['median']:.4f} s (min {it['min']:.4f}, "
                f"max {it['max']:.4f}), ratio {r['ratios'][p]:.2f}"
            )
        print(line)
    for p in precisions:
        per_round = ", ".join(f"{r['ratios'][p]:.2f}" for r in rounds)
        print(f"  magail ({p}) / sb3-contrib samples/s per round: {per_round}")
    print(
        f"  ratio magail ({best}, the faster precision) / sb3-contrib samples/s, median of "
        f"{args.rounds} rounds: {ratio:.2f} (target >= 3)"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "sb3_contrib": sb3,
                    "rounds": rounds,
                    "ratio": ratio,
                    "ratio_precision": best,
                    "ratios": ratios,
                    "loadavg_before": load_before,
                    "loadavg_after": load_after,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
