"""Acceptance 5: a bidirectional scan of a plane with default noise, with and without backlash
compensation.

A wall 1 m away, facing the scanner; 8 head steps over ±35°, approached once in the +1 and once
in the −1 direction; stripes detected on laser-on minus laser-off frames; one plane fitted to the
points of each direction (`ulscal.geometry.fit.fit_plane`). The two planes are compared by

- the offset difference: the distance between them at the centroid of all points;
- the angle-equivalent at the sector edge: the angle between their normals times the largest
  in-plane distance of a point from that centroid (how far apart they are at the edge);
- the signed rotation about the head axis that takes the −1 plane onto the +1 plane.

The head reaches step s at ``θ = sΔ + θ₀ − dβ/2``; without compensation the −1 sweep is
reconstructed turned by −β/2 and the +1 sweep by +β/2 about the head axis, so the rotation from
the −1 plane to the +1 plane is +β (the backlash): a displacement of β × range, 3.5 mm at 1 m
for `uls100` (12′), 2.9 mm for `wide` (10′). With compensation it is 0.

Statistics: the 1-σ of every comparison follows from the fits' covariances. On `wide`
(0.24 mm per point) they are ≈ 0.02 mm, so "agree within 0.1 mm" is a ≥ 4σ statement. On
`uls100` (2.4 mm per point) 8 steps give σ ≈ 0.05 mm on the offset and ≈ 0.2 mm on the
angle-equivalent: 0.1 mm at the edge is not resolvable with so few points (it would take ~50
steps per direction), so there the compensated planes are checked to agree within 4σ, and the
backlash itself (12′ ± 0.45′) within 20 %.
"""

import json

import numpy as np
import pytest

from ulscal.geometry.fit import fit_plane
from ulscal.laser.peaks import detect_stripe
from ulscal.scanner.assemble import ScannerModel, assemble_scan
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner


def sweep(vs, steps, direction):
    out = []
    for k, s in enumerate(steps):
        seed = [k, direction + 2]
        f = vs.render(int(s), direction, rng=np.random.default_rng(seed))
        off = vs.render(int(s), direction, laser=False, rng=np.random.default_rng(seed + [1]))
        diff = f.image.astype(float) - off.image
        noise_dn = 1.4826 * np.median(np.abs(diff - np.median(diff)))
        p = detect_stripe(f.image, off.image, method="cog", threshold_dn=max(8.0, 10 * noise_dn))
        out.append((int(s), direction, p.u_px, p.valid))
    return out


def compare(fp, fm, n_p, n_m, points, axis):
    """Offset difference, angle-equivalent and signed rotation about ``axis`` (−1 → +1 plane),
    each with its 1-σ from the two fits."""
    c0 = points.mean(axis=0)
    rel = points - c0
    L = float(np.max(np.linalg.norm(rel - np.outer(rel @ fp.normal, fp.normal), axis=1)))
    tilt = float(np.arccos(min(1.0, abs(float(fp.normal @ fm.normal)))))
    rot = float(np.arctan2(np.cross(fm.normal, fp.normal) @ axis, fm.normal @ fp.normal))

    def var_offset(f, n):
        r = c0 - f.centroid
        return f.rms_m**2 * n / (n - 3) / n + r @ f.normal_cov @ r

    def var_rot(f):
        u = np.cross(axis, f.normal)
        u /= np.linalg.norm(u)
        return u @ f.normal_cov @ u

    off = float((c0 @ fp.normal - fp.offset_m) - (c0 @ fm.normal - fm.offset_m))
    return {"offset_mm": 1e3 * off, "offset_sigma_mm": 1e3 * np.sqrt(var_offset(fp, n_p) + var_offset(fm, n_m)),
            "edge_mm": 1e3 * tilt * L, "edge_sigma_mm": 1e3 * L * np.hypot(fp.normal_sigma_rad, fm.normal_sigma_rad),
            "edge_lever_m": L, "rotation_arcmin": np.degrees(rot) * 60,
            "rotation_sigma_arcmin": np.degrees(np.sqrt(var_rot(fp) + var_rot(fm))) * 60}


@pytest.mark.parametrize("name", ["wide", "uls100"])
def test_bidirectional_plane_scan_with_and_without_backlash_compensation(name):
    dev = load_device(name)
    vs = VirtualScanner(dev, Scene.wall(1.0, size_m=8.0))
    model = ScannerModel.from_device(dev, vs.n_water)
    kin = model.kinematics
    beta_arcmin = kin.backlash_deg * 60
    steps = np.array([kin.step_for_angle(a) for a in np.linspace(-35.0, 35.0, 8)])
    up, down = sweep(vs, steps, +1), sweep(vs, steps[::-1], -1)
    axis = kin.axis_body / np.linalg.norm(kin.axis_body)
    res = {}
    for comp in (True, False):
        cp = assemble_scan(model, up, compensate_backlash=comp)
        cm = assemble_scan(model, down, compensate_backlash=comp)
        fp, fm = fit_plane(cp.p_body), fit_plane(cm.p_body)
        assert fp and fm
        res[comp] = compare(fp, fm, cp.p_body.shape[0], cm.p_body.shape[0], np.vstack([cp.p_body, cm.p_body]), axis)
        res[comp]["points_per_direction"] = [cp.p_body.shape[0], cm.p_body.shape[0]]
        res[comp]["plane_rms_mm"] = 1e3 * fp.rms_m
    with_c, without = res[True], res[False]
    disp_mm = np.radians(without["rotation_arcmin"] / 60) * 1.0e3          # at 1 m
    print("\n" + json.dumps({"device": name, "backlash_arcmin": beta_arcmin,
                             "predicted_disagreement_at_1m_mm": round(np.radians(beta_arcmin / 60) * 1e3, 3),
                             "measured_disagreement_at_1m_mm": round(disp_mm, 3),
                             "compensated": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in with_c.items()},
                             "uncompensated": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in without.items()}}))
    assert min(with_c["points_per_direction"]) > 3000
    # without compensation the planes are turned against each other by +β about the head axis
    assert without["rotation_sigma_arcmin"] < 0.05 * beta_arcmin              # resolvable to 5 %
    assert 0.8 <= without["rotation_arcmin"] / beta_arcmin <= 1.2
    assert without["edge_mm"] > 2.0
    # with compensation they agree
    assert abs(with_c["rotation_arcmin"]) <= 4 * with_c["rotation_sigma_arcmin"]
    assert abs(with_c["rotation_arcmin"]) < 0.1 * beta_arcmin
    assert abs(with_c["offset_mm"]) <= 4 * with_c["offset_sigma_mm"]
    if name == "wide":
        assert with_c["offset_sigma_mm"] < 0.025 and with_c["edge_sigma_mm"] < 0.025
        assert abs(with_c["offset_mm"]) <= 0.1 and with_c["edge_mm"] <= 0.1
    else:
        assert with_c["edge_mm"] <= 4 * with_c["edge_sigma_mm"]
