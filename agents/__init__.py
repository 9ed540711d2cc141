"""Learned forecasters trained against V4CForecast-v0 (the MTR-style model and its finetuning).

`agents.mtr.MTRPolicy` follows the interface of `baselines.forecasters` (`predict(obs) -> action` on
the environment's Dict spaces), trains on the `info["targets"]` of one of the four matching
strategies, and adds `learn`, `save` and `load`. `agents/train_mtr.py` pretrains it on oracle
perception, finetunes it on imperfect perception and compares it with constant velocity.
"""
