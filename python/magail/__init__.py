"""magail for Python: the Rust driving simulator as Gymnasium environments, the expert demos
as numpy arrays, the evaluation protocol of `magail eval`, and a client of the learner.

    import magail
    env = magail.DrivingEnv(layout="circuit", traffic_cars=20, obs="features")
    obs, info = env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step([0.0, 0.3, 0.0])

`LearnerClient` needs the `client` extra (grpcio, protobuf, safetensors).
"""

from ._magail import VERSION as __version__
from .demos import Demos, Episode, load_demos
from .env import (
    ACTION_NAMES,
    FEATURE_NAMES,
    INFO_NAMES,
    N_FEATURES,
    N_INFO,
    DrivingEnv,
    VecDrivingEnv,
    sim_config,
)
from .metrics import eval_seeds, evaluate, expert_frames, metrics, rollout


def __getattr__(name):
    # The client's dependencies (grpcio, protobuf, safetensors) are an optional extra.
    if name in ("LearnerClient", "LearnerError", "Snapshot"):
        from . import client

        return getattr(client, name)
    raise AttributeError(f"module 'magail' has no attribute {name!r}")


__all__ = [
    "ACTION_NAMES",
    "FEATURE_NAMES",
    "INFO_NAMES",
    "N_FEATURES",
    "N_INFO",
    "Demos",
    "DrivingEnv",
    "Episode",
    "LearnerClient",
    "LearnerError",
    "Snapshot",
    "VecDrivingEnv",
    "eval_seeds",
    "evaluate",
    "expert_frames",
    "load_demos",
    "metrics",
    "rollout",
    "sim_config",
]
