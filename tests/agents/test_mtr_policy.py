"""MTRPolicy: valid actions on a real env step, save/load, resume, determinism and input checks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from mtr_tiny import TINY

from agents.mtr.data import collate, collect_frames
from agents.mtr.policy import MTRPolicy, NonFiniteLossError, learning_rate, state_checksum
from v4c_env.forecasters import StaticModePostprocess
from v4c_env.taxonomy import ALWAYS_STATIC_MASK


@pytest.fixture(scope="module")
def trained(frames):
    policy = MTRPolicy(TINY, seed=0)
    policy.learn(frames, epochs=1, batch_size=3, log=None)
    return policy


def test_predict_passes_the_env_checks_on_a_real_step(trained, env_kwargs):
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    steps = 0
    done = False
    while not done:
        action = trained.predict(obs)
        assert env.action_space.contains(action)
        live = obs["track_valid"].astype(bool)
        assert (action["scores"][live] > 0).all()
        np.testing.assert_allclose(action["scores"][live].sum(1), 1.0, rtol=1e-5)  # renormalised over the K modes
        assert np.all(action["trajectories"][~live] == 0)
        obs, reward, done, _, info = env.step(action)  # the env's action check raises on a bad action
        assert 0.0 <= reward <= 1.0
        steps += 1
    assert steps >= 2 and np.isfinite(info["episode_metrics"]["mAP_F"])


def test_static_mode_rule_is_the_wrapper_s_not_predict_s(trained, env_kwargs):
    """predict gives the decoder's modes alone; StaticModePostprocess adds the stationary mode at score 1
    and predicts always-static classes as standing still."""
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(trained.predict(obs))
    raw = trained.predict(obs)
    live = obs["track_valid"].astype(bool)
    assert (raw["scores"][live] < 1.0).all()  # no mode was forced to score 1
    wrapped = StaticModePostprocess(trained).predict(obs)
    assert ((wrapped["scores"][live] == 1.0).sum(1) >= 1).all()
    static = live & ALWAYS_STATIC_MASK[obs["track_class"]]
    assert static.any()
    now = obs["tracks"][static, -1, :2]
    expected = np.broadcast_to(now[:, None, None], (len(now), 5, 6, 2))
    np.testing.assert_allclose(wrapped["trajectories"][static], expected, atol=1e-4)


def test_predict_rejects_bad_observations(trained, env_kwargs):
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="dict observation"):
        trained.predict(np.zeros(3))
    with pytest.raises(ValueError, match="missing keys"):
        trained.predict({k: v for k, v in obs.items() if k != "tracks"})
    bad = dict(obs, tracks=obs["tracks"].copy())
    bad["tracks"][0, -1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        trained.predict(bad)
    with pytest.raises(ValueError, match="shapes disagree"):
        trained.predict(dict(obs, tracks_mask=obs["tracks_mask"][:, :-1]))


def test_predict_without_map_and_without_tracks(trained, tiny_scene):
    env = gym.make("V4CForecast-v0", scenes=(tiny_scene,), include_map=False, max_tracks=32)
    obs, _ = env.reset(seed=0)
    env.step(trained.predict(obs))
    empty = {k: np.zeros_like(v) for k, v in obs.items()}
    action = trained.predict(empty)
    assert action["trajectories"].shape == (32, 5, 6, 2) and not action["scores"].any()


def test_save_load_round_trip(trained, tmp_path, env_kwargs):
    path = tmp_path / "mtr.pt"
    trained.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["mtr.pt"]  # the temp file was renamed away
    loaded = MTRPolicy.load(path)
    assert loaded.config == trained.config and loaded.progress == trained.progress
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(trained.predict(obs))
    a, b = trained.predict(obs), loaded.predict(obs)
    np.testing.assert_array_equal(a["trajectories"], b["trajectories"])
    np.testing.assert_array_equal(a["scores"], b["scores"])
    trained.save(path)  # overwriting an existing checkpoint works too
    assert MTRPolicy.load(path).progress == trained.progress


def test_load_rejects_foreign_files(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable torch file") as error:
        MTRPolicy.load(junk)
    assert "weights_only" not in str(error.value)  # the file's problem, not torch's advice
    torch.save({"version": 99}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="version 99"):
        MTRPolicy.load(tmp_path / "old.pt")
    with pytest.raises(FileNotFoundError):
        MTRPolicy.load(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="is a directory"):
        MTRPolicy.load(tmp_path)

    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    torch.save({"version": 2, "x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="objects other than tensors"):
        MTRPolicy.load(tmp_path / "evil.pt")


def test_load_rejects_corrupt_truncated_and_edited_checkpoints(trained, tmp_path):
    path = tmp_path / "good.pt"
    trained.save(path)
    data = bytearray(path.read_bytes())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ValueError, match="truncated.pt is not an MTRPolicy checkpoint"):
        MTRPolicy.load(truncated)
    flipped = bytearray(data)
    middle = len(flipped) // 2
    flipped[middle : middle + 64] = bytes(b ^ 0xFF for b in flipped[middle : middle + 64])
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="flipped.pt"):
        MTRPolicy.load(tmp_path / "flipped.pt")
    state = torch.load(path, weights_only=True)
    name = next(iter(state["content"]["model"]))
    state["content"]["model"][name] = state["content"]["model"][name] + 1e-3  # edited, checksum kept
    torch.save(state, tmp_path / "edited.pt")
    with pytest.raises(ValueError, match="checksum mismatch"):
        MTRPolicy.load(tmp_path / "edited.pt")


def test_non_finite_weights_are_named_on_load_and_refused_on_save(trained, tmp_path):
    path = tmp_path / "good.pt"
    trained.save(path)
    state = torch.load(path, weights_only=True)
    name = sorted(state["content"]["model"])[3]
    state["content"]["model"][name] = state["content"]["model"][name].clone()
    state["content"]["model"][name].view(-1)[0] = float("nan")
    state["checksum"] = state_checksum(state["content"])  # a consistent file that holds a NaN
    torch.save(state, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match=f"tensor 'model.{name}' holds NaN"):
        MTRPolicy.load(tmp_path / "nan.pt")
    broken = MTRPolicy(TINY)
    with torch.no_grad():
        next(broken.model.parameters()).fill_(float("inf"))
    with pytest.raises(ValueError, match="refusing to save"):
        broken.save(tmp_path / "inf.pt")
    assert not (tmp_path / "inf.pt").exists()


def test_first_non_finite_loss_stops_training(frames):
    policy = MTRPolicy(TINY, seed=0, lr=1e6, grad_clip=1e9)  # an absurd step size diverges at once
    with pytest.raises(NonFiniteLossError, match="non-finite loss at pretrain epoch"):
        policy.learn(frames, epochs=50, batch_size=1, log=None)
    assert policy.progress["pretrain"] < 50


def test_learning_rate_warms_up_then_decays():
    lrs = [learning_rate(step, 100, 1.0) for step in range(100)]
    assert lrs[0] < lrs[4] == pytest.approx(1.0)  # 5 % warm-up
    assert all(a >= b for a, b in zip(lrs[4:], lrs[5:]))  # then non-increasing
    assert lrs[-1] < 0.05


def test_max_agents_samples_moving_and_static_agents(frames):
    policy = MTRPolicy(TINY, seed=0)
    batch = collate(frames[:3])
    full = policy._decode_mask(batch, None, None)
    assert full.sum() > 6
    rng = np.random.default_rng(0)
    some = policy._decode_mask(batch, 6, rng)
    assert some.sum() == 6 and not (some & ~full).any()


@pytest.mark.parametrize("threads", [1, 2])  # 2: train_mtr's default
def test_resume_continues_training_to_the_same_weights(frames, tmp_path, threads):
    torch.set_num_threads(threads)  # the autouse fixture restores the count
    straight = MTRPolicy(TINY, seed=3)
    straight.learn(frames, epochs=2, batch_size=2, log=None)
    assert not torch.are_deterministic_algorithms_enabled()  # learn gives the caller's setting back
    interrupted = MTRPolicy(TINY, seed=3)

    class Killed(Exception):
        pass

    def save_then_die(policy, phase, epoch, metrics):  # the run is killed after its first checkpoint
        policy.save(tmp_path / "ckpt.pt")
        raise Killed

    with pytest.raises(Killed):  # the same run (2 epochs: the same learning-rate schedule), stopped
        interrupted.learn(frames, epochs=2, batch_size=2, log=None, callback=save_then_die)
    resumed = MTRPolicy.load(tmp_path / "ckpt.pt")
    history = resumed.learn(frames, epochs=2, batch_size=2, log=None)
    assert len(history) == 1 and resumed.progress["pretrain"] == 2  # only the missing epoch ran
    for (name, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


def test_finetune_phase_uses_its_own_progress_and_refits_its_intentions(frames):
    policy = MTRPolicy(TINY, seed=0)
    policy.learn(frames[:4], epochs=1, batch_size=3, log=None)
    assert policy.intentions_phase == "pretrain"
    pretrain_points = policy.model.intentions.clone()
    before = [p.detach().clone() for p in policy.model.parameters()]
    # Finetuning frames whose futures end 2 m further along x: other endpoints, other points.
    shifted = [type(f)(f.obs, {**f.targets, "future": f.targets["future"] + np.float32([2.0, 0.0])}) for f in frames]
    policy.learn(shifted, epochs=1, phase="finetune", batch_size=3, log=None)
    assert policy.progress == {"pretrain": 1, "finetune": 1} and policy.intentions_phase == "finetune"
    assert not torch.equal(policy.model.intentions, pretrain_points)  # refitted on the finetuning frames
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.model.parameters()))


def test_same_seed_same_data_same_weights(env_kwargs):
    a = collect_frames(1, "one_to_one_t0", seed=5, **env_kwargs)
    b = collect_frames(1, "one_to_one_t0", seed=5, **env_kwargs)
    assert len(a) == len(b)
    for fa, fb in zip(a, b):
        for key in fa.obs:
            np.testing.assert_array_equal(fa.obs[key], fb.obs[key])
        for key in fa.targets:
            np.testing.assert_array_equal(fa.targets[key], fb.targets[key])
    pa, pb = MTRPolicy(TINY, seed=1), MTRPolicy(TINY, seed=1)
    pa.learn(a[:3], epochs=1, log=None)
    pb.learn(b[:3], epochs=1, log=None)
    for x, y in zip(pa.model.state_dict().values(), pb.model.state_dict().values()):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"config": {"bogus": 1}}, "unknown MTRConfig keys"),
        ({"seed": -1}, "seed"),
        ({"lr": 0.0}, "lr"),
        ({"config": 3}, "config must be"),
    ],
)
def test_bad_policy_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MTRPolicy(**kwargs)


def test_bad_learn_arguments(frames):
    policy = MTRPolicy(TINY)
    with pytest.raises(ValueError, match="phase"):
        policy.learn(frames, epochs=1, phase="warmup")
    with pytest.raises(ValueError, match="non-empty list of Frame"):
        policy.learn([], epochs=1)
    with pytest.raises(ValueError, match="batch_size"):
        policy.learn(frames, epochs=1, batch_size=0)
    with pytest.raises(ValueError, match="unknown matching strategy"):
        collect_frames(1, "nearest", seed=0)


def test_dense_10hz_policy_trains_and_acts(frames, env_kwargs):
    policy = MTRPolicy({**TINY, "dense_10hz": True}, seed=0)
    before = [p.detach().clone() for p in policy.model.parameters()]
    history = policy.learn(frames[:3], epochs=2, batch_size=3, log=None)
    assert all(np.isfinite(h["total"]) for h in history)
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.model.parameters()))
    batch = collate(frames[:1])
    out = policy.model(batch, batch["matched"] & batch["track_valid"])
    assert out["layers"][-1]["mean"].shape[2] == 30 and out["dense"].shape[1] == 30  # 10 Hz outputs
    target, mask = policy._targets(batch, out)
    assert target.shape[1] == 30 and mask.shape[1] == 30  # trained on the 10 Hz futures
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    action = policy.predict(obs)
    assert env.action_space.contains(action) and action["trajectories"].shape[2] == 6
    live = obs["track_valid"].astype(bool)
    assert (action["scores"][live] > 0).any(axis=1).all()
    _, reward, *_ = env.step(action)
    assert 0.0 <= reward <= 1.0


def test_seeded_weights_leave_the_global_generator_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    a = MTRPolicy(TINY, seed=7)
    torch.testing.assert_close(torch.rand(3), expected)  # the caller's stream is untouched
    b = MTRPolicy(TINY, seed=7)
    for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values()):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def _patch_last_layer(monkeypatch, policy, edit):
    """Make policy.model's forward pass call edit(out) on its output (for crafted decoder outputs)."""
    forward = policy.model.forward

    def patched(*args, **kwargs):
        out = forward(*args, **kwargs)
        edit(out)
        return out

    monkeypatch.setattr(policy.model, "forward", patched)


