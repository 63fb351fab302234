"""The evaluation protocol of docs/design.md §7, by the Rust code `magail eval` runs
(`magail_sim::metrics::score`): KL(expert ‖ policy) of pooled per-frame speed, acceleration,
turn rate, jerk and inverse TTC (100 bins, add-one prior), and emergent metrics per trajectory
(lane changes, off-road frames, collisions, hard brakes, distance in km), averaged.

    seeds = magail.eval_seeds(0, 20)             # what `magail eval --seed 0` uses
    report = magail.evaluate(my_policy, seeds)   # my_policy(obs batch) -> actions batch
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from . import _magail
from .env import N_INFO, VecDrivingEnv, _config_json, _check_seed, sim_config

_F32 = np.dtype("<f4")


def _episodes(frames: Any, what: str) -> tuple[bytes, list[int]]:
    """A list of (T_i, 17) FrameInfo arrays, or one (E, T, 17) array, as flat bytes + lengths."""
    if isinstance(frames, np.ndarray) and frames.ndim == 3:
        frames = list(frames)
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        raise ValueError(f"{what}: one (T, 17) array is one episode; pass a list of episodes")
    parts, lengths = [], []
    for k, f in enumerate(frames):
        a = np.asarray(f, dtype=_F32)
        if a.ndim != 2 or a.shape[1] != N_INFO:
            raise ValueError(
                f"{what}[{k}] must have shape (frames, {N_INFO}) (FrameInfo records, "
                f"INFO_NAMES order), got {a.shape}"
            )
        parts.append(np.ascontiguousarray(a).tobytes())
        lengths.append(a.shape[0])
    if not lengths:
        raise ValueError(f"{what}: no episodes")
    return b"".join(parts), lengths


def metrics(frames: Any, reference: Any) -> dict[str, Any]:
    """Scores episodes against a reference (normally `expert_frames` on the same seeds).

    Both are lists of (T, 17) `frame_info` arrays (one per episode, as `DrivingEnv` puts them
    in `info["frame_info"]`). Returns `{"episodes", "kl": {speed, accel, turn_rate, jerk,
    ittc}, "emergent": {lane_changes, offroad_frames, collisions, hard_brakes,
    distance_km}}`, the shape of `eval.json`'s reports; an undefined KL is NaN.
    """
    fb, fl = _episodes(frames, "frames")
    rb, rl = _episodes(reference, "reference")
    kl, emergent = _magail.score(fb, fl, rb, rl)
    return {"episodes": len(fl), "kl": dict(kl), "emergent": dict(emergent)}


def eval_seeds(seed: int = 0, n: int = 20) -> list[int]:
    """The held-out evaluation seeds of base `seed` (`magail eval --seed`, and a run's final
    evaluation with its config's seed); disjoint from every demo and training seed."""
    return _magail.eval_seeds(_check_seed(seed), int(n))


def expert_frames(
    seeds: Sequence[int],
    layout: str = "circuit",
    traffic_cars: int = 20,
    *,
    episode_frames: int = 500,
    config: dict[str, Any] | None = None,
) -> list[np.ndarray]:
    """The experts' reference episodes on `seeds`: the three styles (cautious, normal,
    aggressive) on every seed, seed-major, as (T, 17) FrameInfo arrays."""
    cfg = sim_config(layout, traffic_cars, episode_frames, config)
    flat, lengths = _magail.expert_frames(_config_json(cfg), [_check_seed(s) for s in seeds])
    rows = np.frombuffer(flat, _F32).reshape(-1, N_INFO)
    out, s = [], 0
    for n in lengths:
        out.append(rows[s : s + n])
        s += n
    return out


def rollout(
    policy: Callable[[np.ndarray], Any],
    seeds: Sequence[int],
    layout: str = "circuit",
    traffic_cars: int = 20,
    obs: str = "features",
    *,
    episode_frames: int = 500,
    config: dict[str, Any] | None = None,
    threads: int = 1,
) -> list[np.ndarray]:
    """Runs `policy` for one episode on each seed, all in lockstep, and returns each episode's
    (T, 17) frame records. `policy` maps a batch of observations (len(seeds), *obs_shape) to a
    batch of actions (len(seeds), 3); finite actions are clamped into range, as the learner's
    evaluation clamps its policies' actions."""
    seeds = [_check_seed(s) for s in seeds]
    if not seeds:
        raise ValueError("rollout needs at least one seed")
    env = VecDrivingEnv(
        len(seeds),
        layout,
        traffic_cars,
        obs,
        threads=threads,
        episode_frames=episode_frames,
        clip_actions=True,
        config=config,
    )
    obs, _ = env.reset(seed=seeds)
    records: list[list[np.ndarray]] = [[] for _ in seeds]
    alive = np.ones(len(seeds), bool)
    while alive.any():
        actions = np.asarray(policy(obs), dtype=np.float32)
        # Worlds whose episode is over have started the next one; their actions only have to
        # be valid.
        actions = np.where(alive[:, None], actions, np.float32(0.0))
        obs, _, term, trunc, infos = env.step(actions)
        for i in np.flatnonzero(alive):
            records[i].append(infos["frame_info"][i].copy())
        alive &= ~(term | trunc)
    return [np.stack(r) for r in records]


def evaluate(
    policy: Callable[[np.ndarray], Any],
    seeds: Sequence[int] | None = None,
    layout: str = "circuit",
    traffic_cars: int = 20,
    obs: str = "features",
    *,
    episode_frames: int = 500,
    config: dict[str, Any] | None = None,
    threads: int = 1,
) -> dict[str, Any]:
    """`magail eval` for a Python policy: rolls it out on `seeds` (default
    `eval_seeds(0, 20)`), records the experts on the same seeds and scores both. Returns
    `{"policy": metrics(...), "experts": metrics(experts, experts)}` — the experts' row is the
    "human" row the emergent metrics are read against."""
    seeds = eval_seeds(0, 20) if seeds is None else list(seeds)
    frames = rollout(
        policy,
        seeds,
        layout,
        traffic_cars,
        obs,
        episode_frames=episode_frames,
        config=config,
        threads=threads,
    )
    reference = expert_frames(
        seeds, layout, traffic_cars, episode_frames=episode_frames, config=config
    )
    return {"policy": metrics(frames, reference), "experts": metrics(reference, reference)}
