"""check_action: the compiled one-pass value check agrees with the numpy checks that name the error."""

from __future__ import annotations

import numpy as np
import pytest

from v4c_env.env import actions
from v4c_env.env.config import EnvConfig


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_check_fails_exactly_when_a_numpy_check_does(seed):
    config = EnvConfig(max_tracks=8, num_modes=3, top_k=1)
    rng = np.random.default_rng(seed)
    bound = config.trajectory_bound_m
    for _ in range(300):
        traj = rng.uniform(-bound, bound, (8, 3, 6, 2))
        scores = rng.uniform(0, 1, (8, 3))
        live = int(rng.integers(0, 9))
        for _ in range(int(rng.integers(0, 2))):  # one corruption, or none
            slot, kind = int(rng.integers(8)), int(rng.integers(7))
            if kind == 0:
                traj[slot, 0, 0, 0] = rng.choice([np.nan, np.inf, bound * 1.01, -bound * 1.01, bound, -bound])
            elif kind == 1:
                scores[slot, 1] = rng.choice([np.nan, -np.inf, 1 + 2e-6, 1 + 1e-7, -1e-9, -0.0])
            else:
                scores[slot] = 0.0
        ok = actions._values_ok(traj.reshape(8, -1), scores, float(bound), live)
        if ok:
            assert actions.check_action(config, {"trajectories": traj, "scores": scores}, live)[0] is not traj
        else:
            with pytest.raises(ValueError, match="action"):
                actions._raise_value_error(config, traj, scores, live)
