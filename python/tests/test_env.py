"""DrivingEnv and VecDrivingEnv: Gymnasium's checker, determinism against an independent Rust
rollout, episode ends, and bad input raising Python exceptions."""

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import magail
from magail import _magail


def random_actions(n, seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform([-0.03, 0.1, 0.0], [0.03, 0.6, 0.1], size=(n, 3)).astype(np.float32)
    return a


@pytest.mark.parametrize("obs", ["features", "camera"])
def test_check_env_passes(obs):
    env = magail.DrivingEnv(obs=obs, traffic_cars=10)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # The only remarks allowed: features without a physical bound (track position, speeds,
    # wheel spin, damage) have infinite bounds in the space, which the checker mentions.
    unbounded = "Box observation space m"
    other = [str(w.message) for w in caught if unbounded not in str(w.message)]
    assert not other, other
    if obs == "camera":
        assert not caught, [str(w.message) for w in caught]
    assert env.observation_space.dtype == np.float32
    if obs == "camera":
        assert env.observation_space.shape == (3, 32, 32)
    else:
        assert env.observation_space.shape == (magail.N_FEATURES,)


@pytest.mark.filterwarnings("ignore:.*Box observation space m")
def test_check_env_passes_through_gym_make():
    gym.register("magail/Driving-v0", entry_point="magail:DrivingEnv")
    env = gym.make("magail/Driving-v0", traffic_cars=5)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("obs", ["features", "camera"])
def test_same_seed_same_actions_match_an_independent_rust_rollout(obs):
    # `reference_rollout` steps `magail_sim::Env` in a plain loop of its own; the env goes
    # through the Sim class, Python's buffers and the Gymnasium wrapper.
    env = magail.DrivingEnv(obs=obs, episode_frames=200)
    actions = random_actions(120, seed=11)
    cfg = json.dumps(env.sim_config)
    ref_obs, ref_info = _magail.reference_rollout(cfg, obs == "camera", 77, actions.tobytes())
    ref_obs = np.frombuffer(ref_obs, np.float32).reshape(121, *env.observation_space.shape)
    ref_info = np.frombuffer(ref_info, np.float32).reshape(120, magail.N_INFO)

    o, info = env.reset(seed=77)
    got_obs, got_info = [o], []
    for a in actions:
        o, _, term, trunc, info = env.step(a)
        got_obs.append(o)
        got_info.append(info["frame_info"])
        assert not (term or trunc)
    # Bit for bit, not approximately.
    assert np.array_equal(np.stack(got_obs).view(np.uint32), ref_obs.view(np.uint32))
    assert np.array_equal(np.stack(got_info).view(np.uint32), ref_info.view(np.uint32))
    # And again from a fresh env: same seed, same episode.
    env2 = magail.DrivingEnv(obs=obs, episode_frames=200)
    assert np.array_equal(env2.reset(seed=77)[0], ref_obs[0])
    assert not np.array_equal(env2.reset(seed=78)[0], ref_obs[0])


def test_features_stay_inside_the_observation_space_and_info_carries_the_events():
    env = magail.DrivingEnv(traffic_cars=30, episode_frames=300)
    obs, info = env.reset(seed=5)
    assert info["frame"] == 0 and info["seed"] == 5
    env.action_space.seed(0)
    total = 0.0
    for t in range(300):
        a = env.action_space.sample() if t % 50 < 25 else np.array([0.0, 1.0, 0.0], np.float32)
        obs, r, term, trunc, info = env.step(a)
        assert env.observation_space.contains(obs), f"frame {t}: {obs}"
        assert isinstance(info["collision"], bool) and isinstance(info["offroad"], bool)
        assert isinstance(info["lane"], int)
        assert info["frame_info"].shape == (magail.N_INFO,)
        total += r
        if term or trunc:
            break
    assert info["distance"] == pytest.approx(total, rel=1e-4, abs=1e-2)
    assert info["frame"] == t + 1


def test_truncated_at_the_frame_limit_terminated_when_lost():
    env = magail.DrivingEnv(episode_frames=30)
    env.reset(seed=1)
    for t in range(30):
        _, _, term, trunc, _ = env.step([0.0, 0.4, 0.0])
        assert term is False and trunc == (t == 29)
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0, 0.0])

    # Full lock at full throttle leaves the road; more than 40 m outside ends the episode.
    env = magail.DrivingEnv(episode_frames=500)
    env.reset(seed=2)
    for t in range(500):
        _, _, term, trunc, info = env.step([1.0, 1.0, 0.0])
        if term or trunc:
            break
    assert term and not trunc, f"frame {t}"
    assert t + 1 < 500 and info["offroad"]


