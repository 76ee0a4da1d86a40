import math

import pytest

from sdp.sim.stats import wilson_interval


def test_wilson_matches_known_values():
    # reference values from the closed form (e.g. statsmodels proportion_confint(method="wilson"))
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.2366, abs=1e-4)
    assert high == pytest.approx(0.7634, abs=1e-4)
    low, high = wilson_interval(48, 50)
    assert low == pytest.approx(0.8654, abs=1e-4)
    assert high == pytest.approx(0.9890, abs=1e-4)


def test_wilson_edges_stay_inside_unit_interval():
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    assert wilson_interval(10, 10) == (pytest.approx(0.7225, abs=1e-4), 1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_narrows_with_more_episodes_and_wider_z():
    small = wilson_interval(9, 10)
    big = wilson_interval(90, 100)
    assert big[1] - big[0] < small[1] - small[0]
    wide = wilson_interval(9, 10, z=2.58)
    assert wide[0] < small[0] and wide[1] >= small[1]
    assert all(math.isfinite(x) for x in wide)


@pytest.mark.parametrize("args", [(3, 2), (-1, 4), (1, -1)])
def test_wilson_rejects_impossible_counts(args):
    with pytest.raises(ValueError):
        wilson_interval(*args)
