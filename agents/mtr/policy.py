"""MTRPolicy: the MTR forecaster behind the small SB3-like API of the project's forecasters.

    policy = MTRPolicy(MTRConfig(num_modes=5), seed=0)
    frames = collect_frames(episodes=20, strategy="many_to_one_past", seed=0, perception="oracle")
    policy.learn(frames, epochs=3, phase="pretrain")           # fits the intention points first
    policy.learn(finetune_frames, epochs=3, phase="finetune")  # a fresh optimizer per phase
    action = policy.predict(obs)                               # valid for env.action_space
    policy.save("mtr.pt"); policy = MTRPolicy.load("mtr.pt")

Training is deterministic for a seed (weights drawn from a generator seeded with it, batches shuffled by a
generator keyed on (seed, phase, epoch), no dropout), so an interrupted run that resumes from a
checkpoint reaches the same weights as one that did not stop (on one thread).
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import torch

from agents.mtr import fileio
from agents.mtr.data import Frame, collate, to_agent, to_ego, trim
from agents.mtr.intention import fit_intentions
from agents.mtr.losses import LossWeights, mtr_loss
from agents.mtr.model import MTRConfig, MTRModel
from agents.mtr.postprocess import endpoint_nms, valeo4cast_postprocess

PHASES = ("pretrain", "finetune")
CHECKPOINT_VERSION = 1
_OBS_DIMS = {"tracks": 3, "tracks_mask": 2, "track_valid": 1, "track_class": 1, "ego": 2, "ego_mask": 1}


class MTRPolicy:
    """The MTR forecaster: `predict(obs) -> action` for V4CForecast-v0, `learn`, `save`, `load`.

    Args:
        config: an MTRConfig or a dict of its fields (unknown keys are an error).
        seed: initial weights and batch order.
        lr: Adam learning rate; weight_decay: AdamW decay; grad_clip: max gradient norm.
        trajectory_bound_m: forecasts are clipped to it (the env's `trajectory_bound_m`).
    """

    def __init__(self, config: MTRConfig | dict | None = None, seed: int = 0, lr: float = 1e-3,
                 weight_decay: float = 0.01, grad_clip: float = 1.0, trajectory_bound_m: float = 500.0):  # fmt: skip
        if config is None:
            config = MTRConfig()
        elif isinstance(config, dict):
            config = MTRConfig.from_dict(config)
        elif not isinstance(config, MTRConfig):
            raise ValueError(f"config must be an MTRConfig or a dict, got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        def number(value) -> bool:
            return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)) \
                and bool(np.isfinite(value))  # fmt: skip

        for name, value in (("lr", lr), ("grad_clip", grad_clip), ("trajectory_bound_m", trajectory_bound_m)):
            if not (number(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (number(weight_decay) and weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {weight_decay!r}")
        self.config = config
        self.seed = int(seed)
        self.lr, self.weight_decay, self.grad_clip = float(lr), float(weight_decay), float(grad_clip)
        self.trajectory_bound_m = float(trajectory_bound_m)
        with torch.random.fork_rng():  # seeded weights without resetting the caller's global generator
            torch.manual_seed(self.seed)
            self.model = MTRModel(config)
        self.intentions_fitted = False
        self.progress = {phase: 0 for phase in PHASES}  # epochs done per phase
        self._phase: str | None = None
        self._optimizer: torch.optim.Optimizer | None = None

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    # ------------------------------------------------------------------ inference

    def predict(self, obs: dict, deterministic: bool = True) -> dict:
        """The action for one observation of V4CForecast-v0 (deterministic: the model has no sampling).

        Returns:
            `trajectories` (max_tracks, K, 6, 2) float32 in the ego frame and `scores` (max_tracks, K)
            float32 in [0, 1], a positive one for every live slot; padded slots are zeros.
        """
        _check_obs(obs)
        max_tracks = obs["tracks"].shape[0]
        k = self.config.num_modes
        trajectories = np.zeros((max_tracks, k, 6, 2), np.float32)
        scores = np.zeros((max_tracks, k), np.float32)
        frame = trim(obs)
        n = frame.num_tracks
        if n == 0:
            return {"trajectories": trajectories, "scores": scores}
        batch = collate([frame], map_points=obs["map"].shape[1] if "map" in obs else 20)
        self.model.eval()
        with torch.no_grad():
            out = self.model(batch, batch["track_valid"])
        last = out["layers"][-1]
        mean = last["mean"]
        if self.config.dense_10hz:
            mean = mean[:, :, 4::5]  # 10 Hz steps 5, 10, ..., 30 are the 2 Hz steps
        probs = torch.softmax(last["logits"], dim=-1).numpy().astype(np.float64)
        agent_traj, mode_scores = endpoint_nms(mean.numpy().astype(np.float64), probs, out["query_mask"].numpy(),
                                               k, self.config.nms_threshold_m)  # fmt: skip
        mode_scores = mode_scores / mode_scores.sum(1, keepdims=True)
        origin = out["origin"].double()
        heading = out["heading"].double()
        ego_traj = to_ego(torch.from_numpy(agent_traj).flatten(1, 2), origin, heading).reshape(agent_traj.shape)
        ego_traj = ego_traj.numpy()
        if self.config.static_mode:
            ego_traj, mode_scores = valeo4cast_postprocess(ego_traj, mode_scores, origin.numpy(),
                                                           frame.obs["track_class"])  # fmt: skip
        b = self.trajectory_bound_m
        trajectories[:n] = np.clip(ego_traj, -b, b)
        # Scores stay in [0, 1]; the 0-scored duplicates of an always-static row become tiny positives
        # (harmless: identical trajectories, and the static mode keeps the top score).
        scores[:n] = np.clip(mode_scores, np.finfo(np.float32).tiny, 1.0)
        return {"trajectories": trajectories, "scores": scores}

    # ------------------------------------------------------------------ training

    def learn(self, frames: list[Frame], epochs: int, phase: str = "pretrain", batch_size: int = 8,
              callback=None, log=print) -> list[dict]:  # fmt: skip
        """Train on `frames` until `epochs` epochs of `phase` are done (a resumed policy continues
        from `progress[phase]`; with nothing left to run, nothing changes, the optimizer included).
        The intention points are fitted on the first call's frames (even with no epoch to run). Pretraining
        once finetuning has begun is a ValueError (it would undo the finetuning).

        Args:
            frames: from `collect_frames` (targets of one strategy).
            epochs: total epochs of this phase.
            phase: "pretrain" (oracle perception) or "finetune" (a fresh optimizer).
            batch_size: frames per batch.
            callback: called as callback(policy, phase, epoch, metrics) after each epoch (checkpoints).
            log: where progress lines go (None: silent).

        Returns:
            The mean loss parts of each epoch run by this call.
        """
        if phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
        if not isinstance(epochs, int) or epochs < 0:
            raise ValueError(f"epochs must be an integer >= 0, got {epochs!r}")
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if not frames or not all(isinstance(f, Frame) and f.targets for f in frames):
            raise ValueError("frames must be a non-empty list of Frame with targets (collect_frames)")
        if not self.intentions_fitted:
            points, mask = fit_intentions(frames, self.config.num_intentions, seed=self.seed)
            self.model.set_intentions(points, mask)
            self.intentions_fitted = True
        if self.progress[phase] >= epochs:
            return []  # nothing to run: the optimizer (and its phase) stay as they are
        if phase == "pretrain" and self.progress["finetune"] > 0:
            raise ValueError(f"cannot pretrain after finetuning (finetune epochs done: {self.progress['finetune']}); "
                             "pretraining now would undo the finetuning and reset its optimizer")  # fmt: skip
        if self._phase != phase or self._optimizer is None:  # built only when an epoch will run
            self._phase = phase
            self._optimizer = torch.optim.AdamW(self.model.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        history = []
        for epoch in range(self.progress[phase], epochs):
            order = np.random.default_rng([self.seed, PHASES.index(phase), epoch]).permutation(len(frames))
            sums: dict = {}
            count = 0
            started = time.perf_counter()
            self.model.train()
            for start in range(0, len(frames), batch_size):
                parts = self._train_step([frames[i] for i in order[start : start + batch_size]])
                if parts is None:
                    continue
                for key, value in parts.items():
                    sums[key] = sums.get(key, 0.0) + value
                count += 1
            metrics = {key: value / max(count, 1) for key, value in sums.items()}
            self.progress[phase] = epoch + 1
            history.append(metrics)
            if log is not None:
                parts = "  ".join(f"{k} {v:.3f}" for k, v in metrics.items())
                took = time.perf_counter() - started
                log(f"[{phase}] epoch {epoch + 1}/{epochs}  {parts}  ({count} batches, {took:.0f} s)")
            if callback is not None:
                callback(self, phase, epoch + 1, metrics)
        return history

    def _targets(self, batch: dict, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-truth futures of the decoded agents in their frames: (n, T, 2), (n, T)."""
        key = "future_10hz" if self.config.dense_10hz else "future"
        b, a = out["index"].unbind(1)
        future = batch[key][b, a].float()
        mask = batch[key + "_mask"][b, a].bool()
        return to_agent(future, out["origin"], out["heading"]), mask

    def loss(self, frames: list[Frame]) -> tuple[torch.Tensor, dict] | None:
        """The loss of a batch of frames (None when no track in it has a target)."""
        batch = collate(frames)
        key = "future_10hz_mask" if self.config.dense_10hz else "future_mask"
        decode = batch["matched"] & batch[key].any(-1) & batch["track_valid"]
        if not decode.any():
            return None
        out = self.model(batch, decode)
        future, mask = self._targets(batch, out)
        return mtr_loss(out, future, mask, self.config.future_dt_s, LossWeights())

    def _train_step(self, frames: list[Frame]) -> dict | None:
        result = self.loss(frames)
        if result is None:
            return None
        total, parts = result
        self._optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self._optimizer.step()
        return parts

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | os.PathLike) -> None:
        """Write a checkpoint atomically (`fileio.atomic_write`: a temp file in the same folder, fsynced,
        mode 0644 under umask 022, then os.replace)."""
        state = {
            "version": CHECKPOINT_VERSION,
            "config": dataclasses.asdict(self.config),
            "policy": {"seed": self.seed, "lr": self.lr, "weight_decay": self.weight_decay,
                       "grad_clip": self.grad_clip, "trajectory_bound_m": self.trajectory_bound_m},  # fmt: skip
            "model": self.model.state_dict(),
            "intentions_fitted": self.intentions_fitted,
            "progress": dict(self.progress),
            "phase": self._phase,
            "optimizer": self._optimizer.state_dict() if self._optimizer is not None else None,
        }
        fileio.atomic_write(path, lambda f: torch.save(state, f))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MTRPolicy":
        """A policy from `save`, with its optimizer state and progress (training can resume)."""
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as error:  # a truncated or foreign file
            raise ValueError(f"{path} is not an MTRPolicy checkpoint: {error}") from None
        if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{path} is not an MTRPolicy checkpoint of version {CHECKPOINT_VERSION}")
        try:
            policy = cls(MTRConfig.from_dict(state["config"]), **state["policy"])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: bad MTRPolicy checkpoint settings: {error}") from None
        model_state = state.get("model")
        if not isinstance(model_state, dict):
            raise ValueError(f"{path}: the checkpoint has no model state dict")
        expected = policy.model.state_dict()
        missing = sorted(set(expected) - set(model_state))
        unexpected = sorted(set(model_state) - set(expected))
        shapes = [f"{k}: {tuple(model_state[k].shape)} in the file, {tuple(v.shape)} for its config"
                  for k, v in expected.items() if k in model_state and tuple(model_state[k].shape) != tuple(v.shape)]  # fmt: skip
        if missing or unexpected or shapes:
            problems = ([f"missing keys {missing}"] if missing else []) + ([f"unexpected keys {unexpected}"] if unexpected else []) \
                + ([f"shape mismatch {'; '.join(shapes)}"] if shapes else [])  # fmt: skip
            raise ValueError(f"{path}: the model state does not fit the checkpoint's MTRConfig: " + "; ".join(problems))
        policy.model.load_state_dict(model_state)
        policy.intentions_fitted = bool(state["intentions_fitted"])
        policy.progress.update(state["progress"])
        if state["phase"] is not None:
            policy._phase = state["phase"]
            policy._optimizer = torch.optim.AdamW(policy.model.parameters(), lr=policy.lr,
                                                  weight_decay=policy.weight_decay)  # fmt: skip
            policy._optimizer.load_state_dict(state["optimizer"])
        return policy


