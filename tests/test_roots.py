"""Illinois root finding (vectorised)."""

import numpy as np

from ulscal.geometry.roots import illinois_point, illinois_update


def test_converges_on_a_mix_of_functions():
    targets = np.array([0.3, 1.7, 2.9, 0.01])
    f = lambda x: np.exp(x) - np.exp(targets)      # noqa: E731  increasing, convex: plain regula falsi stalls
    a, b = np.zeros(4), np.full(4, 3.0)
    fa, fb = f(a), f(b)
    side = np.zeros(4)
    for _ in range(60):
        x = illinois_point(a, b, fa, fb)
        fx = f(x)
        a, b, fa, fb, side = illinois_update(a, b, fa, fb, x, fx, side)
    np.testing.assert_allclose(x, targets, atol=1e-12)
    assert np.all(np.sign(fa) != np.sign(fb)) or np.all(np.abs(fx) < 1e-12)
