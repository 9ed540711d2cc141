"""MTRPolicy: the MTR forecaster behind the small SB3-like API of the project's forecasters.

    policy = MTRPolicy(MTRConfig(num_modes=5), seed=0)
    frames = collect_frames(episodes=20, strategy="many_to_one_past", seed=0, perception="oracle")
    policy.learn(frames, epochs=3, phase="pretrain")           # fits the intention points first
    policy.learn(finetune_frames, epochs=3, phase="finetune")  # refits them, a fresh optimizer
    action = policy.predict(obs)                               # valid for env.action_space
    policy.save("mtr.pt"); policy = MTRPolicy.load("mtr.pt")

`predict` returns the decoder's modes after endpoint NMS; Valeo4Cast's static-mode post-processing is
a wrapper of any forecaster (`v4c_env.forecasters.StaticModePostprocess`).

Training is deterministic for a seed (weights drawn from a generator seeded with it, batches shuffled and
agents sampled by generators keyed on (seed, phase, epoch or step), no dropout), so an interrupted run
that resumes from a checkpoint reaches the same weights as one that did not stop (at the same torch
thread count; another count rounds differently). The learning rate warms up linearly over the first
WARMUP_FRACTION of a phase's steps, then decays along a cosine to FINAL_LR_FRACTION of `lr`. Under
`torch.distributed` (torchrun) every process takes its share of each batch's frames and the gradients
are averaged across processes before each step (data-parallel training with the same global batch).

Checkpoints (version 2) hold {"checksum", "content"}: the checksum is a SHA-256 over every tensor and
value of the content, and `load` checks it and that every tensor is finite before building anything.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import pickle
import time

import numpy as np
import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from agents.mtr.data import Frame, collate, to_agent, to_ego, trim
from agents.mtr.intention import fit_intentions
from agents.mtr.losses import STATIC_DISPLACEMENT_M, LossWeights, mtr_loss
from agents.mtr.model import MTRConfig, MTRModel
from agents.mtr.postprocess import endpoint_nms
from v4c_env import fileio

PHASES = ("pretrain", "finetune")
CHECKPOINT_VERSION = 2
WARMUP_FRACTION = 0.05
FINAL_LR_FRACTION = 0.02
_OBS_DIMS = {"tracks": 3, "tracks_mask": 2, "track_valid": 1, "track_class": 1, "ego": 2, "ego_mask": 1}


class NonFiniteLossError(ValueError):
    """Training met a NaN or infinite loss (too high a learning rate, bad data): it stops there."""


def learning_rate(step: int, total: int, base: float) -> float:
    """The learning rate of optimiser step `step` (0-based) of `total`: linear warm-up over the first
    WARMUP_FRACTION of the steps (at least one), then a cosine decay to FINAL_LR_FRACTION x base."""
    warmup = max(1, round(WARMUP_FRACTION * total))
    if step < warmup:
        return base * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (FINAL_LR_FRACTION + (1 - FINAL_LR_FRACTION) * 0.5 * (1 + math.cos(math.pi * progress)))


def _digest(value, h) -> None:
    """Feed a checkpoint's content (nested dicts, lists, tensors, plain scalars) into hash h."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        h.update(b"D%d" % len(value))
        for key in sorted(value, key=str):
            h.update(repr(key).encode())
            _digest(value[key], h)
    elif isinstance(value, (list, tuple)):
        h.update(b"L%d" % len(value))
        for item in value:
            _digest(item, h)
    else:
        h.update(repr(value).encode())


def state_checksum(content: dict) -> str:
    """SHA-256 (hex) of a checkpoint's content: every tensor's dtype, shape and bytes, every value."""
    h = hashlib.sha256()
    _digest(content, h)
    return h.hexdigest()


def first_non_finite(value, prefix: str = "") -> str | None:
    """The name of the first floating tensor holding NaN or infinity in nested dicts/lists, or None."""
    if isinstance(value, torch.Tensor):
        return prefix if value.is_floating_point() and not torch.isfinite(value).all() else None
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for key, item in items:
        bad = first_non_finite(item, f"{prefix}.{key}" if prefix else str(key))
        if bad is not None:
            return bad
    return None


