"""Stripe-centre noise estimated from the stripe's smoothness."""

import numpy as np
import pytest

from ulscal.laser.noise import stripe_noise_px


@pytest.mark.parametrize("sigma", [0.05, 0.1, 0.3])
def test_recovers_known_noise_on_a_curved_stripe(sigma):
    rng = np.random.default_rng(4)
    v = np.arange(582.0)
    u = 300 + 0.05 * v + 1e-4 * v**2 + sigma * rng.standard_normal(v.size)
    est = stripe_noise_px(u, np.ones(v.size, bool))
    assert np.median(est) == pytest.approx(sigma, rel=0.15)


def test_gaps_and_invalid_rows():
    rng = np.random.default_rng(5)
    u = 200 + 0.1 * rng.standard_normal(300)
    valid = np.ones(300, bool)
    valid[100:140] = False
    est = stripe_noise_px(u, valid)
    assert np.all(est[~valid] == 0) and np.all(est[valid] > 0)
    assert np.median(est[valid]) == pytest.approx(0.1, rel=0.2)
