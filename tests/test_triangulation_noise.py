"""Acceptance 3: noise efficiency and honest σ at 1 m, and the naive model beside it.

Default noise (speckle, shot, read noise, backscatter), a wall at 1 m, three frames per device;
stripes detected by `detect_stripe` with laser-off subtraction. On the same detections:

- the *measured stripe noise* ``σ_u`` = RMS of (detected u − true u) (the simulator's truth);
- what that noise allows for the geometry: per point ``|∂p/∂u| σ_u`` through the exact model
  (RMS over the points), and DESIGN §2's closed form ``σ_Z ≈ Z² σ_θ / b`` with
  ``σ_θ = σ_u / (f n_water)``;
- the per-point error of the cloud against the true surface point, and the fraction of errors
  within the per-point 1-σ that `assemble_scan` reports (from the stripe's own smoothness, not
  from the truth);
- the naive model (`ulscal.scanner.naive.naive_triangulate`: pinhole with the in-air
  intrinsics, no port, dry laser plane) on the same detections.
"""

import json

import numpy as np
import pytest

from ulscal.laser.peaks import detect_stripe
from ulscal.scanner.assemble import ScannerModel, assemble_scan
from ulscal.scanner.device import load_device
from ulscal.scanner.naive import naive_triangulate
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner


def detect(vs, step, seed):
    """One laser-on and one laser-off frame at ``step``; the stripe detected on their difference."""
    f = vs.render(step, 1, rng=np.random.default_rng(seed))
    off = vs.render(step, 1, laser=False, rng=np.random.default_rng(1000 + seed))
    diff = f.image.astype(float) - off.image
    noise_dn = 1.4826 * np.median(np.abs(diff - np.median(diff)))
    return f, detect_stripe(f.image, off.image, method="cog", threshold_dn=max(8.0, 10 * noise_dn))


@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_noise_efficiency_honest_sigma_and_the_naive_model_at_1m(name):
    dev = load_device(name)
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=10.0, size_m=8.0))
    model = ScannerModel.from_device(dev, vs.n_water)
    frames, profiles = [], []
    for k, step in enumerate((-200, 0, 200)):
        f, p = detect(vs, step, k)
        on_truth = np.zeros_like(p.valid)
        on_truth[f.gt.rows] = True                   # rows the stripe really crosses (no spurious peaks)
        profiles.append((step, 1, p.u_px, p.valid & on_truth))
        frames.append(f)
    cloud = assemble_scan(model, profiles)
    err, du, jac, z_err, z, naive_err = [], [], [], [], [], []
    for k, f in enumerate(frames):
        sel = cloud.frame == k
        i = np.searchsorted(f.gt.rows, cloud.row_px[sel].astype(int))
        assert np.array_equal(f.gt.rows[i], cloud.row_px[sel])
        e = cloud.p_body[sel] - f.gt.p_body[i]
        err.append(np.linalg.norm(e, axis=1))
        du.append(cloud.u_px[sel] - f.gt.u_px[i])
        q = np.column_stack([cloud.u_px[sel], cloud.row_px[sel]])
        p_cam, _, dp_du, ok = model.triangulate(q)
        assert ok.all()
        jac.append(np.linalg.norm(dp_du, axis=1))
        z_err.append(p_cam[:, 2] - f.gt.p_cam[i, 2])
        z.append(f.gt.p_cam[i, 2])
        p_naive, ok_n = naive_triangulate(model, q)
        assert ok_n.all()
        naive_err.append(np.linalg.norm(p_naive - f.gt.p_cam[i], axis=1))
    err, du, jac, z_err, z, naive_err = map(np.concatenate, (err, du, jac, z_err, z, naive_err))
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))   # noqa: E731

    sigma_u = rms(du)                                        # measured stripe noise, px
    allowed = rms(jac * sigma_u)                             # through the exact geometry
    b_m = float(np.linalg.norm(dev.T_cam_laser[:3, 3]))
    sigma_theta = sigma_u / (dev.camera.fx_px * vs.n_water)
    allowed_design = rms(z**2 * sigma_theta / b_m)           # DESIGN §2 closed form
    within = float(np.mean(err <= cloud.sigma_m))
    figures = {
        "device": name, "points": int(err.size), "stripe_noise_px": round(sigma_u, 4),
        "stripe_bias_px": round(float(np.mean(du)), 4),
        "rms_error_mm": round(1e3 * rms(err), 3), "rms_depth_error_mm": round(1e3 * rms(z_err), 3),
        "allowed_rms_mm": round(1e3 * allowed, 3), "allowed_design_formula_mm": round(1e3 * allowed_design, 3),
        "ratio_to_allowed": round(rms(err) / allowed, 3), "ratio_to_design_formula": round(rms(z_err) / allowed_design, 3),
        "fraction_within_reported_1sigma": round(within, 3),
        "naive_rms_error_mm": round(1e3 * rms(naive_err), 1),
    }
    print("\n" + json.dumps(figures))
    assert err.size > 1500
    assert sigma_u >= 0.1                                    # DESIGN §2: realistic, ≥ 0.1 px at 1 m
    assert rms(err) <= 1.2 * allowed                         # noise efficiency
    assert rms(z_err) <= 1.2 * allowed_design
    assert rms(err) >= 0.8 * allowed                         # ... and no error hidden (e.g. truth leaked in)
    assert 0.63 <= within <= 0.73                            # the reported 1-σ is honest
    if name == "wide":
        assert rms(err) <= 0.5e-3                            # DESIGN §7: ≤ 0.5 mm at 1 m
    assert rms(naive_err) > 50 * rms(err)                    # ignoring the water: ~0.1–0.3 m off at 1 m


@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_the_naive_model_is_exact_in_air(name):
    """In the factory (air, no ports, no window) the naive model is the right one: it must
    reproduce the simulator's truth there, so its error underwater above is the water's."""
    dev = load_device(name)
    vs = VirtualScanner(dev, Scene.wall(0.8, yaw_deg=15.0, size_m=8.0), medium="air")
    gt = vs.render(0, 1, noise=False).gt
    assert gt.rows.size > 500
    model = ScannerModel.from_device(dev, 1.34)          # its water does not enter the naive model
    p, ok = naive_triangulate(model, np.column_stack([gt.u_px, gt.rows.astype(float)]))
    assert ok.all()
    assert np.max(np.linalg.norm(p - gt.p_cam, axis=1)) < 1e-9