def test_predict_applies_endpoint_nms(trained, env_kwargs, monkeypatch):
    q = trained.config.num_intentions
    assert q == 8
    # Best first: a cluster of three endpoints, one of two, then three lone ones; without NMS the top 5
    # would hold near-duplicates.
    ends_x = torch.tensor([0.0, 0.5, 0.8, 5.0, 5.3, 10.0, 15.0, 20.0], dtype=torch.float64)

    def edit(out):
        last = out["layers"][-1]
        n, _, t, _ = last["mean"].shape
        line = torch.linspace(1 / t, 1, t, dtype=last["mean"].dtype)
        mean = torch.zeros_like(last["mean"])
        mean[..., 0] = ends_x.to(mean.dtype)[None, :, None] * line
        last["mean"] = mean
        last["logits"] = -torch.arange(q, dtype=last["logits"].dtype).expand(n, q).clone()
        out["query_mask"] = torch.ones(n, q, dtype=torch.bool)

    _patch_last_layer(monkeypatch, trained, edit)
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    action = trained.predict(obs)
    moving = np.flatnonzero(obs["track_valid"].astype(bool) & ~ALWAYS_STATIC_MASK[obs["track_class"]])
    assert len(moving) > 5
    for row in moving:
        ends = action["trajectories"][row, :, -1].astype(np.float64)
        gaps = np.linalg.norm(ends[:, None] - ends[None], axis=-1)[np.triu_indices(len(ends), 1)]
        assert gaps.min() >= trained.config.nms_threshold_m - 1e-4, (row, ends)