def test_unseeded_resets_follow_the_first_seed():
    a, b = magail.DrivingEnv(seed=9), magail.DrivingEnv()
    first = [a.reset()[1]["seed"] for _ in range(3)]
    b.reset(seed=9)
    assert [9, *[b.reset()[1]["seed"] for _ in range(2)]] == first
    assert len(set(first)) == 3 and all(s < 2**63 for s in first[1:])


def test_vectorised_worlds_equal_single_worlds_whatever_the_threads():
    n, frames = 5, 60
    actions = np.stack([random_actions(frames, seed=k) for k in range(n)], axis=1)
    runs = []
    for threads in (1, 2):
        venv = magail.VecDrivingEnv(n, threads=threads, episode_frames=frames)
        obs, info = venv.reset(seed=100)
        assert list(info["seed"]) == [100 + i for i in range(n)]
        seq = [obs]
        for t in range(frames):
            obs, rew, term, trunc, infos = venv.step(actions[t])
            seq.append(infos["frame_info"].copy())
        runs.append((seq, term, trunc, infos))
    for x, y in zip(runs[0][0], runs[1][0]):
        assert np.array_equal(x, y)
    seq, term, trunc, infos = runs[0]
    assert trunc.all() and not term.any()
    # Every world was reset at once (same-step autoreset) and kept its last observation.
    assert infos["_final_obs"].all()

    for i in range(n):
        env = magail.DrivingEnv(episode_frames=frames)
        o, _ = env.reset(seed=100 + i)
        assert np.array_equal(o, seq[0][i])
        for t in range(frames):
            o, _, _, _, info = env.step(actions[t, i])
            assert np.array_equal(info["frame_info"], seq[t + 1][i]), f"world {i} frame {t}"
        assert np.array_equal(o, infos["final_obs"][i])


def test_vectorised_autoreset_seeds_are_deterministic():
    def seeds():
        v = magail.VecDrivingEnv(3, episode_frames=5)
        v.reset(seed=[7, 8, 2**63 + 1])
        out = []
        for _ in range(12):
            _, _, _, trunc, infos = v.step(np.tile([0.0, 0.3, 0.0], (3, 1)))
            out.append(list(infos["seed"]))
        return out

    a = seeds()
    assert a == seeds()
    assert a[0] == [7, 8, 2**63 + 1] and a[4] == a[0]
    assert all(s < 2**63 for s in a[5]) and len(set(a[5]) | set(a[10])) == 6


def test_camera_vector_env_shapes():
    v = magail.VecDrivingEnv(2, obs="camera", threads=2)
    obs, _ = v.reset(seed=0)
    assert obs.shape == (2, 3, 32, 32) and v.observation_space.contains(obs)
    obs, rew, term, trunc, infos = v.step(np.zeros((2, 3), np.float32))
    assert obs.shape == (2, 3, 32, 32) and rew.shape == (2,) and rew.dtype == np.float64


