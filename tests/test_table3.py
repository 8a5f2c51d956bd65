"""The paper's Table 3 as a simulation study: both AM-GYRO V02 axes at 1 kHz for 6 h 40 min."""

import jax
import numpy as np
import pytest

import fitting
import gyrojax as gj
from fitting._report import covers
from gyrojax import _paper


@pytest.mark.slow
def test_table3_truth_inside_the_fitted_intervals():
    params = _paper.am_gyro_v02("deg/s")
    n = int(_paper.PAPER_DURATION * _paper.SAMPLE_RATE)
    x = np.asarray(gj.simulate(jax.random.key(0), params, _paper.SAMPLE_RATE, n))
    allan = gj.allan_variance(x, _paper.SAMPLE_RATE)
    del x
    # the paper's three-term model, every term fitted
    fits = fitting.fit_allan(allan, terms=("N", "B", "K"), select=False)
    for axis, fit in zip(_paper.AXES, fits):
        inside = covers(fit, _paper.TABLE3_DATASHEET[axis], "deg/s")
        assert all(inside.values()), (axis, inside, fit.to_datasheet("deg/s"))
    # automatic selection keeps ARW and bias instability on both axes
    for fit in fitting.fit_allan(allan):
        assert {"N", "B"} <= set(fit.terms)
