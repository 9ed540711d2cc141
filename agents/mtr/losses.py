"""MTR's training loss: GMM negative log-likelihood of the positive mode + 0.5 x velocity L1 + mode
cross-entropy, for every decoder layer, plus the dense future loss of the encoder.

The positive mode is the query whose intention point is nearest the ground-truth endpoint (its last
valid step, as MTR does), so each query learns the futures of its own region; only that query's
Gaussians and velocities are trained, and the cross-entropy teaches the logits to pick it.

Reductions (a departure from MTR): the NLL and the velocity L1 are averaged over each agent's valid
future steps, then over agents; MTR sums them over time (so its terms scale with the horizon, 30 or 6
steps here). The dense future loss of the encoder is an L1 (positions + 0.5 x velocities, the same
per-step means), not a Gaussian NLL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (MTR's defaults)."""

    velocity: float = 0.5
    classification: float = 1.0
    dense: float = 1.0

    def __post_init__(self) -> None:
        for name in ("velocity", "classification", "dense"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"LossWeights.{name} must be a number >= 0, got {value!r}")


def target_velocity(future: torch.Tensor, mask: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocities (n, T, 2) by backward differences from the agent-frame origin (the track's current
    position) and their mask (n, T): a step and the one before it both known."""
    previous = torch.cat([torch.zeros_like(future[:, :1]), future[:, :-1]], dim=1)
    known_before = torch.cat([torch.ones_like(mask[:, :1]), mask[:, :-1]], dim=1)
    return (future - previous) / dt, mask & known_before


def gmm_nll(mean, log_std, rho, target, mask) -> torch.Tensor:
    """Mean over agents of the mean over valid steps of the bivariate Gaussian NLL.

    Args: mean (n, T, 2), log_std (n, T, 2), rho (n, T), target (n, T, 2), mask (n, T) bool.
    """
    d = (target - mean) / log_std.exp()
    one_minus = 1.0 - rho**2
    quad = (d[..., 0] ** 2 + d[..., 1] ** 2 - 2.0 * rho * d[..., 0] * d[..., 1]) / (2.0 * one_minus)
    nll = math.log(2 * math.pi) + log_std.sum(-1) + 0.5 * torch.log(one_minus) + quad
    return _masked_mean(nll, mask)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-agent mean over valid steps (n, T), then the mean over agents."""
    m = mask.float()
    return ((values * m).sum(-1) / m.sum(-1).clamp(min=1)).mean()


def positive_mode(intentions: torch.Tensor, query_mask: torch.Tensor, future: torch.Tensor, mask: torch.Tensor):
    """(n,) index of the valid intention point nearest each ground-truth endpoint (last valid step)."""
    last = (mask.long() * torch.arange(1, mask.shape[1] + 1)).argmax(dim=1)
    goal = future[torch.arange(len(future)), last]  # (n, 2)
    d = (intentions - goal[:, None]).norm(dim=-1).masked_fill(~query_mask, float("inf"))
    return d.argmin(dim=1)


def mtr_loss(output: dict, future: torch.Tensor, future_mask: torch.Tensor, dt: float,
             weights: LossWeights = LossWeights()) -> tuple[torch.Tensor, dict]:  # fmt: skip
    """The total loss and its parts (floats, summed over layers) for decoded agents with targets.

    Args:
        output: `MTRModel.forward` of the agents (n of them).
        future: (n, T, 2) ground-truth futures in each agent's frame; future_mask: (n, T) bool, at least
            one valid step per agent (an unmatched track has no target and must not be decoded here).
        dt: seconds between future steps.
    """
    n = len(output["origin"])
    t = output["layers"][0]["mean"].shape[2]
    if future.shape != (n, t, 2) or future_mask.shape != (n, t):
        raise ValueError(f"targets must be ({n}, {t}, 2) and ({n}, {t}), got {tuple(future.shape)}, {tuple(future_mask.shape)}")
    if n == 0:
        raise ValueError("mtr_loss needs at least one agent with a target")
    future_mask = future_mask.bool()
    if not future_mask.any(1).all():
        raise ValueError("every agent given to mtr_loss needs at least one valid future step")
    if not torch.isfinite(future[future_mask]).all():
        raise ValueError("targets contain NaN or infinity at valid steps")
    future = torch.where(future_mask[..., None], future, torch.zeros_like(future))
    vel, vel_mask = target_velocity(future, future_mask, dt)
    pos = positive_mode(output["intentions"], output["query_mask"], future, future_mask)
    rows = torch.arange(n)
    parts = {"nll": 0.0, "velocity": 0.0, "classification": 0.0}
    total = future.new_zeros(())
    for layer in output["layers"]:
        nll = gmm_nll(layer["mean"][rows, pos], layer["log_std"][rows, pos], layer["rho"][rows, pos], future,
                      future_mask)  # fmt: skip
        vl1 = _masked_mean((layer["vel"][rows, pos] - vel).abs().sum(-1), vel_mask)
        ce = F.cross_entropy(layer["logits"], pos)
        total = total + nll + weights.velocity * vl1 + weights.classification * ce
        parts["nll"] += float(nll.detach())
        parts["velocity"] += float(vl1.detach())
        parts["classification"] += float(ce.detach())
    dense = output["dense"]
    dense_loss = _masked_mean((dense[..., :2] - future).abs().sum(-1), future_mask) + weights.velocity * _masked_mean(
        (dense[..., 2:] - vel).abs().sum(-1), vel_mask
    )
    total = total + weights.dense * dense_loss
    parts["dense"] = float(dense_loss.detach())
    parts["total"] = float(total.detach())
    return total, parts
