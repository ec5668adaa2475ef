"""The phases of `ulscal.calib.head.calibrate_head`, one by one, on simulated scans with a known
as-built head (exact forward projections through the camera port, `test_calib_head`'s helpers)
or on synthetic data with a known answer. Every random draw is seeded."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from test_calib_head import exact_observations, true_device, truth
from ulscal.calib.head import (HeadCalibrationError, HeadObservation, _corner_rays, _CornerRays, _covariance,
                               _derived, _initial_head_poses, _initial_model, _refine, _scan_positions,
                               _select_views, _view_figures, _whitening, load_head_fixture,
                               plan_head_scan, zero_offset_deg_from)
from ulscal.camera.refractive import RefractiveCamera
from ulscal.geometry.transforms import R_from_rotvec, invert, rotvec_from_R
from ulscal.scanner.device import load_device
from ulscal.scanner.kinematics import HeadKinematics


@pytest.fixture(scope="module")
def scan():
    """A noise-free scan of the uls100 fixture by an as-built device, and what the phases need."""
    nom, fx, dev = load_device("uls100"), load_head_fixture("uls100"), true_device("uls100", 3)
    steps, dirs = plan_head_scan(nom, fx)
    P = fx.target.corners_board()
    obs = _select_views(exact_observations(dev, fx, steps, dirs), P.shape[0], 6)[0]     # checked, as the phases take them
    rcam = RefractiveCamera(nom.camera, nom.camera_port_model(1.0))
    T_bh = HeadKinematics.from_head_spec(dev.head).T_body_head_at_step(steps, dirs)
    T_cb = invert(T_bh @ dev.T_head_cam) @ fx.T_body_board
    return {"nom": nom, "fx": fx, "dev": dev, "steps": steps, "dirs": dirs, "obs": obs, "rcam": rcam, "P": P,
            "T_bh": T_bh, "T_cb": T_cb, "ang_nom": steps * nom.head.step_deg, "rays": _corner_rays(obs, P, rcam, 6)}


def true_model(S, estimate_step_scale=False, backlash_deg=None):
    """`_initial_model` from the true head poses (it recovers the true head, test below)."""
    return _initial_model(S["T_bh"], S["ang_nom"], S["dirs"], backlash_deg, estimate_step_scale,
                          S["dev"].T_head_cam, S["fx"].T_body_board)


def true_points(S, rays):
    """The board corners of ``rays`` in the camera frame, from the true board poses."""
    T = S["T_cb"][rays.view_of]
    return np.einsum("mij,mj->mi", T[:, :3, :3], rays.P_board) + T[:, :3, 3]


# ----------------------------------------------------------------------------- views
def test_select_views_keeps_the_views_with_enough_corners(scan):
    obs = scan["obs"]
    n = scan["P"].shape[0]
    few = np.zeros(n, bool)
    few[:5] = True
    given = [HeadObservation(obs[0].step, obs[0].direction, None, None, "lost"),
             HeadObservation(obs[1].step, obs[1].direction, obs[1].corners_px, few, "few")] + obs[2:]
    used, rejected = _select_views(given, n, 6)
    assert [o.name for o in used] == [o.name for o in obs[2:]]
    assert rejected == {"lost": "board not found", "few": "only 5 valid corners (< 6)"}
    assert all(o.visible.all() for o in used)
    with pytest.raises(HeadCalibrationError, match="only 2 head position") as e:
        _select_views(given[:4], n, 6)
    assert "lost" in str(e.value) and "few" in str(e.value)


def test_scan_positions_and_what_they_cannot_determine(scan):
    obs, step_deg = scan["obs"], scan["nom"].head.step_deg
    steps, dirs, ang = _scan_positions(obs, step_deg, 5.0, False, True)
    assert steps.tolist() == scan["steps"].tolist() and dirs.tolist() == scan["dirs"].tolist()
    assert steps.dtype == dirs.dtype == np.int64 and np.array_equal(ang, steps * step_deg)
    with pytest.raises(HeadCalibrationError, match="spans only"):
        _scan_positions(obs, step_deg, 1e3, False, False)
    at_one = [o for o in obs if o.step == obs[0].step]
    with pytest.raises(HeadCalibrationError, match="one step"):
        _scan_positions(at_one, step_deg, 0.0, False, False)
    up = [o for o in obs if o.direction == 1]
    with pytest.raises(HeadCalibrationError, match="backlash is not observable"):
        _scan_positions(up, step_deg, 5.0, False, False)
    assert _scan_positions(up, step_deg, 5.0, True, False)[0].size == len(up)       # β given: fine
    two = [o for o in obs if o.step in (obs[0].step, obs[-2].step)]
    with pytest.raises(HeadCalibrationError, match="3 distinct steps"):
        _scan_positions(two, step_deg, 5.0, False, True)


# ----------------------------------------------------------------------------- method step 1: rays
def test_corner_rays_pass_through_the_true_corners(scan):
    """Back-projection through the port, air outside: every true corner lies on its ray."""
    rays = scan["rays"]
    n = scan["P"].shape[0]
    assert rays.q_px.shape == (len(scan["obs"]) * n, 2) and np.all(np.bincount(rays.view_of) == n)
    w = true_points(scan, rays) - rays.o
    assert np.all(np.sum(w * rays.d, axis=-1) > 0.3)                           # in front, ≥ 0.3 m away
    perp = w - np.sum(w * rays.d, axis=-1)[:, None] * rays.d
    assert np.linalg.norm(perp, axis=-1).max() < 1e-12
    assert np.allclose(np.linalg.norm(rays.d, axis=-1), 1.0, atol=1e-12)
    # invisible corners are left out, per view
    vis = np.ones(n, bool)
    vis[::2] = False
    part = [HeadObservation(o.step, o.direction, o.corners_px, vis, o.name) for o in scan["obs"]]
    r2 = _corner_rays(part, scan["P"], scan["rcam"], 6)
    assert np.array_equal(r2.P_board, np.concatenate([scan["P"][vis]] * len(part)))
    with pytest.raises(HeadCalibrationError, match="back-projected"):
        _corner_rays(part, scan["P"], scan["rcam"], n)


# ----------------------------------------------------------------------------- method step 2: initialisation
def test_initial_head_poses_near_the_true_ones(scan):
    """PnP ignores the port (a lateral shift of every ray): the head poses come out within 1° and
    1 cm of the true ones; a view with its corners reversed is refused by name."""
    S = scan
    kin_nom = HeadKinematics.from_head_spec(S["nom"].head)
    args = (S["nom"].T_head_cam, S["fx"].T_body_board, S["steps"], S["dirs"], 10.0)
    T_bh = _initial_head_poses(S["obs"], S["rays"], kin_nom, *args)
    dR = T_bh[:, :3, :3] @ np.swapaxes(S["T_bh"][:, :3, :3], 1, 2)
    assert np.degrees(np.linalg.norm(rotvec_from_R(dR), axis=-1)).max() < 1.0
    assert np.abs(T_bh[:, :3, 3] - S["T_bh"][:, :3, 3]).max() < 0.01
    o = S["obs"][2]
    bad = S["obs"][:2] + [HeadObservation(o.step, o.direction, o.corners_px[::-1].copy(), o.visible, "flipped")] + S["obs"][3:]
    with pytest.raises(HeadCalibrationError, match="flipped"):
        _initial_head_poses(bad, _corner_rays(bad, S["P"], S["rcam"], 6), kin_nom, *args)


@pytest.mark.parametrize("estimate_step_scale", [False, True])
def test_initial_model_recovers_the_head_from_exact_poses(scan, estimate_step_scale):
    """From the exact head poses the closed-form initialisation is the as-built head itself."""
    tr = truth(scan["dev"])
    m = true_model(scan, estimate_step_scale)
    assert np.abs(m.a0 - tr["axis"]).max() < 1e-12 and np.abs(m.c0 - tr["point"]).max() < 1e-12
    assert m.beta0 == pytest.approx(tr["backlash_deg"], abs=1e-12) and m.k0 == pytest.approx(1.0, abs=1e-12)
    assert np.abs(m.R0 - tr["T_step0"][:3, :3]).max() < 1e-12 and np.abs(m.t0 - tr["T_step0"][:3, 3]).max() < 1e-12
    assert abs(m.a0 @ m.u1) < 1e-15 and abs(m.a0 @ m.u2) < 1e-15
    assert m.n_par == 11 + estimate_step_scale and m.i_beta == 10 and m.i_k == (11 if estimate_step_scale else None)
    fixed = true_model(scan, estimate_step_scale, backlash_deg=0.1)
    assert fixed.beta0 == 0.1 and fixed.i_beta is None and fixed.n_par == 10 + estimate_step_scale


# ----------------------------------------------------------------------------- method step 3: whitening, model, refinement
def test_whitening_gives_pixels(scan):
    """A point on the ray of the pixel q + δ, at the corner's range, has the whitened residual δ."""
    S, rays = scan, scan["rays"]
    E, W = _whitening(rays, S["rcam"], S["T_cb"])
    assert np.abs(np.einsum("mkj,mj->mk", E, rays.d)).max() < 1e-15
    p = true_points(S, rays)
    for dq in ([0.3, -0.2], [-0.1, 0.25]):
        o2, d2, ok = S["rcam"].pixel_to_water_ray(rays.q_px + np.asarray(dq))
        assert ok.all()
        X = o2 + (np.sum((p - o2) * rays.d, axis=-1) / np.sum(d2 * rays.d, axis=-1))[:, None] * d2
        w = X - rays.o
        g = np.einsum("mkj,mj->mk", E, w) / np.sum(w * rays.d, axis=-1)[:, None]
        assert np.abs(np.einsum("mij,mj->mi", W, g) - dq).max() < 1e-3


