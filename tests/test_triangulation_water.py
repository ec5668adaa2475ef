r"""Acceptance 4: the error of assuming the wrong water.

Truth: sea water at 0 °C, 35 PSU; assumed: fresh water at 20 °C (`ulscal.optics.water.Water`,
Quan & Fry at 532 nm: n = 1.34299 vs 1.33504, Δn/n = −0.59 %). The same noise-free detections
(the simulator's true stripe columns) are reconstructed with both indices.

Independent prediction (first order in Δn, from the simulator's own forward tracing, not from
the reconstruction): a flat port keeps the exit point of a ray and its angle in the glass, so by
Snell's invariant ``n sin θ_w`` the ray in water only turns, ``sin θ'_w = (n_t / n_a) sin θ_w``
about the port normal, for the camera ray and for the laser's fan ray alike. Turning the camera
ray by ``δd`` moves its crossing with the fan (tangent plane normal ``ν``) by
``s_c (δd − d (ν·δd)/(ν·d))``; turning the fan ray through the point by ``δe`` moves the fan by
``s_l (ν·δe)`` along ``ν``, and the crossing by ``d s_l (ν·δe)/(ν·d)``.

Pattern: on `uls100` both ports face the same way; for small angles the two turns then scale
every ray's tangent by ``n_t / n_a`` and the triangulated point keeps x and y and moves in depth
by the factor ``n_a / n_t``: a scale-like error, a relative range error of ``Δn/n`` (up to
``1/cos² θ_w`` ≈ 1.25 × that at the edge of the field). On `wide` the laser window faces along
the laser's own centre ray, tilted 17° to the camera, and lies in the fan plane, so the fan does
not move at all and only the camera rays turn: the range error vanishes near 1 m, where the
stripe crosses the optical axis (the camera ray meets its port square on), and changes sign
across it; what is left there is a slide of ≈ 1 mm along the stripe, the rays of rows far from
the centre turning vertically within the unchanged fan plane.
"""

import json

import numpy as np
import pytest

from ulscal.geometry.transforms import apply_directions, apply_points, invert
from ulscal.optics.water import Water
from ulscal.scanner.assemble import ScannerModel
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner
from ulscal.sim.trace import trace_out_through_port

TRUTH, ASSUMED = Water(0.0, 35.0), Water(20.0, 0.0)


def _turn(d, normal, k):
    """Water directions re-refracted with the index ratio k = n_true / n_assumed (Snell's invariant)."""
    dn = d @ normal
    dt = d - dn[:, None] * normal
    return k * dt + np.sqrt(1.0 - k * k * np.sum(dt * dt, axis=1))[:, None] * normal


def predicted_shift(vs, T_cam_laser, p_cam, k):
    """First-order shift (N, 3) of true points ``p_cam`` reconstructed with the other index."""
    # camera ray through the point: the simulator's exact forward projection and its own tracer
    v_air, _ = vs.cam_port.forward_project(p_cam)
    o, d, _, _ = trace_out_through_port(vs.cam_port, np.zeros_like(v_air), v_air)
    s_c = np.linalg.norm(p_cam - o, axis=1)
    dd = _turn(d, vs.cam_port.normal_cam, k) - d
    # fan ray through the point (laser frame), and the fan's tangent plane there
    p_l = apply_points(invert(T_cam_laser), p_cam)
    v_l, _ = vs.window.forward_project(p_l)
    a, e, _, _ = trace_out_through_port(vs.window, np.zeros_like(v_l), v_l)
    s_l = np.linalg.norm(p_l - a, axis=1)
    de = apply_directions(T_cam_laser, _turn(e, vs.window.normal_cam, k) - e)
    phi, h = np.arctan2(v_l[:, 0], v_l[:, 2]), 1e-6

    def fan_ray(ph):
        v = np.column_stack([np.sin(ph), np.zeros_like(ph), np.cos(ph)])
        return trace_out_through_port(vs.window, np.zeros_like(v), v)[:2]

    (a1, e1), (a0, e0) = fan_ray(phi + h), fan_ray(phi - h)
    nu = apply_directions(T_cam_laser, np.cross(e, (a1 - a0 + s_l[:, None] * (e1 - e0)) / (2 * h)))
    nu /= np.linalg.norm(nu, axis=1, keepdims=True)
    den = np.sum(d * nu, axis=1)
    return (s_c[:, None] * (dd - d * (np.sum(dd * nu, axis=1) / den)[:, None])
            + d * (s_l * np.sum(de * nu, axis=1) / den)[:, None])


