"""Against the `magail` binary: a tiny training run's evaluation replayed through DrivingEnv
frame for frame, and `magail.metrics` reproducing its eval.json exactly."""

import csv
import json
import math

import numpy as np
import pytest

import magail
from conftest import run


def read_eval_frames(path):
    """episodes: seed -> (actions (T, 3), info (T, 17)), float32 exactly as written."""
    eps = {}
    with open(path, newline="") as f:
        r = csv.reader(f)
        header = next(r)
        assert header[6:] == list(magail.INFO_NAMES)
        for row in r:
            seed = int(row[1])
            a, i = eps.setdefault(seed, ([], []))
            a.append([np.float32(x) for x in row[3:6]])
            i.append([np.float32(x) for x in row[6:]])
    return {s: (np.array(a, np.float32), np.array(i, np.float32)) for s, (a, i) in eps.items()}


def test_magail_eval_episodes_replay_bit_for_bit(tiny_run, tiny_config):
    # The run's final evaluation ran in Rust (actor rollout, mean actions, clamped); the same
    # seeds and actions through the Python env must give the same frames, bit for bit.
    eps = read_eval_frames(tiny_run / "eval-frames.csv")
    seeds = magail.eval_seeds(tiny_config["seed"], tiny_config["eval_episodes"])
    assert sorted(eps) == sorted(seeds)
    sim = tiny_config["sim"]
    for seed, (actions, info) in eps.items():
        env = magail.DrivingEnv(
            layout=sim["layout"],
            traffic_cars=sim["traffic_cars"],
            episode_frames=sim["episode_frames"],
            clip_actions=True,
            config=sim,
        )
        env.reset(seed=seed)
        for t, a in enumerate(actions):
            _, _, term, trunc, got = env.step(a)
            assert np.array_equal(got["frame_info"].view(np.uint32), info[t].view(np.uint32)), (
                f"seed {seed} frame {t}: {got['frame_info']} != {info[t]}"
            )
        assert term or trunc


def close_or_both_undefined(a, b):
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or math.isnan(b)
    return a == b


def test_metrics_reproduce_eval_json_exactly(tiny_run, tiny_config):
    summary = json.loads((tiny_run / "eval.json").read_text())
    eps = read_eval_frames(tiny_run / "eval-frames.csv")
    seeds = magail.eval_seeds(tiny_config["seed"], tiny_config["eval_episodes"])
    sim = tiny_config["sim"]
    reference = magail.expert_frames(
        seeds, sim["layout"], sim["traffic_cars"], episode_frames=sim["episode_frames"], config=sim
    )
    assert len(reference) == 3 * len(seeds)
    ours = magail.metrics([eps[s][1] for s in seeds], reference)
    experts = magail.metrics(reference, reference)
    for got, want in ((ours, summary["eval"]), (experts, summary["experts"])):
        assert got["episodes"] == want["episodes"]
        assert got["emergent"] == want["emergent"]
        for q, v in want["kl"].items():
            assert close_or_both_undefined(got["kl"][q], v), (q, got["kl"][q], v)


def test_evaluate_scores_a_python_policy_by_the_protocol():
    seeds = magail.eval_seeds(3, 2)

    def cruise(obs):
        # Hold the lane: steer against the heading error, moderate throttle.
        return np.stack([np.clip(2.0 * obs[:, 0], -1, 1), np.full(len(obs), 0.35), np.zeros(len(obs))], 1)

    r = magail.evaluate(cruise, seeds, traffic_cars=10, episode_frames=200)
    assert r["policy"]["episodes"] == 2 and r["experts"]["episodes"] == 6
    assert set(r["policy"]["kl"]) == {"speed", "accel", "turn_rate", "jerk", "ittc"}
    assert all(v >= 0 for v in r["policy"]["kl"].values())
    assert r["policy"]["emergent"]["distance_km"] > 0.1
    # The experts against themselves: only the add-one prior separates the histograms.
    assert all(v < 0.5 for v in r["experts"]["kl"].values())
    # The rollout it scored is the env's: same frames from DrivingEnv.
    frames = magail.rollout(cruise, seeds, traffic_cars=10, episode_frames=200)
    env = magail.DrivingEnv(traffic_cars=10, episode_frames=200, clip_actions=True)
    o, _ = env.reset(seed=seeds[1])
    for t in range(200):
        o, _, _, _, info = env.step(cruise(o[None])[0])
        assert np.array_equal(info["frame_info"], frames[1][t])


def test_metrics_bad_input():
    good = [np.zeros((10, magail.N_INFO), np.float32)]
    with pytest.raises(ValueError, match=r"frames\[0\] must have shape"):
        magail.metrics([np.zeros((10, 5))], good)
    with pytest.raises(ValueError, match="one episode"):
        magail.metrics(np.zeros((10, magail.N_INFO)), good)
    with pytest.raises(ValueError, match="reference: no episodes"):
        magail.metrics(good, [])
    with pytest.raises(ValueError, match="seed"):
        magail.eval_seeds(-1, 3)
    with pytest.raises(ValueError, match="unknown track layout"):
        magail.expert_frames([1], layout="nowhere")


def test_demos_load_and_replay(magail_bin, tmp_path):
    path = tmp_path / "demos.bin"
    run([magail_bin, "demos", "generate", "--per-style", "2", "--seed", "4", "--out", path])
    d = magail.load_demos(path)
    assert len(d) == 6 and d.styles == ["cautious"] * 2 + ["normal"] * 2 + ["aggressive"] * 2
    assert d.obs.shape == (3000, magail.N_FEATURES) and d.actions.shape == (3000, 3)
    assert d.info.shape == (3000, magail.N_INFO) and list(d.lengths) == [500] * 6
    assert d.meta["sim"]["layout"] == "circuit"
    assert np.isfinite(d.obs).all() and (d.actions[:, 1:] >= 0).all()
    # The recorded first observation is what the env shows after reset(seed) — an
    # independent path from the Rust recorder.
    env = magail.DrivingEnv(config=d.meta["sim"])
    for e in d.episodes():
        assert np.array_equal(env.reset(seed=e.seed)[0], e.obs[0])
    # Replayed observations: frames + 1 each, the recorded ones first.
    obs = d.observations()
    assert [len(o) for o in obs] == [501] * 6
    assert np.array_equal(obs[3][:500], d.episode(3).obs)
    cam = d.observations("camera")
    assert cam[0].shape == (501, 3, 32, 32) and 0 <= cam[0].min() and cam[0].max() <= 1

    # Damage is refused with the byte offset, never a crash.
    raw = bytearray(path.read_bytes())
    raw[5000] ^= 0xFF
    bad = tmp_path / "bad.bin"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="byte .*checksum mismatch"):
        magail.load_demos(bad)
    bad.write_bytes(bytes(raw[:100]))
    with pytest.raises(ValueError, match="byte"):
        magail.load_demos(bad)
    with pytest.raises(OSError, match="cannot read"):
        magail.load_demos(tmp_path / "missing.bin")


def test_demos_to_imitation_trajectories(tiny_run):
    pytest.importorskip("imitation", reason="imitation is optional (it needs torch)")
    d = magail.load_demos(tiny_run / "demos.bin")
    trajs = d.to_imitation()
    assert len(trajs) == len(d)
    t = trajs[0]
    assert t.obs.shape == (d.lengths[0] + 1, magail.N_FEATURES)
    assert t.acts.shape == (d.lengths[0], 3) and not t.terminal