def _agent_frame(xy, origin, heading):
    """Hand-written (no agents.mtr.data): R(-heading) (xy - origin), xy (n, T, 2)."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    d = xy - origin[:, None, :]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


@pytest.mark.parametrize("dense", [False, True])
def test_action_is_the_true_future_in_the_ego_frame(env_kwargs, monkeypatch, dense):
    """A decoder that outputs the true future (agent frame) must give back the ego-frame target."""
    policy = MTRPolicy({**TINY, "dense_10hz": dense}, seed=0)
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, info = env.reset(seed=0)  # the one step whose full 3 s future lies in the 31-sweep scene
    targets = info["targets"]["many_to_one_past"]
    key = "future_10hz" if dense else "future"
    truth = targets[key].astype(np.float64)

    def edit(out):
        slots = out["index"][:, 1].numpy()
        origin, heading = out["origin"].double().numpy(), out["heading"].double().numpy()
        assert np.abs(heading).max() > 0.5  # rotated agents: a wrong rotation cannot pass unseen
        agent = _agent_frame(truth[slots], origin, heading)  # (n, T, 2)
        last = out["layers"][-1]
        n, q = last["logits"].shape
        last["mean"] = torch.from_numpy(agent)[:, None].expand(n, q, *agent.shape[1:]).clone()
        last["logits"] = -torch.arange(q, dtype=torch.float32).expand(n, q).clone()
        out["query_mask"] = torch.ones(n, q, dtype=torch.bool)

    _patch_last_layer(monkeypatch, policy, edit)
    action = policy.predict(obs)
    rows = np.flatnonzero(
        targets["matched"]
        & targets["future_mask"].all(1)
        & obs["track_valid"].astype(bool)
        & ~ALWAYS_STATIC_MASK[obs["track_class"]]
    )
    assert len(rows) > 3
    expected = targets["future"][rows].astype(np.float64)  # 2 Hz, ego frame
    k = policy.config.num_modes
    for row, want in zip(rows, expected):
        np.testing.assert_allclose(action["trajectories"][row], np.broadcast_to(want, (k, 6, 2)), atol=1e-5, rtol=0)


def test_training_targets_are_in_the_agent_frame():
    """`_targets` turns ego-frame futures into the decoded agent's frame (origin at it, x along its heading)."""
    for dense, key, steps in ((False, "future", 6), (True, "future_10hz", 30)):
        policy = MTRPolicy({**TINY, "dense_10hz": dense})
        k = torch.arange(1, steps + 1, dtype=torch.float32)
        # Slot 1 of frame 0: at (10, 5), heading +y (pi/2), moving 1 m per step along its heading, i.e. +y.
        future = torch.zeros(1, 2, steps, 2)
        future[0, 1, :, 0] = 10.0
        future[0, 1, :, 1] = 5.0 + k
        batch = {key: future, key + "_mask": torch.ones(1, 2, steps, dtype=torch.bool)}
        out = {
            "index": torch.tensor([[0, 1]]),
            "origin": torch.tensor([[10.0, 5.0]]),
            "heading": torch.tensor([np.pi / 2]),
        }
        target, mask = policy._targets(batch, out)
        assert target.shape == (1, steps, 2) and mask.all()
        torch.testing.assert_close(target[0, :, 0], k, atol=1e-5, rtol=0)  # straight ahead
        torch.testing.assert_close(target[0, :, 1], torch.zeros(steps), atol=1e-5, rtol=0)


