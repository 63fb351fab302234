"""Gymnasium environments over the Rust simulator (`magail-sim`).

`DrivingEnv` is one world; `VecDrivingEnv` steps N worlds in lockstep in Rust with the GIL
released. Observations are the simulator's own: the 73-value features vector
(`FEATURE_NAMES`, layout in `sim/src/obs.rs`) or the 3 x H x W camera raster in [0, 1].
Actions are `[steer in [-1, 1], accel in [0, 1], brake in [0, 1]]`; NaN is always an error,
and an out-of-range value is one too unless the env was made with `clip_actions=True` (then
finite values are clamped, as the learner does with a Gaussian policy's samples).

The simulator has no task reward (imitation learns one); the reward here is the progress
along the track in the frame, in metres. Episodes end when the simulator says so:
`terminated` when the car was lost off the road (more than 40 m outside the markers),
`truncated` at the frame limit (`episode_frames`, 500 by default).
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space

try:  # gymnasium >= 1.1 names the autoreset modes; 0.29 (what imitation 1.0 pins) does not
    from gymnasium.vector import AutoresetMode

    _SAME_STEP: Any = AutoresetMode.SAME_STEP
except ImportError:  # pragma: no cover - exercised only with gymnasium 0.29
    _SAME_STEP = "same-step"

from . import _magail

FEATURE_NAMES: tuple[str, ...] = tuple(_magail.FEATURE_NAMES)
INFO_NAMES: tuple[str, ...] = tuple(_magail.INFO_NAMES)
ACTION_NAMES: tuple[str, ...] = tuple(_magail.ACTION_NAMES)
N_FEATURES: int = _magail.N_FEATURES
N_INFO: int = _magail.N_INFO
OBS_KINDS = ("features", "camera")

_I = {n: i for i, n in enumerate(INFO_NAMES)}
_F32 = np.dtype("<f4")


def sim_config(
    layout: str = "circuit",
    traffic_cars: int = 20,
    episode_frames: int = 500,
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The simulator config (`magail_sim::SimConfig` as a dict): the defaults, the named
    arguments, then any other field from `config` (e.g. `{"lanes": 2, "camera": {"width":
    64}}`). The Rust side validates it; unknown or bad fields raise ValueError."""
    cfg = json.loads(_magail.default_config())
    cfg.update(layout=layout, traffic_cars=traffic_cars, episode_frames=episode_frames)
    extra = dict(config or {})
    if isinstance(extra.get("camera"), dict):
        cfg["camera"] = {**cfg["camera"], **extra.pop("camera")}
    cfg.update(extra)
    # Fewer cars than the default ramp share should mean "fewer cars", not an error.
    if "ramp_cars" not in extra and isinstance(traffic_cars, int) and traffic_cars >= 0:
        cfg["ramp_cars"] = min(cfg["ramp_cars"], traffic_cars)
    return cfg


def _config_json(cfg: dict[str, Any]) -> str:
    try:
        return json.dumps(cfg, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"invalid simulator config: {e}") from None


def _camera(obs: str) -> bool:
    if obs not in OBS_KINDS:
        raise ValueError(f"unknown observation kind {obs!r}; known kinds: features, camera")
    return obs == "camera"


def _feature_bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(N_FEATURES, -np.inf, np.float32)
    hi = np.full(N_FEATURES, np.inf, np.float32)
    for i, name in enumerate(FEATURE_NAMES):
        if name == "angle":
            lo[i], hi[i] = -math.pi, math.pi
        elif name.startswith("track_") and name != "track_pos":
            lo[i], hi[i] = -1.0, 200.0  # -1 when the car is outside the markers (as SCR)
        elif name in ("front_distance", "back_distance") or name.startswith("opponent_"):
            lo[i], hi[i] = 0.0, 200.0
        elif name == "damage":
            lo[i] = 0.0
        elif name.startswith("prev_steer"):
            lo[i], hi[i] = -1.0, 1.0
        elif name.startswith(("prev_accel", "prev_brake")):
            lo[i], hi[i] = 0.0, 1.0
    return lo, hi


def observation_space(obs: str, cfg: dict[str, Any]) -> spaces.Box:
    """The space of one observation of kind `obs` under simulator config `cfg`."""
    if _camera(obs):
        cam = cfg["camera"]
        return spaces.Box(0.0, 1.0, (3, cam["height"], cam["width"]), np.float32)
    lo, hi = _feature_bounds()
    return spaces.Box(lo, hi, dtype=np.float32)


