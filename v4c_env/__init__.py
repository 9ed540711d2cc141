"""V4C: the modular end-to-end forecasting pipeline of Valeo4Cast as a Gymnasium environment.

Importing the package registers `V4CForecast-v0` (idempotently), so `gym.make("V4CForecast-v0")`
works after `import v4c_env`, and `gym.make("v4c_env:V4CForecast-v0")` works in a fresh process.
"""

import gymnasium as gym

__version__ = "0.1.0"

ENV_IDS = ("V4CForecast-v0",)

if "V4CForecast-v0" not in gym.registry:
    gym.register(id="V4CForecast-v0", entry_point="v4c_env.env:V4CForecastEnv")