def _distributed() -> tuple[int, int]:
    """(rank, world size) of the torch.distributed group, (0, 1) without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@contextlib.contextmanager
def _deterministic_kernels(device: torch.device):
    """torch's deterministic kernels on the CPU while the block runs, the caller's setting after it.

    The backward of indexing accumulates with `index_put_`, whose CPU kernel adds with atomics across
    threads: on 2 threads every run summed in another order and trained other weights. The sorted
    kernel torch uses instead costs nothing measurable here. Elsewhere (CUDA) training is not promised
    to be deterministic, and the setting would make some kernels fail.
    """
    if device.type != "cpu":
        yield
        return
    before, warn_only = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn_only)


class MTRPolicy:
    """The MTR forecaster: `predict(obs) -> action` for V4CForecast-v0, `learn`, `save`, `load`.

    Args:
        config: an MTRConfig or a dict of its fields (unknown keys are an error).
        seed: initial weights and batch order.
        lr: AdamW peak learning rate (warm-up then cosine decay per phase); weight_decay: AdamW decay;
            grad_clip: max gradient norm.
        trajectory_bound_m: forecasts are clipped to it (the env's `trajectory_bound_m`).
        device: where the model runs ("cpu", "cuda", ...); checkpoints are always saved on the CPU.
    """

    def __init__(
        self,
        config: MTRConfig | dict | None = None,
        seed: int = 0,
        lr: float = 1e-3,
        weight_decay: float = 0.01,
        grad_clip: float = 1.0,
        trajectory_bound_m: float = 500.0,
        device: str = "cpu",
    ):
        if config is None:
            config = MTRConfig()
        elif isinstance(config, dict):
            config = MTRConfig.from_dict(config)
        elif not isinstance(config, MTRConfig):
            raise ValueError(f"config must be an MTRConfig or a dict, got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")

        def number(value) -> bool:
            numeric = isinstance(value, (int, float, np.integer, np.floating))
            return numeric and not isinstance(value, (bool, np.bool_)) and bool(np.isfinite(value))

        for name, value in (("lr", lr), ("grad_clip", grad_clip), ("trajectory_bound_m", trajectory_bound_m)):
            if not (number(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (number(weight_decay) and weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {weight_decay!r}")
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as error:
            raise ValueError(f"device must be a torch device name, got {device!r}: {error}") from None
        self.config = config
        self.seed = int(seed)
        self.lr, self.weight_decay, self.grad_clip = float(lr), float(weight_decay), float(grad_clip)
        self.trajectory_bound_m = float(trajectory_bound_m)
        with torch.random.fork_rng():  # seeded weights without resetting the caller's global generator
            torch.manual_seed(self.seed)
            self.model = MTRModel(config)
        self.model.to(self.device)
        self.intentions_phase: str | None = None  # the phase whose frames fitted the intention points
        self.progress = {phase: 0 for phase in PHASES}  # epochs done per phase
        self.steps = {phase: 0 for phase in PHASES}  # optimiser steps done per phase
        self.metadata: dict = {}  # free JSON-able values saved with the checkpoint (the training arguments)
        self._phase: str | None = None
        self._optimizer: torch.optim.Optimizer | None = None

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    @property
    def num_modes(self) -> int:
        return self.config.num_modes

    @property
    def intentions_fitted(self) -> bool:
        return self.intentions_phase is not None

    # ------------------------------------------------------------------ inference

    def predict(self, obs: dict, deterministic: bool = True) -> dict:
        """The action for one observation of V4CForecast-v0 (deterministic: the model has no sampling):
        the K best modes of the decoder after endpoint NMS, their probabilities renormalised over the K.

        Returns:
            `trajectories` (max_tracks, K, 6, 2) float32 in the ego frame and `scores` (max_tracks, K)
            float32 in [0, 1], positive for every live slot; padded slots are zeros.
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
        batch = {key: v.to(self.device) for key, v in batch.items()}
        self.model.eval()
        with torch.no_grad():
            out = self.model(batch, batch["track_valid"])
        last = out["layers"][-1]
        mean = last["mean"].cpu()
        if self.config.dense_10hz:
            mean = mean[:, :, 4::5]  # 10 Hz steps 5, 10, ..., 30 are the 2 Hz steps
        probs = torch.softmax(last["logits"], dim=-1).cpu().numpy().astype(np.float64)
        agent_traj, mode_scores = endpoint_nms(
            mean.numpy().astype(np.float64), probs, out["query_mask"].cpu().numpy(), k, self.config.nms_threshold_m
        )
        mode_scores = mode_scores / mode_scores.sum(1, keepdims=True)
        origin = out["origin"].cpu().double()
        heading = out["heading"].cpu().double()
        ego_traj = to_ego(torch.from_numpy(agent_traj).flatten(1, 2), origin, heading).reshape(agent_traj.shape)
        b = self.trajectory_bound_m
        trajectories[:n] = np.clip(ego_traj.numpy(), -b, b)
        scores[:n] = np.clip(mode_scores, np.finfo(np.float32).tiny, 1.0)
        return {"trajectories": trajectories, "scores": scores}

    # ------------------------------------------------------------------ training

    def learn(
        self,
        frames: list[Frame],
        epochs: int,
        phase: str = "pretrain",
        batch_size: int = 8,
        max_agents: int | None = None,
        callback=None,
        step_callback=None,
        log=print,
        progress: bool = False,
    ) -> list[dict]:
        """Train on `frames` until `epochs` epochs of `phase` are done (a resumed policy continues
        from `progress[phase]`; with nothing left to run, nothing changes, the optimizer included).
        The first call of a phase fits the intention points on its frames (even with no epoch to run;
        a later phase refits from the earlier points, so queries keep their identity). Pretraining
        once finetuning has begun is a ValueError (it would undo the finetuning).

        Args:
            frames: from `collect_frames` (targets of one strategy).
            epochs: total epochs of this phase (the learning-rate schedule spans them).
            phase: "pretrain" (oracle perception) or "finetune" (a fresh optimizer).
            batch_size: frames per optimiser step (shared among the processes under torch.distributed).
            max_agents: agents decoded per step at most (None: all with a target); the sample keeps up
                to half moving agents, as the loss weighs the two kinds equally. Fewer is faster.
            callback: called as callback(policy, phase, epoch, metrics) after each epoch (checkpoints).
            step_callback: called as step_callback(policy, phase, step, parts, lr) after each step.
            log: where progress lines go (None: silent). progress: a tqdm bar over the steps.

        Returns:
            The mean loss parts of each epoch run by this call.

        Raises:
            NonFiniteLossError: at the first NaN or infinite loss (before the step that would spread it).
        """
        self._check_learn(frames, epochs, phase, batch_size, max_agents)
        if self.intentions_phase != phase and self.progress[phase] == 0:
            self._fit_intentions(frames, phase)
        if self.progress[phase] >= epochs:
            return []  # nothing to run: the optimizer (and its phase) stay as they are
        if self._phase != phase or self._optimizer is None:  # built only when an epoch will run
            self._phase = phase
            self._optimizer = self._new_optimizer()
        rank, world = _distributed()
        per_epoch = math.ceil(len(frames) / batch_size)
        total = epochs * per_epoch
        history = []
        bar = tqdm(
            total=total,
            initial=self.steps[phase],
            desc=phase,
            unit="step",
            disable=not progress or rank != 0,
            dynamic_ncols=True,
        )
        for epoch in range(self.progress[phase], epochs):
            order = np.random.default_rng([self.seed, PHASES.index(phase), epoch]).permutation(len(frames))
            sums: dict = {}
            count = 0
            started = time.perf_counter()
            self.model.train()
            for start in range(0, len(frames), batch_size):
                batch = [frames[i] for i in order[start : start + batch_size]]
                lr = learning_rate(self.steps[phase], total, self.lr)
                with _deterministic_kernels(self.device):
                    parts = self._train_step(batch[rank::world], lr, max_agents, phase, epoch)
                self.steps[phase] += 1
                bar.update(1)
                if parts is None:
                    continue
                bar.set_postfix(loss=f"{parts['total']:.3f}", refresh=False)
                if step_callback is not None:
                    step_callback(self, phase, self.steps[phase], parts, lr)
                for key, value in parts.items():
                    sums[key] = sums.get(key, 0.0) + value
                count += 1
            metrics = {key: value / max(count, 1) for key, value in sums.items()}
            self.progress[phase] = epoch + 1
            history.append(metrics)
            if log is not None and rank == 0:
                text = "  ".join(f"{k} {v:.3f}" for k, v in metrics.items())
                took = time.perf_counter() - started
                log(f"[{phase}] epoch {epoch + 1}/{epochs}  {text}  ({count} steps, {took:.0f} s)")
            if callback is not None:
                callback(self, phase, epoch + 1, metrics)
        bar.close()
        return history

    def _new_optimizer(self) -> torch.optim.AdamW:
        # fused: one kernel over all parameters, about 10 % of a CPU training step saved (AdamW's math)
        return torch.optim.AdamW(self.model.parameters(), lr=self.lr, weight_decay=self.weight_decay, fused=True)

    def _check_learn(self, frames, epochs, phase, batch_size, max_agents) -> None:
        if phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
        for name, value, low in (("epochs", epochs, 0), ("batch_size", batch_size, 1), ("max_agents", max_agents, 1)):
            if name == "max_agents" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if not frames or not all(isinstance(f, Frame) and f.targets for f in frames):
            raise ValueError("frames must be a non-empty list of Frame with targets (collect_frames)")
        if phase == "pretrain" and self.progress["finetune"] > 0 and self.progress["pretrain"] < epochs:
            raise ValueError(
                f"cannot pretrain after finetuning (finetune epochs done: {self.progress['finetune']}); "
                "pretraining now would undo the finetuning and reset its optimizer"
            )

    def _fit_intentions(self, frames: list[Frame], phase: str) -> None:
        """Fit the intention points on this phase's frames, from the earlier phase's points if any."""
        start = None
        if self.intentions_fitted:
            start = (self.model.intentions.cpu().numpy(), self.model.intention_mask.cpu().numpy())
        points, mask = fit_intentions(frames, self.config.num_intentions, seed=self.seed, init=start)
        self.model.set_intentions(points, mask)
        self.intentions_phase = phase

    def _targets(self, batch: dict, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-truth futures of the decoded agents in their frames: (n, T, 2), (n, T)."""
        key = "future_10hz" if self.config.dense_10hz else "future"
        b, a = out["index"].unbind(1)
        future = batch[key][b, a].float()
        mask = batch[key + "_mask"][b, a].bool()
        return to_agent(future, out["origin"], out["heading"]), mask

    def _decode_mask(self, batch: dict, max_agents: int | None, rng: np.random.Generator | None) -> torch.Tensor:
        """(B, A) the agents to decode: those with a target, sampled down to max_agents (up to half of
        them moving, the rest static, each kind topping up the other when short)."""
        key = "future_10hz" if self.config.dense_10hz else "future"
        has = batch[key + "_mask"].bool()
        decode = batch["matched"].bool() & has.any(-1) & batch["track_valid"]
        if max_agents is None or int(decode.sum()) <= max_agents:
            return decode
        steps = torch.arange(1, has.shape[-1] + 1)
        last = (has.long() * steps).argmax(-1)
        end = torch.gather(batch[key], 2, last[..., None, None].expand(*last.shape, 1, 2))[..., 0, :]
        moving = (end - batch["tracks"][..., -1, :2]).norm(dim=-1) >= STATIC_DISPLACEMENT_M
        flat = torch.nonzero(decode.flatten()).flatten().numpy()
        kinds = moving.flatten()[flat].numpy()
        movers, statics = rng.permutation(flat[kinds]), rng.permutation(flat[~kinds])
        take_m = min(len(movers), max(max_agents // 2, max_agents - len(statics)))
        chosen = np.concatenate([movers[:take_m], statics[: max_agents - take_m]])
        out = torch.zeros(decode.numel(), dtype=torch.bool)
        out[torch.from_numpy(chosen)] = True
        return out.reshape(decode.shape)

    def loss(
        self, frames: list[Frame], max_agents: int | None = None, rng: np.random.Generator | None = None
    ) -> tuple[torch.Tensor, dict] | None:
        """The loss of a batch of frames (None when no track in it has a target); with max_agents, a
        sample of the agents drawn from rng (default: seeded with the policy's seed)."""
        if not frames:
            return None
        batch = collate(frames)
        if rng is None:
            rng = np.random.default_rng(self.seed)
        decode = self._decode_mask(batch, max_agents, rng)
        if not decode.any():
            return None
        batch = {k: v.to(self.device) for k, v in batch.items()}
        out = self.model(batch, decode.to(self.device))
        future, mask = self._targets(batch, out)
        return mtr_loss(out, future, mask, self.config.future_dt_s, LossWeights())

    def _train_step(
        self, frames: list[Frame], lr: float, max_agents: int | None, phase: str, epoch: int
    ) -> dict | None:
        rng = np.random.default_rng([self.seed, PHASES.index(phase), self.steps[phase], _distributed()[0], 1])
        result = self.loss(frames, max_agents, rng)
        self._optimizer.zero_grad(set_to_none=True)
        total, parts = result if result is not None else (None, None)
        _, world = _distributed()
        if world > 1:  # every process must agree to stop, and each needs the others' gradients
            flag = torch.tensor([0.0 if total is None or torch.isfinite(total) else 1.0], device=self.device)
            dist.all_reduce(flag)
            finite = flag.item() == 0
        else:
            finite = total is None or bool(torch.isfinite(total))
        if not finite:
            raise NonFiniteLossError(
                f"non-finite loss at {phase} epoch {epoch + 1}, step {self.steps[phase] + 1} "
                f"(lr {lr:.3g}): training stopped before the step; the last checkpoint is "
                "the last good one"
            )
        if total is not None:
            total.backward()
        if world > 1:
            params = [p for p in self.model.parameters()]
            flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])
            dist.all_reduce(flat)
            flat /= world
            offset = 0
            for p in params:
                p.grad = flat[offset : offset + p.numel()].view_as(p).clone()
                offset += p.numel()
        elif total is None:
            return None
        for group in self._optimizer.param_groups:
            group["lr"] = lr
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self._optimizer.step()
        return parts if parts is not None else {}

    # ------------------------------------------------------------------ persistence

    def _content(self, include_optimizer: bool) -> dict:
        model = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
        optimizer = None
        if include_optimizer and self._optimizer is not None:
            optimizer = _to_cpu(self._optimizer.state_dict())
        return {
            "config": dataclasses.asdict(self.config),
            "policy": {
                "seed": self.seed,
                "lr": self.lr,
                "weight_decay": self.weight_decay,
                "grad_clip": self.grad_clip,
                "trajectory_bound_m": self.trajectory_bound_m,
            },
            "model": model,
            "intentions_phase": self.intentions_phase,
            "progress": dict(self.progress),
            "steps": dict(self.steps),
            "phase": self._phase if optimizer is not None else None,
            "optimizer": optimizer,
            "metadata": json.loads(json.dumps(self.metadata)),
        }

    def save(self, path: str | os.PathLike, include_optimizer: bool = True) -> None:
        """Write a checkpoint atomically (`fileio.atomic_write`: a temp file in the same folder, fsynced,
        mode 0644 under umask 022, then os.replace), with its checksum. include_optimizer=False writes
        the weights alone (a shipped model: a third of the size, training restarts its optimizer).
        A model with a non-finite weight is refused (ValueError naming it): it would only fail later."""
        content = self._content(include_optimizer)
        bad = first_non_finite(content["model"])
        if bad is not None:
            raise ValueError(f"refusing to save {path}: model tensor {bad!r} holds NaN or infinity")
        state = {"version": CHECKPOINT_VERSION, "checksum": state_checksum(content), "content": content}
        fileio.atomic_write(path, lambda f: torch.save(state, f), make_parents=True)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "cpu") -> MTRPolicy:
        """A policy from `save`, with its optimizer state and progress (training can resume).

        Raises FileNotFoundError for a missing file and ValueError naming the file for anything that is
        not an intact, finite MTRPolicy checkpoint of this version (corrupt or truncated file, foreign
        objects, checksum mismatch, non-finite tensor, a state that does not fit its config)."""
        if os.path.isdir(path):
            raise ValueError(f"{path} is a directory, not an MTRPolicy checkpoint file")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except pickle.UnpicklingError as error:
            if "Unsupported global" in str(error):  # a pickled object torch refuses to build
                raise ValueError(
                    f"{path} is not an MTRPolicy checkpoint: it holds objects other than tensors and "
                    "plain values (refused unread)"
                ) from None
            raise ValueError(
                f"{path} is not an MTRPolicy checkpoint: not a readable torch file "
                "(truncated, corrupt or another format)"
            ) from None
        except Exception as error:  # torch.load of arbitrary bytes can fail in any of a dozen ways
            kind = type(error).__name__
            raise ValueError(
                f"{path} is not an MTRPolicy checkpoint: not a readable torch file "
                f"(truncated, corrupt or another format; {kind})"
            ) from None
        if not isinstance(state, dict) or "version" not in state:
            raise ValueError(f"{path} is not an MTRPolicy checkpoint (no version field)")
        if state["version"] != CHECKPOINT_VERSION:
            raise ValueError(
                f"{path} is an MTRPolicy checkpoint of version {state['version']!r}; this code reads "
                f"version {CHECKPOINT_VERSION} (retrain, or use the code that wrote it)"
            )
        content = state.get("content")
        if not isinstance(content, dict) or not isinstance(state.get("checksum"), str):
            raise ValueError(f"{path}: the checkpoint has no content or checksum")
        if state_checksum(content) != state["checksum"]:
            raise ValueError(f"{path}: checksum mismatch, the file was corrupted or edited after it was written")
        bad = first_non_finite(content)
        if bad is not None:
            raise ValueError(f"{path}: tensor {bad!r} holds NaN or infinity")
        try:
            policy = cls(MTRConfig.from_dict(content["config"]), **content["policy"], device=device)
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: bad MTRPolicy checkpoint settings: {error}") from None
        _check_model_state(path, content.get("model"), policy.model.state_dict())
        try:
            policy.model.load_state_dict(content["model"])
            policy.intentions_phase = content["intentions_phase"]
            policy.progress.update(content["progress"])
            policy.steps.update(content["steps"])
            policy.metadata = dict(content["metadata"])
            if content["phase"] is not None:
                policy._phase = content["phase"]
                policy._optimizer = policy._new_optimizer()
                policy._optimizer.load_state_dict(content["optimizer"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise ValueError(f"{path}: bad MTRPolicy checkpoint state: {type(error).__name__}: {error}") from None
        return policy


def _check_model_state(path, model_state, expected: dict) -> None:
    """A ValueError naming the missing, unexpected and mis-shaped keys of a checkpoint's model state."""
    if not isinstance(model_state, dict):
        raise ValueError(f"{path}: the checkpoint has no model state dict")
    problems = []
    missing = sorted(set(expected) - set(model_state))
    unexpected = sorted(set(model_state) - set(expected))
    if missing:
        problems.append(f"missing keys {missing}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected}")
    shapes = [
        f"{k}: {tuple(model_state[k].shape)} in the file, {tuple(v.shape)} for its config"
        for k, v in expected.items()
        if k in model_state and tuple(model_state[k].shape) != tuple(v.shape)
    ]
    if shapes:
        problems.append(f"shape mismatch {'; '.join(shapes)}")
    if problems:
        raise ValueError(f"{path}: the model state does not fit the checkpoint's MTRConfig: " + "; ".join(problems))


def _to_cpu(value):
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_cpu(v) for v in value]
    return value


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
        raise ValueError(
            f"obs shapes disagree: tracks {np.shape(obs['tracks'])}, tracks_mask "
            f"{np.shape(obs['tracks_mask'])}, ego {np.shape(obs['ego'])}"
        )
    valid = np.asarray(obs["track_valid"]).astype(bool)
    n = int(valid.sum())
    if not valid[:n].all():
        raise ValueError("obs['track_valid'] must fill slots from 0 (the env's layout)")
    if not np.isfinite(obs["tracks"]).all():
        raise ValueError("obs['tracks'] contains NaN or infinity")