def action_space() -> spaces.Box:
    return spaces.Box(
        np.array([-1.0, 0.0, 0.0], np.float32), np.array([1.0, 1.0, 1.0], np.float32)
    )


def _check_seed(seed: Any) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
    if not 0 <= int(seed) < 2**64:
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed}")
    return int(seed)


def _actions(actions: Any, shape: tuple[int, ...]) -> bytes:
    try:
        a = np.asarray(actions, dtype=_F32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action is not an array of numbers: {e}") from None
    if a.shape != shape:
        raise ValueError(
            f"action must have shape {shape} (steer, accel, brake), got shape {a.shape}"
        )
    return a.tobytes()


def info_dict(rec: np.ndarray) -> dict[str, Any]:
    """The per-frame events of one `FrameInfo` record (`INFO_NAMES` order)."""
    v = rec.tolist()  # one conversion instead of one numpy scalar per field
    return {
        "frame_info": rec,
        "collision": v[_I["collisions"]] > 0,
        "collisions": int(v[_I["collisions"]]),
        "offroad": v[_I["offroad"]] > 0.5,
        "lane": int(v[_I["lane"]]),
        "distance": v[_I["distance"]],
        "speed": v[_I["speed"]],
        "damage": v[_I["damage"]],
    }


class DrivingEnv(gym.Env):
    """One simulated world as a `gymnasium.Env`.

    `reset(seed=s)` starts the simulator's episode `s` exactly (so `s` can be a demo or an
    evaluation seed); `reset()` without a seed draws the next episode seed from the env's
    `np_random`, itself seeded by the first seeded reset (or by `seed=` given here).

    `info` holds the frame's events: `collision` / `collisions` (collisions that began in the
    frame), `offroad` (more than 1 m outside the nearest outer marker), `lane` (0 = rightmost,
    -1 = ramp side or beyond), `distance` (m along the track since the episode start),
    `speed`, `damage`, `frame_info` (the whole 17-value record, `INFO_NAMES` order, what
    `magail.metrics` scores), `frame` and `seed`.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        layout: str = "circuit",
        traffic_cars: int = 20,
        obs: str = "features",
        seed: int | None = None,
        *,
        episode_frames: int = 500,
        clip_actions: bool = False,
        config: dict[str, Any] | None = None,
    ):
        self.obs_kind = obs
        self.sim_config = sim_config(layout, traffic_cars, episode_frames, config)
        camera = _camera(obs)
        self._initial_seed = None if seed is None else _check_seed(seed)
        self._sim = _magail.Sim(_config_json(self.sim_config), camera, 0)
        self.observation_space = observation_space(obs, self.sim_config)
        self.action_space = action_space()
        self.clip_actions = bool(clip_actions)
        self._shape = self.observation_space.shape
        self._needs_reset = True

    def _obs(self, buf: bytearray) -> np.ndarray:
        return np.frombuffer(buf, _F32).reshape(self._shape)

    def _info(self, buf: bytearray) -> dict[str, Any]:
        info = info_dict(np.frombuffer(buf, _F32))
        info["frame"] = self._sim.frame
        info["seed"] = self._sim.seed
        info["layout"] = self._sim.layout
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None and self._initial_seed is not None:
            seed = self._initial_seed
        if seed is not None:
            seed = _check_seed(seed)
            super().reset(seed=seed)
            episode = seed
        else:
            super().reset()
            # Top bit clear, like the simulator's own training seeds.
            episode = int(self.np_random.integers(0, 2**63, dtype=np.uint64))
        self._initial_seed = None
        obs = self._obs(self._sim.reset(episode))
        self._needs_reset = False
        return obs, self._info(self._sim.info())

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step(), and again after an episode ends")
        obs, info, reward, terminated, truncated = self._sim.step(
            _actions(action, (3,)), self.clip_actions
        )
        if terminated or truncated:
            self._needs_reset = True
        return self._obs(obs), float(reward), terminated, truncated, self._info(info)


class VecDrivingEnv(VectorEnv):
    """`num_envs` worlds stepped in lockstep in Rust, without the GIL (`threads` > 1 spreads
    them over that many threads; results do not depend on it).

    `reset(seed=s)` starts world i on episode `s + i`. A world whose episode ends is reset in
    the same step (`metadata["autoreset_mode"]` is SAME_STEP): the returned observation is the
    new episode's first, the last one is in `infos["final_obs"]` (masked by
    `infos["_final_obs"]`). `infos["frame_info"]` (num_envs x 17) and the event arrays
    (`collision`, `collisions`, `offroad`, `lane`, `distance`, `speed`, `damage`) always
    describe the frame just simulated, and `infos["seed"]` the episode it belongs to; the next
    episode seeds of a world follow from `s` deterministically.

    Frames/s per thread are best with about 8 worlds per thread: a world is ~16 KB of state,
    and with many more the simulator's working set leaves the cache (BENCHMARKS.md).
    """

    metadata = {"autoreset_mode": _SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        layout: str = "circuit",
        traffic_cars: int = 20,
        obs: str = "features",
        seed: int | None = None,
        *,
        threads: int = 1,
        episode_frames: int = 500,
        clip_actions: bool = False,
        config: dict[str, Any] | None = None,
    ):
        for name, v in (("num_envs", num_envs), ("threads", threads)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        self.obs_kind = obs
        self.sim_config = sim_config(layout, traffic_cars, episode_frames, config)
        camera = _camera(obs)
        self._initial_seed = None if seed is None else _check_seed(seed)
        self._sim = _magail.VecSim(_config_json(self.sim_config), camera, int(num_envs), int(threads))
        self.num_envs = int(num_envs)
        self.single_observation_space = observation_space(obs, self.sim_config)
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.clip_actions = bool(clip_actions)
        self._shape = (self.num_envs, *self.single_observation_space.shape)
        self._single_shape = self.single_observation_space.shape
        self._needs_reset = True
        # Seeded by reset; the seeds of unseeded resets come from it.
        self._rng: np.random.Generator | None = None
        self.render_mode = None
        self.closed = False
        self.viewer = None  # gymnasium 0.29's close() looks for it

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ):
        """`seed=s` starts world i on episode `s + i`; a list gives every world its own."""
        if seed is None and self._initial_seed is not None:
            seed = self._initial_seed
        self._initial_seed = None
        if seed is None:
            if self._rng is None:
                self._rng, _ = seeding.np_random()
            seed = int(self._rng.integers(0, 2**63, dtype=np.uint64))
        if isinstance(seed, (list, tuple, np.ndarray)):
            seeds = [_check_seed(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} worlds")
            self._rng, _ = seeding.np_random(seeds[0])
        else:
            base = _check_seed(seed)
            self._rng, _ = seeding.np_random(base)
            seeds = [(base + i) % 2**64 for i in range(self.num_envs)]
        obs = np.frombuffer(self._sim.reset(seeds), _F32).reshape(self._shape)
        self._needs_reset = False
        return obs, {"seed": np.array(self._sim.seeds(), np.uint64)}

    def step(self, actions):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        obs, info, rewards, terminated, truncated, seeds, finals = self._sim.step(
            _actions(actions, (self.num_envs, 3)), self.clip_actions
        )
        rec = np.frombuffer(info, _F32).reshape(self.num_envs, N_INFO)
        terminated = np.array(terminated, np.bool_)
        truncated = np.array(truncated, np.bool_)
        infos: dict[str, Any] = {
            "frame_info": rec,
            "collision": rec[:, _I["collisions"]] > 0,
            "collisions": rec[:, _I["collisions"]].astype(np.int64),
            "offroad": rec[:, _I["offroad"]] > 0.5,
            "lane": rec[:, _I["lane"]].astype(np.int64),
            "distance": rec[:, _I["distance"]],
            "speed": rec[:, _I["speed"]],
            "damage": rec[:, _I["damage"]],
            "seed": np.array(seeds, np.uint64),
        }
        done = terminated | truncated
        if done.any():
            last = np.frombuffer(finals, _F32).reshape(-1, *self._single_shape)
            final = np.empty(self.num_envs, dtype=object)
            for row, i in zip(last, np.flatnonzero(done)):
                final[i] = row
            infos["final_obs"] = final
            infos["_final_obs"] = done
        return (
            np.frombuffer(obs, _F32).reshape(self._shape),
            np.frombuffer(rewards, np.dtype("<f8")),
            terminated,
            truncated,
            infos,
        )
