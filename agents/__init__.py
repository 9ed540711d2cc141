"""Learned forecasters trained against V4CForecast-v0 (the MTR-style model and its finetuning).

Not built yet: the next stage of the pipeline. A forecaster here follows the interface of
`baselines.forecasters` (`predict(obs) -> action` on the environment's Dict spaces), trains on the
`info["targets"]` of one of the four matching strategies, and adds `learn`, `save` and `load`.
"""