def test_phase_switches_keep_progress_and_optimizer(frames, tmp_path):
    policy = MTRPolicy(TINY, seed=0)
    policy.learn(frames[:3], epochs=1, batch_size=3, log=None)
    policy.learn(frames[:3], epochs=1, phase="finetune", batch_size=3, log=None)
    optimizer = policy._optimizer
    weights = [p.detach().clone() for p in policy.model.parameters()]
    # Pretraining that has nothing left to run: no new optimizer, no phase change, no weight change.
    assert policy.learn(frames[:3], epochs=1, phase="pretrain", log=None) == []
    assert policy._optimizer is optimizer and policy._phase == "finetune"
    assert all(torch.equal(a, b) for a, b in zip(weights, policy.model.parameters()))
    # More pretraining after finetuning would undo it: refused, nothing touched.
    with pytest.raises(ValueError, match="cannot pretrain after finetuning"):
        policy.learn(frames[:3], epochs=2, phase="pretrain", log=None)
    assert policy.progress == {"pretrain": 1, "finetune": 1} and policy._optimizer is optimizer
    assert all(torch.equal(a, b) for a, b in zip(weights, policy.model.parameters()))
    # The same after a save/load: the finetuning optimizer state survives a no-op pretraining call.
    policy.save(tmp_path / "c.pt")
    loaded = MTRPolicy.load(tmp_path / "c.pt")
    state = loaded._optimizer.state_dict()["state"]
    assert loaded.learn(frames[:3], epochs=1, phase="pretrain", log=None) == []
    assert loaded._optimizer.state_dict()["state"].keys() == state.keys() and loaded._phase == "finetune"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"lr": True}, "lr"),
        ({"grad_clip": False}, "grad_clip"),
        ({"trajectory_bound_m": float("inf")}, "trajectory_bound_m"),
        ({"weight_decay": True}, "weight_decay"),
        ({"weight_decay": float("nan")}, "weight_decay"),
        ({"lr": "1e-3"}, "lr"),
        ({"grad_clip": -1.0}, "grad_clip"),
        ({"weight_decay": -0.1}, "weight_decay"),
    ],
)
def test_loose_policy_numbers_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MTRPolicy(TINY, **kwargs)