def test_model_residuals_vanish_at_the_truth(scan):
    S, rays = scan, scan["rays"]
    m = true_model(S)
    E, W = _whitening(rays, S["rcam"], S["T_cb"])
    x0 = np.zeros(m.n_par)
    assert np.abs(m.model_points(x0, rays) - true_points(S, rays)).max() < 1e-12
    assert np.abs(m.residuals(x0, rays, E, W)).max() < 1e-9
    x = x0.copy()
    x[m.i_beta] = 0.1                                           # 0.1° more backlash: the views move
    assert np.abs(m.residuals(x, rays, E, W)).max() > 0.3


def test_refine_converges_to_the_truth_from_a_perturbed_start(scan):
    S, rays = scan, scan["rays"]
    tr = truth(S["dev"])
    m0 = true_model(S)
    tilt = R_from_rotvec(np.radians(0.3) * m0.u1)
    start = type(m0)(**{**m0.__dict__, "R0": R_from_rotvec(np.radians([0.2, -0.1, 0.1])) @ m0.R0,
                        "t0": m0.t0 + 0.002, "a0": tilt @ m0.a0, "u1": tilt @ m0.u1, "u2": tilt @ m0.u2,
                        "beta0": m0.beta0 + 0.05})
    E, W = _whitening(rays, S["rcam"], S["T_cb"])
    res = _refine(start, rays, E, W, 200)
    R0x, t0x, a, c, beta, k = start.unpack(res.x)
    assert np.abs(res.fun).max() < 1e-8
    assert np.abs(a - tr["axis"]).max() < 1e-10 and abs(beta - tr["backlash_deg"]) < 1e-9
    assert np.abs(c - (a @ c) * a - tr["point"]).max() < 1e-9 and np.abs(t0x - tr["T_step0"][:3, 3]).max() < 1e-9
    with pytest.raises(HeadCalibrationError, match="did not converge"):
        _refine(start, rays, E, W, 1)