@pytest.mark.parametrize(
    "action, match",
    [
        ([np.nan, 0.0, 0.0], "steer is NaN"),
        ([0.0, np.inf, 0.0], "accel is inf"),
        ([0.0, 1.5, 0.0], "accel is 1.5, outside its range"),
        ([0.0, 0.0], r"shape \(3,\)"),
        ([[0.0, 0.0, 0.0]], r"shape \(3,\)"),
        ("fast", "not an array of numbers"),
        (None, r"shape \(3,\)"),
    ],
)
def test_bad_actions_raise_value_error(action, match):
    env = magail.DrivingEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    # The env is untouched and usable.
    _, _, _, _, info = env.step([0.0, 0.2, 0.0])
    assert info["frame"] == 1


def test_clip_actions_clamps_finite_values_only():
    env = magail.DrivingEnv(clip_actions=True)
    env.reset(seed=0)
    env.step([3.0, -1.0, 0.5])
    with pytest.raises(ValueError, match="NaN"):
        env.step([0.0, np.nan, 0.0])


def test_bad_vector_actions_leave_every_world_unmoved():
    v = magail.VecDrivingEnv(4)
    v.reset(seed=0)
    a = np.zeros((4, 3), np.float32)
    a[2, 0] = np.nan
    with pytest.raises(ValueError, match="world 2: .*steer is NaN"):
        v.step(a)
    with pytest.raises(ValueError, match=r"shape \(4, 3\)"):
        v.step(np.zeros((3, 3)))
    _, _, _, _, infos = v.step(np.zeros((4, 3), np.float32))
    assert list(infos["frame_info"][:, magail.INFO_NAMES.index("distance")] > 0) == [True] * 4


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(layout="nowhere"), 'unknown track layout "nowhere"; known layouts'),
        (dict(layout="generated:x"), "unknown track layout"),
        (dict(obs="lidar"), "unknown observation kind 'lidar'"),
        (dict(traffic_cars=500), "traffic_cars must be at most 200"),
        (dict(traffic_cars=-1), "invalid simulator config"),
        (dict(traffic_cars=2.5), "invalid simulator config"),
        (dict(episode_frames=0), "episode_frames must be within"),
        (dict(config={"lanes": 9}), "lanes must be within"),
        (dict(config={"wheels": 4}), "unknown field `wheels`"),
        (dict(config={"speed_limit": float("nan")}), "invalid simulator config"),
        (dict(seed=-1), "seed must be an integer"),
    ],
)
def test_bad_construction_raises_value_error(kwargs, match):
    for cls in (magail.DrivingEnv, lambda **k: magail.VecDrivingEnv(2, **k)):
        with pytest.raises(ValueError, match=match):
            cls(**kwargs)


def test_call_order_and_seed_errors():
    env = magail.DrivingEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0, 0.0])
    for bad in (-5, 2**64, 1.5, "7"):
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=bad)
    with pytest.raises(ValueError, match="num_envs"):
        magail.VecDrivingEnv(0)
    with pytest.raises(ValueError, match="threads"):
        magail.VecDrivingEnv(2, threads=0)
    with pytest.raises(ValueError, match="3 seeds for 2 worlds"):
        magail.VecDrivingEnv(2).reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="float32"):
        _magail.Sim(_magail.default_config(), False, 0).step(b"\x00" * 5, False)


def test_a_layout_mix_drives_the_layout_each_seed_picks():
    mix = {"layouts": ["oval", "generated:3"]}
    env = magail.DrivingEnv(config=mix)
    seen = {}
    for seed in range(24):
        _, info = env.reset(seed=seed)
        seen.setdefault(info["layout"], []).append(seed)
        _, _, _, _, info = env.step([0.0, 0.2, 0.0])
        assert info["layout"] in ("circuit", "oval", "generated:3")
    assert set(seen) == {"circuit", "oval", "generated:3"}, seen
    # Same seed, same layout; a world without a mix always drives its layout.
    seed = seen["oval"][0]
    assert env.reset(seed=seed)[1]["layout"] == "oval"
    assert magail.DrivingEnv().reset(seed=seed)[1]["layout"] == "circuit"
    with pytest.raises(ValueError, match="layouts: unknown track layout"):
        magail.DrivingEnv(config={"layouts": ["atlantis"]})
