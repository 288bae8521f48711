"""OSPA: the multi-target distance the accuracy benchmark reports."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bench.accuracy import ospa

points = arrays(np.float64, st.tuples(st.integers(0, 6), st.just(2)), elements=st.floats(-50, 50))


def test_known_values() -> None:
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert ospa(a, a) == 0.0
    assert ospa(a, a + np.array([3.0, 4.0])) == pytest.approx(5.0)
    # one target missed: the cut-off c for it, averaged over the larger set
    assert ospa(a, a[:1], c=10.0, p=2) == pytest.approx(np.sqrt(100.0 / 2))
    assert ospa(np.empty((0, 2)), np.empty((0, 2))) == 0.0
    assert ospa(a, np.empty((0, 2)), c=7.0) == 7.0


@given(points, points)
def test_is_a_bounded_symmetric_distance(a: np.ndarray, b: np.ndarray) -> None:
    d = ospa(a, b, c=10.0)
    assert 0.0 <= d <= 10.0 + 1e-9
    assert d == pytest.approx(ospa(b, a, c=10.0))
    assert ospa(a, a, c=10.0) == pytest.approx(0.0, abs=1e-9)
