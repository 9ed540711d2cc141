"""numpy's summation order, compiled: equal to np.add.reduce and np.mean bit for bit."""

import numpy as np
import pytest

from v4c_env import summation


@pytest.mark.parametrize("scale", [1.0, 1e8])
def test_pairwise_sum_is_numpys_sum(scale):
    """The AP and ADE means rest on the kernels summing as np.add.reduce (hence np.mean) does."""
    rng = np.random.default_rng(1)
    for n in [*range(0, 140), 255, 256, 257, 1000, 4099]:
        a = rng.normal(size=n) * rng.choice([scale, 1.0, 1e-8], size=n)
        assert summation.pairwise_sum(a, 0, n) == np.add.reduce(a)
        if n:
            assert summation.pairwise_sum(a, 0, n) / n == np.mean(a)
    b = rng.normal(size=300)
    assert summation.pairwise_sum(b, 17, 150) == np.add.reduce(b[17:167])