def _check_obs(obs) -> None:
    """A ValueError for an observation that is not V4CForecast-v0's Dict observation."""
    if not isinstance(obs, dict):
        raise ValueError(f"obs must be the env's dict observation, got {type(obs).__name__}")
    missing = [k for k in _OBS_DIMS if k not in obs]
    if missing:
        raise ValueError(f"obs is missing keys {missing} (a flattened observation? use the Dict one)")
    for key, ndim in _OBS_DIMS.items():
        if np.ndim(obs[key]) != ndim:
            raise ValueError(f"obs['{key}'] must have {ndim} dims, got shape {np.shape(obs[key])}")
    a, h, f = np.shape(obs["tracks"])
    if f != 8 or np.shape(obs["tracks_mask"]) != (a, h) or np.shape(obs["ego"]) != (h, 8):
        raise ValueError(f"obs shapes disagree: tracks {np.shape(obs['tracks'])}, tracks_mask "
                         f"{np.shape(obs['tracks_mask'])}, ego {np.shape(obs['ego'])}")  # fmt: skip
    valid = np.asarray(obs["track_valid"]).astype(bool)
    n = int(valid.sum())
    if not valid[:n].all():
        raise ValueError("obs['track_valid'] must fill slots from 0 (the env's layout)")
    if not np.isfinite(obs["tracks"]).all():
        raise ValueError("obs['tracks'] contains NaN or infinity")
