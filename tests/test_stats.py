import numpy as np
import pytest
from scipy import stats as sps

from cbfrl import stats


@pytest.mark.parametrize("seed", range(5))
def test_welch_interval_is_scipys_unequal_variance_t_interval(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(1.0, 2.0, size=rng.integers(2, 12))
    b = rng.normal(0.0, 0.5, size=rng.integers(2, 12))
    ours = stats.welch_interval(a, b)
    ref = sps.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert ours.difference == pytest.approx(a.mean() - b.mean(), rel=1e-12)
    assert (ours.low, ours.high) == pytest.approx((ref.low, ref.high), rel=1e-9)


def test_the_verdict_claims_an_ordering_only_where_the_interval_excludes_zero():
    low = [10.0, 11.0, 12.0, 10.5]
    assert stats.verdict(stats.welch_interval([20.0, 21.0, 22.0], low)) == "above"
    assert stats.verdict(stats.welch_interval(low, [20.0, 21.0, 22.0])) == "below"
    assert stats.verdict(stats.welch_interval([10.0, 30.0, 0.0], low)) == "not distinguishable"
    assert stats.welch_interval([1.0, 1.0], [1.0, 1.0]) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "a, b, level, message",
    [
        ([1.0], [1.0, 2.0], 0.95, "≥ 2 values"),
        ([1.0, np.nan], [1.0, 2.0], 0.95, "finite"),
        ([1.0, 2.0], [1.0, 2.0], 1.0, "level"),
    ],
)
def test_welch_interval_refuses_bad_samples(a, b, level, message):
    with pytest.raises(ValueError, match=message):
        stats.welch_interval(a, b, level)