# ----------------------------------------------------------------------------- method step 4: uncertainty
def synthetic_rays(n_views, n_corners, rng):
    """Corners of a 2-D grid seen in ``n_views`` views (only views and board positions matter)."""
    g = np.stack(np.meshgrid(np.linspace(0, 0.2, n_corners), [0.0, 0.1]), -1).reshape(-1, 2)
    M = n_views * g.shape[0]
    P = np.column_stack([np.tile(g, (n_views, 1)), np.zeros(M)])
    z = np.zeros((M, 3))
    return _CornerRays(np.repeat(np.arange(n_views), g.shape[0]), P, np.zeros((M, 2)), z, z, np.zeros((M, 2)))


def test_covariance_of_a_linear_fit(rng=np.random.default_rng(7)):
    """Residuals of a linear least-squares fit with a known error model: the independent model is
    s² (JᵀJ)⁻¹ with s² = RSS/(m − n); the view model finds the variance of a shift shared by the
    corners of a view (two views at every step, as in a scan)."""
    V, sig0, sigv = 240, 0.05, 0.03
    rays = synthetic_rays(V, 6, rng)
    steps = np.repeat(np.arange(V // 2), 2)
    m = 2 * rays.view_of.size
    J = rng.normal(size=(m, 11))
    J[:, 0] = np.arange(m) % 2 == 0                            # parameter 0: a shift of every u
    e = rng.normal(0.0, sig0, m) + np.repeat(rng.normal(0.0, sigv, (V, 2))[rays.view_of], 1, axis=0).ravel()
    r = e - J @ np.linalg.lstsq(J, e, rcond=None)[0]
    cov, dof, s2, s2v, s2l, s2q = _covariance(J, r, "independent", rays, steps, V)
    assert dof == m - 11 and s2 == pytest.approx(float(r @ r) / dof, rel=1e-12)
    assert np.allclose(cov, s2 * np.linalg.inv(J.T @ J), rtol=1e-9, atol=0) and s2v == s2l == s2q == 0.0
    cov_v, _, s2_0, s2v, s2l, s2q = _covariance(J, r, "view", rays, steps, V)
    assert s2_0 == pytest.approx(sig0 ** 2, rel=0.1) and s2v == pytest.approx(sigv ** 2, rel=0.3)
    assert s2l < 0.2 * sigv ** 2 and s2q < 0.2 * sigv ** 2
    # the shared shift is not averaged down over the 12 corners of a view: the u shift's variance
    # grows by ≈ (σ0² + 12 σv²) / (σ0² + σv²) ≈ 3.9 over the independent model's
    assert np.allclose(cov_v, cov_v.T, rtol=1e-10, atol=0) and np.all(np.linalg.eigvalsh(cov_v) > 0)
    assert 2.5 < cov_v[0, 0] / cov[0, 0] < 6.0
    with pytest.raises(HeadCalibrationError, match="not enough corners"):
        _covariance(J[:11], r[:11], "independent", rays, steps, V)
    with pytest.raises(HeadCalibrationError, match="does not determine"):
        _covariance(np.column_stack([J, J[:, :1]]), r, "independent", rays, steps, V)


def test_derived_quantities_and_their_propagation(scan, rng=np.random.default_rng(8)):
    """At the solution: the axis is a unit vector, its point ⟂ it, θ0 per `zero_offset_deg_from`, the
    step-0 rotation vector 0; t_step0 is a parameter itself, so its covariance block is cov_x's."""
    m = true_model(scan)
    x = rng.normal(0.0, 1e-4, m.n_par)
    A = rng.normal(size=(m.n_par, m.n_par))
    cov_x = A @ A.T * 1e-8
    R_design = np.asarray(scan["nom"].head.T_body_head0)[:3, :3]
    f0, cov_d, sd = _derived(m, x, cov_x, R_design)
    R0x, t0x, a, c, beta, k = m.unpack(x)
    assert np.linalg.norm(f0[0:3]) == pytest.approx(1.0, abs=1e-15) and abs(f0[0:3] @ f0[3:6]) < 1e-15
    assert f0[6] == zero_offset_deg_from(a, R_design, R0x) and f0[7] == beta and f0[8] == k
    assert np.abs(f0[9:12]).max() < 1e-15 and np.array_equal(f0[12:15], t0x)
    assert np.allclose(cov_d[12:15, 12:15], cov_x[3:6, 3:6], rtol=1e-6, atol=0)
    assert np.array_equal(sd, np.sqrt(np.maximum(np.diag(cov_d), 0.0)))
    assert np.all(cov_d[8] == 0.0)                               # k not estimated: no variance


def test_view_figures(scan):
    """Per-view RMS of known residuals; a view beyond the limit is named."""
    S, rays = scan, scan["rays"]
    m = true_model(S)
    x = np.zeros(m.n_par)
    r = np.where(np.arange(2 * rays.view_of.size) % 2 == 0, 0.03, -0.04)   # u, v of every corner
    per_view, dist = _view_figures(m, x, rays, r, S["obs"], 0.5)
    assert dist.max() < 1e-12 and len(per_view) == len(S["obs"])
    v = per_view[1]
    assert (v["name"], v["step"], v["direction"], v["n_corners"]) == (S["obs"][1].name, S["obs"][1].step,
                                                                      S["obs"][1].direction, S["P"].shape[0])
    assert v["rms_px"] == pytest.approx(math.sqrt((0.03 ** 2 + 0.04 ** 2) / 2)) and v["max_px"] == pytest.approx(0.05)
    r_bad = r.reshape(-1, 2).copy()
    r_bad[rays.view_of == 4] *= 30.0
    with pytest.raises(HeadCalibrationError, match=re.escape(S["obs"][4].name)):
        _view_figures(m, x, rays, r_bad.ravel(), S["obs"], 0.5)