@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_fresh_water_assumed_in_cold_sea_water(name):
    dev = load_device(name)
    lam = dev.laser.wavelength_nm
    n_t, n_a = float(TRUTH.refractive_index(lam)), float(ASSUMED.refractive_index(lam))
    rel_dn = (n_a - n_t) / n_t
    right, wrong = ScannerModel.from_device(dev, n_t), ScannerModel.from_device(dev, n_a)
    rows, mean_rel = [], {}
    for dist in (0.5, 1.0, 2.0):
        vs = VirtualScanner(dev, Scene.wall(dist, size_m=10.0), water=TRUTH, backscatter=False)
        assert vs.n_water == pytest.approx(n_t, abs=1e-12)
        gt = vs.render(0, 1, noise=False).gt
        assert gt.rows.size > 500
        q = np.column_stack([gt.u_px, gt.rows.astype(float)])
        p_r, t_r, _, ok_r = right.triangulate(q)
        p_w, t_w, _, ok_w = wrong.triangulate(q)
        assert ok_r.all() and ok_w.all()
        assert np.max(np.linalg.norm(p_r - gt.p_cam, axis=1)) < 3e-8          # right water: exact
        e = p_w - gt.p_cam
        e_pred = predicted_shift(vs, dev.T_cam_laser, gt.p_cam, n_t / n_a)
        rms_pred = float(np.sqrt(np.mean(np.sum(e_pred**2, axis=1))))
        miss = np.linalg.norm(e - e_pred, axis=1)
        rel_range = (t_w - t_r) / t_r                                          # along the ray in water
        rng_m = np.linalg.norm(gt.p_cam, axis=1)
        mean_rel[dist] = float(np.mean(rel_range))
        rows.append({"distance_m": dist, "points": int(gt.rows.size),
                     "mean_error_mm": round(1e3 * float(np.mean(np.linalg.norm(e, axis=1))), 3),
                     "max_error_mm": round(1e3 * float(np.max(np.linalg.norm(e, axis=1))), 3),
                     "mean_error_pct_of_range": round(100 * float(np.mean(np.linalg.norm(e, axis=1) / rng_m)), 3),
                     "mean_depth_error_mm": round(1e3 * float(np.mean(e[:, 2])), 3),
                     "rms_lateral_error_mm": round(1e3 * float(np.sqrt(np.mean(e[:, 0]**2 + e[:, 1]**2))), 3),
                     "relative_range_error_pct": [round(100 * float(rel_range.min()), 3), round(100 * float(rel_range.max()), 3)],
                     "predicted_rms_mm": round(1e3 * rms_pred, 3), "max_miss_of_prediction_mm": round(1e3 * float(miss.max()), 4)})
        # the first-order prediction holds to second order (Δn/n ≈ 0.6 %)
        assert np.all(miss <= 0.03 * rms_pred + 2e-6), (dist, miss.max(), rms_pred)
        # of order Δn/n everywhere
        assert np.all(np.abs(rel_range) <= 1.5 * abs(rel_dn))
        if name == "uls100":
            # scale-like: a depth scaling by n_a/n_t, relative range error Δn/n … 1.25 Δn/n, x, y kept
            assert np.all((rel_range / rel_dn >= 1.0) & (rel_range / rel_dn <= 1.25))
            assert np.all(np.hypot(e[:, 0], e[:, 1]) <= 0.02 * np.linalg.norm(e, axis=1))
    print("\n" + json.dumps({"device": name, "n_true": round(n_t, 6), "n_assumed": round(n_a, 6),
                             "dn_over_n_pct": round(100 * rel_dn, 3), "by_distance": rows}))
    if name == "wide":
        # not scale-like: it changes sign across ≈ 1 m, where both rays meet their ports square on
        assert mean_rel[0.5] < 0 < mean_rel[2.0]
        assert abs(mean_rel[1.0]) < 0.2 * abs(rel_dn)
