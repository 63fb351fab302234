"""Expert demonstrations (`magail demos generate`, or a run's `demos.bin`) as numpy arrays."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from . import _magail
from .env import N_FEATURES, N_INFO

_F32 = np.dtype("<f4")


@dataclass(frozen=True)
class Episode:
    """One expert episode: `obs[t]` is what the expert saw before its action `actions[t]`, and
    `info[t]` (FrameInfo, `INFO_NAMES` order) what the executed action led to."""

    style: str
    seed: int
    obs: np.ndarray
    actions: np.ndarray
    info: np.ndarray


@dataclass(frozen=True)
class Demos:
    """A demo file: frame-major arrays over all episodes, cut by `starts` / `lengths`.

    `obs` is (frames, 73) features, `actions` (frames, 3) the experts' commands (the clean
    command: the demos record what the expert meant, not its DART-perturbed execution),
    `info` (frames, 17) the frame records. `meta` holds the simulator config the demos were
    recorded in (`meta["sim"]`, the same dict `magail.DrivingEnv(config=...)` takes).
    """

    path: str
    meta: dict[str, Any]
    styles: list[str]
    seeds: list[int]
    lengths: np.ndarray
    obs: np.ndarray
    actions: np.ndarray
    info: np.ndarray
    starts: np.ndarray = field(init=False)

    def __post_init__(self):
        starts = np.zeros(len(self.lengths), np.int64)
        np.cumsum(self.lengths[:-1], out=starts[1:])
        object.__setattr__(self, "starts", starts)

    def __len__(self) -> int:
        return len(self.lengths)

    def episode(self, k: int) -> Episode:
        s, n = int(self.starts[k]), int(self.lengths[k])
        return Episode(
            self.styles[k],
            self.seeds[k],
            self.obs[s : s + n],
            self.actions[s : s + n],
            self.info[s : s + n],
        )

    def episodes(self) -> Iterator[Episode]:
        return (self.episode(k) for k in range(len(self)))

    def observations(self, obs: str = "features") -> list[np.ndarray]:
        """Every episode's observations including the one after its last action (`frames + 1`
        rows), which the file does not store: the Rust side replays each scripted expert
        (deterministic given style and seed) and checks every replayed features vector against
        the recorded one bit for bit. `obs="camera"` renders the camera raster on the way."""
        if obs not in ("features", "camera"):
            raise ValueError(f"unknown observation kind {obs!r}; known kinds: features, camera")
        camera = obs == "camera"
        flat = np.frombuffer(_magail.demo_observations(self.path, camera), _F32)
        if camera:
            cam = self.meta["sim"]["camera"]
            shape = (3, cam["height"], cam["width"])
        else:
            shape = (N_FEATURES,)
        flat = flat.reshape(-1, *shape)
        out, s = [], 0
        for n in self.lengths:
            out.append(flat[s : s + n + 1])
            s += n + 1
        return out

    def to_imitation(self, obs: str = "features") -> list[Any]:
        """The episodes as `imitation.data.types.Trajectory` (imitation is imported here, so
        it is needed only for this). `terminal` is true for an episode that ended before the
        frame limit (the car was lost), as `magail.DrivingEnv` terminates it."""
        from imitation.data.types import Trajectory  # noqa: PLC0415 (optional dependency)

        limit = self.meta["sim"]["episode_frames"]
        trajs = []
        for k, o in enumerate(self.observations(obs)):
            e = self.episode(k)
            trajs.append(
                Trajectory(
                    obs=o,
                    acts=e.actions.copy(),
                    infos=None,
                    terminal=bool(len(e.actions) < limit),
                )
            )
        return trajs


def load_demos(path: str | os.PathLike) -> Demos:
    """Reads a demo file (format version 1, `sim/src/demo.rs`); a truncated or corrupt file
    raises ValueError naming the byte offset, a missing one OSError."""
    path = os.fspath(path)
    d = _magail.load_demos(path)
    lengths = np.array(d["lengths"], np.int64)
    return Demos(
        path=path,
        meta=json.loads(d["meta"]),
        styles=list(d["styles"]),
        seeds=list(d["seeds"]),
        lengths=lengths,
        obs=np.frombuffer(d["obs"], _F32).reshape(-1, N_FEATURES),
        actions=np.frombuffer(d["actions"], _F32).reshape(-1, 3),
        info=np.frombuffer(d["info"], _F32).reshape(-1, N_INFO),
    )