def _resave(state, content, path):
    """A checkpoint file of `content` with a valid checksum (to reach the checks after it)."""
    torch.save(dict(state, content=content, checksum=state_checksum(content)), path)


def test_load_of_a_mismatched_state_dict_names_the_problem(tmp_path):
    path = tmp_path / "m.pt"
    MTRPolicy(TINY).save(path)
    state = torch.load(path, weights_only=True)
    content = state["content"]
    _resave(state, dict(content, model=MTRPolicy({**TINY, "d_model": 32}).model.state_dict()), tmp_path / "shapes.pt")
    with pytest.raises(ValueError, match="shape mismatch"):
        MTRPolicy.load(tmp_path / "shapes.pt")
    fewer = {k: v for i, (k, v) in enumerate(content["model"].items()) if i}
    _resave(state, dict(content, model=fewer), tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="missing keys"):
        MTRPolicy.load(tmp_path / "missing.pt")
    _resave(state, dict(content, model={**content["model"], "bogus.weight": torch.zeros(1)}), tmp_path / "extra.pt")
    with pytest.raises(ValueError, match=r"unexpected keys \['bogus.weight'\]"):
        MTRPolicy.load(tmp_path / "extra.pt")
    _resave(state, dict(content, policy={**content["policy"], "lr": -1.0}), tmp_path / "lr.pt")
    with pytest.raises(ValueError, match="lr must be"):
        MTRPolicy.load(tmp_path / "lr.pt")
    _resave(state, dict(content, config={**content["config"], "num_heads": 3}), tmp_path / "config.pt")
    with pytest.raises(ValueError, match="divisible"):
        MTRPolicy.load(tmp_path / "config.pt")
