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


def test_batch_equals_one_profile_at_a_time():
    from ulscal.laser.noise import stripe_noise_px

    rng = np.random.default_rng(4)
    U = 300 + np.cumsum(rng.normal(0, 0.03, (20, 300)), axis=1) + rng.normal(0, 0.15, (20, 300))
    V = np.ones((20, 300), dtype=bool)
    V[:, 100:120] = False               # a gap in the line
    V[7, 200:] = False
    V[3] = False                      # an empty profile
    V[4, 10:] = False                 # too few rows for a local estimate
    batch = stripe_noise_px(U, V)
    one = np.array([stripe_noise_px(U[i], V[i]) for i in range(20)])
    assert batch.shape == (20, 300) and np.array_equal(batch == 0, ~V)
    rest = np.arange(20) != 4
    assert np.allclose(batch[rest], one[rest], rtol=0, atol=1e-15)
    assert np.median(batch[V]) == pytest.approx(0.15, rel=0.15)
    # the short profile: alone it only gets the floor; in a batch, the batch's median
    assert np.all(one[4][V[4]] == 0.01)
    assert np.allclose(batch[4][V[4]], np.median([np.median(batch[i][V[i]]) for i in range(20) if i not in (3, 4)]))
