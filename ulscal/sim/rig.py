"""The factory calibration rig on the virtual scanner: laser-off and laser-on images in air."""

from __future__ import annotations

import numpy as np

from ulscal.jigs.targets import WHITE_ALBEDO
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner
from ulscal.sim.targets_render import render_rig_image, rig_radiance

__all__ = ["render_rig_pair", "slid_mount"]


def slid_mount(rig, slide_m: float) -> np.ndarray:
    """``T_rig_head`` when the rig has slid by ``slide_m`` along the line its two target plates
    share (`ulscal.calib.laser_plane.slide_axis_rig`): the head sits at ``−slide_m`` along it."""
    from ulscal.calib.laser_plane import slide_axis_rig

    T = np.array(rig.mount["T_rig_head"], dtype=float)
    T[:3, 3] -= float(slide_m) * slide_axis_rig(rig.targets)
    return T


def render_rig_pair(dev, rig, *, seed: int = 0, noise: bool = True, target_fraction: float = 0.5,
                    slide_m: float = 0.0):
    """Laser-off and laser-on factory images of a rig: ``(RigImage, StripeFrame)``.

    ``slide_m``: the rig slid along its slide axis (`slid_mount`) — the plates' planes stay put
    in the camera frame; the print and the surface grain (speckle) under the laser line change.

    Both are taken with one exposure, chosen (as the station's exposure control does) so that
    the brightest pixel of the laser-on image — the laser line on white print — stays at
    ``target_fraction`` of the sensor's range (speckle peaks reach ~2× the mean): a saturated
    line would bias its centre. The
    laser-on image is the rig's lit texture (the laser-off image's expected electrons) plus the
    laser line rendered in air (no ports) on the rig, exposed once."""
    sensor = dev.sensor
    full = min(sensor.full_well_e, (sensor.max_dn - sensor.black_level_dn) * sensor.gain_e_per_dn)
    illum0 = 0.7 * sensor.full_well_e / WHITE_ALBEDO
    vs = VirtualScanner(dev, Scene.from_jig(rig, np.eye(4)), medium="air", ambient_e=0.0, speckle_seed=seed)
    T_rig_head = slid_mount(rig, slide_m)
    key = [] if slide_m == 0.0 else [int(round(float(slide_m) * 1e6)) % 2**31]   # fresh noise per stop
    prepared = rig_radiance(dev, rig, T_rig_head=T_rig_head)          # the geometry, rendered once
    nominal_off = render_rig_image(dev, rig, noise=False, illumination_e=illum0, prepared=prepared)
    probe = vs.render_at_angle(T_rig_head, noise=False, ground_truth=False)
    peak = float(np.max(probe.laser_expected_e + nominal_off.signal_e))
    scale = min(1.0, target_fraction * full / max(peak, 1e-9))
    off = render_rig_image(dev, rig, rng=np.random.default_rng([seed, 0, *key]), noise=noise, illumination_e=illum0 * scale,
                           prepared=prepared)
    on = vs.render_at_angle(T_rig_head, rng=np.random.default_rng([seed, 1, *key]), noise=noise,
                            exposure_us=sensor.exposure_us * scale, extra_e=off.signal_e)
    return off, on
