"""The MTR-style forecaster of Valeo4Cast at CPU size: intention points, model, losses,
post-processing and the `MTRPolicy` that trains on V4CForecast-v0 rollouts."""

from agents.mtr.model import MTRConfig, MTRModel
from agents.mtr.policy import MTRPolicy

__all__ = ["MTRConfig", "MTRModel", "MTRPolicy"]
