"""V4C: the modular end-to-end forecasting pipeline of Valeo4Cast as a Gymnasium environment."""

__version__ = "0.1.0"
