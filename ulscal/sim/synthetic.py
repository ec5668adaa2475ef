"""Synthetic captures and calibrations with known truth, for tests, benchmarks and demos.

- `true_calibration`: a calibration document holding a virtual device's *true* parameters
  (intrinsics, as-built poses, ports, head axis, backlash), so that
  ``ScannerModel.from_calibration(true_calibration(dev), n)`` is the device's exact model — the
  reconstruction is then exact and any error is the code's, not a calibration's.
- `ground_truth_profiles`: exact stripe profiles of the virtual scanner (`VirtualScanner`
  ground truth: forward projection of the fan's centre sheet onto the scene through the laser
  window and the camera port) as `ProfileRecord`, with the true body-frame point of every row.
- `write_synthetic_capture`: a full-size capture (e.g. 170° at 0.018°: 9 445 profiles of 582
  rows) written as ``.ulsraw``. Exact forward projection of every profile would take minutes,
  so the stripes of a flat wall facing the head are computed exactly at a few distances and
  each profile interpolates between them (in inverse distance) for a smooth range profile
  ``D(θ)`` — plausible stripes whose every row triangulates (for conversion-cost benchmarks,
  not for accuracy), plus seeded stripe noise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import math
from pathlib import Path

import numpy as np

from ulscal.capture.rawfile import CaptureHeader, RawCaptureWriter, ScanPlan
from ulscal.protocol.profile import LOW_SNR, VALID, ProfileRecord

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from _typeshed import StrPath

    from ulscal.calib.calfile import Calibration
    from ulscal.scanner.device import PortSpec
    from ulscal.optics.water import Water
    from ulscal.scanner.device import DeviceProfile
    from ulscal.sim.scene import Scene

__all__ = ["true_calibration", "ground_truth_profiles", "wall_stripe_table", "write_synthetic_capture"]

_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def true_calibration(device: DeviceProfile, *, serial_number: str | None = None) -> Calibration:
    """A calibration document with the true parameters of a (virtual) device.

    Parameters
    ----------
    device : ulscal.scanner.device.DeviceProfile
    serial_number : str, optional
        Defaults to the device's.

    Returns
    -------
    ulscal.calib.calfile.Calibration
        Validated, without checksum (`ulscal.calib.calfile.write_calibration` adds it). Every
        section says ``source = "device_profile:<name> (true values)"``; the intrinsics have
        zero σ and RMS (they were not estimated).
    """
    from ulscal.calib.calfile import SCHEMA, Calibration, make_provenance, validate_calibration
    from ulscal.io.files import to_plain

    cam = device.camera
    nd = len(cam.dist)
    if nd not in (5, 8):
        raise ValueError(f"device {device.name}: {nd} distortion coefficients; a calibration file holds 5 or 8")
    src = f"device_profile:{device.name} (true values)"

    def port(p: PortSpec) -> dict[str, Any]:
        return {"normal_head": p.normal_head, "distance_m": p.distance_m,
                "layers": [{"thickness_m": t, "material": m} for t, m in p.layers]}

    L, h = device.laser, device.head
    doc = to_plain({
        "schema": SCHEMA,
        "device": {"serial_number": str(serial_number or device.serial_number), "name": device.name},
        "intrinsics": {
            "model": "k1k2p1p2k3" if nd == 5 else "rational",
            "image_width_px": cam.width_px, "image_height_px": cam.height_px,
            "fx_px": cam.fx_px, "fy_px": cam.fy_px, "cx_px": cam.cx_px, "cy_px": cam.cy_px,
            "dist_names": list(_DIST_NAMES[:nd]), "dist": list(cam.dist),
            "sigma": {"fx_px": 0.0, "fy_px": 0.0, "cx_px": 0.0, "cy_px": 0.0, "dist": [0.0] * nd},
            "rms_px": 0.0, "holdout_rms_px": None, "n_views": 1, "n_corners": 1, "coverage_fraction": 1.0,
        },
        "laser": {"source": src, "wavelength_nm": L.wavelength_nm, "fan_angle_air_deg": L.fan_angle_air_deg,
                  "T_head_laser": device.T_head_laser, "window": port(L.window)},
        "camera_port": {"source": src, **port(device.camera_port)},
        "optics": {"source": src, **device.optics.to_dict()},
        "T_head_cam": {"source": src, "matrix": device.T_head_cam},
        "head": {"source": src, "axis_body": h.axis_body, "axis_point_body_m": h.axis_point_body_m,
                 "zero_offset_deg": h.zero_offset_deg, "T_body_head0": h.T_body_head0},
        "stepper": {"source": src, "motor_steps_per_rev": h.motor_steps_per_rev, "gear_ratio": h.gear_ratio,
                    "microsteps": h.microsteps, "step_deg": h.step_deg, "backlash_arcmin": h.backlash_arcmin,
                    "sector_deg": list(h.sector_deg), "max_steps_per_s": h.max_steps_per_s},
        "provenance": make_provenance(notes=[f"true parameters of the virtual device {device.name}: a synthetic "
                                             "calibration for tests and benchmarks, not a measurement"]),
    })
    validate_calibration(doc, require_checksum=False)
    return Calibration(doc)


def ground_truth_profiles(device: DeviceProfile, scene: Scene, steps: Sequence[int], directions: Sequence[int], *,
                          water: Water | None = None, start_index: int = 0, frame_period_us: int = 40_000
                          ) -> tuple[list[ProfileRecord], list[dict[str, np.ndarray]], float]:
    """Exact stripe profiles of the virtual scanner and the true point of every stripe row.

    Parameters
    ----------
    device : DeviceProfile
    scene : ulscal.sim.scene.Scene
    steps, directions : sequence of int, shape (F,)
        Head step index and approach direction (±1) of each profile.
    water : ulscal.optics.water.Water, optional
        Default 10 °C, 35 PSU.
    start_index : int
        Index of the first profile.
    frame_period_us : int
        Timestamp step between profiles, µs.

    Returns
    -------
    records : list of ProfileRecord
        ``u_px`` the true stripe column on every row the stripe crosses (``quality = VALID``),
        0 elsewhere; ``peak_dn`` the expected stripe signal of the row (DN, from the simulator's
        radiometry).
    truth : list of dict
        Per profile ``{"rows": (R,) int, "p_body": (R, 3) m}``: the true surface points.
    n_water : float
    """
    from ulscal.sim.stripe import VirtualScanner

    vs = VirtualScanner(device, scene, water=water, backscatter=False, oversample=2)
    H = device.camera.height_px
    gain = device.sensor.gain_e_per_dn
    exposure = float(device.sensor.exposure_us)
    records: list[ProfileRecord] = []
    truth: list[dict[str, np.ndarray]] = []
    for k, (s, d) in enumerate(zip(steps, directions)):
        f = vs.render(int(s), int(d), noise=False)
        u = np.zeros(H)
        pk = np.zeros(H)
        q = np.zeros(H, dtype=np.uint8)
        u[f.gt.rows] = f.gt.u_px
        pk[f.gt.rows] = f.gt.expected_e / gain
        q[f.gt.rows] = VALID
        i = start_index + k
        records.append(ProfileRecord(i, int(s), int(d), i * frame_period_us, exposure, u, pk, q))
        truth.append({"rows": f.gt.rows.copy(), "p_body": f.gt.p_body.copy()})
    return records, truth, vs.n_water


def wall_stripe_table(device: DeviceProfile, distances_m: Iterable[float], *, water: Water | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact stripes of a flat wall facing the head at angle 0, at several distances.

    Returns
    -------
    distances_m : ndarray, shape (D,)
    u_px : ndarray, shape (D, H)
        True stripe column per row (0 where the stripe does not cross the row).
    valid : ndarray of bool, shape (D, H)
    """
    from ulscal.sim.scene import Scene
    from ulscal.sim.stripe import VirtualScanner

    dist = np.asarray(sorted(float(x) for x in distances_m))
    H = device.camera.height_px
    U = np.zeros((dist.size, H))
    V = np.zeros((dist.size, H), dtype=bool)
    for i, d in enumerate(dist):
        vs = VirtualScanner(device, Scene.wall(d, size_m=max(10.0, 8.0 * d)), water=water, backscatter=False,
                            oversample=2)
        g = vs.render_at_angle(0.0, noise=False).gt
        U[i, g.rows] = g.u_px
        V[i, g.rows] = True
    return dist, U, V


def _range_profile(theta_rad: float) -> float:
    """The smooth wall distance ``D(θ)`` (m) of `write_synthetic_capture`, 0.5–1.5 m."""
    D: float = 1.0 + 0.35 * np.sin(3.0 * theta_rad) + 0.15 * np.cos(7.0 * theta_rad + 0.4)
    return D


def write_synthetic_capture(path: StrPath, device: DeviceProfile, *, sector_deg: tuple[float, float] = (-85.0, 85.0), step_deg: float | None = None,
                            calibration_checksum: str | None = None, temperature_c: float = 10.0,
                            salinity_psu: float = 35.0, noise_px: float = 0.1, quantize_px: float | None = None,
                            seed: int = 0, fsync: str = "never") -> dict[str, Any]:
    """Write a full-size plausible capture (see the module docstring).

    Parameters
    ----------
    path : path
        The ``.ulsraw`` to create (must not exist).
    device : DeviceProfile
    sector_deg : (float, float)
        First and last nominal head angle, degrees.
    step_deg : float, optional
        Angle between profiles, rounded to whole motor steps (default: one motor step).
    calibration_checksum : str, optional
        Recorded in the header (the calibration the conversion will use).
    noise_px : float
        RMS of the Gaussian stripe noise added to ``u_px``, px.
    quantize_px : float, optional
        Round ``u_px`` to multiples of this (e.g. 1/256, as a head sending fixed-point columns)
        and ``peak_dn`` to whole DN; None keeps full float64 precision (the worst case for size).
    seed : int
    fsync : str
        Writer policy (``"never"``: fastest; the file is fsynced at close).

    Returns
    -------
    dict
        ``n_profiles``, ``n_rows``, ``n_valid_rows``, ``file_bytes``, ``bytes_per_profile``,
        ``step_deg`` (the actual step).
    """
    from ulscal.optics.water import Water
    from ulscal.scanner.kinematics import HeadKinematics

    water = Water(temperature_c, salinity_psu)
    kin = HeadKinematics.from_head_spec(device.head)
    inc = 1 if step_deg is None else max(1, int(round(step_deg / kin.step_deg)))
    s0, s1 = kin.step_for_angle(sector_deg[0]), kin.step_for_angle(sector_deg[1])
    d = 1 if s1 >= s0 else -1
    steps = np.arange(s0, s1 + d, d * inc)
    H = device.camera.height_px
    dist, U, V = wall_stripe_table(device, np.geomspace(0.45, 1.65, 14), water=water)
    inv = 1.0 / dist                                                  # decreasing
    plan = ScanPlan(float(kin.angle_deg(steps[0], d)), float(kin.angle_deg(steps[-1], d)), inc * kin.step_deg,
                    int(steps.size))
    header = CaptureHeader(device.serial_number, device.name, calibration_checksum, temperature_c, salinity_psu,
                           plan, rows_per_profile=H,
                           notes={"synthetic": "ulscal.sim.synthetic.write_synthetic_capture", "seed": seed,
                                  "noise_px": noise_px, "quantize_px": quantize_px})
    rng = np.random.default_rng(seed)
    exposure = float(device.sensor.exposure_us)
    n_valid = 0
    path = Path(path)
    with RawCaptureWriter.create(path, header, fsync=fsync) as w:
        for k, s in enumerate(steps):
            theta = math.radians(float(kin.angle_deg(s, d)))
            D = float(_range_profile(theta))
            j = int(np.clip(np.searchsorted(-inv, -1.0 / D) - 1, 0, dist.size - 2))
            t = (1.0 / D - inv[j]) / (inv[j + 1] - inv[j])
            valid = V[j] & V[j + 1]
            u = np.where(valid, (1.0 - t) * U[j] + t * U[j + 1] + rng.normal(0.0, noise_px, H), 0.0)
            pk = np.where(valid, np.clip(180.0 * (0.8 / D) ** 2, 6.0, 250.0) + rng.normal(0.0, 2.0, H), 0.0)
            if quantize_px:
                u = np.round(u / quantize_px) * quantize_px
                pk = np.round(pk)
            q = np.where(valid, VALID | np.where(pk < 20.0, LOW_SNR, 0), 0).astype(np.uint8)
            n_valid += int(valid.sum())
            w.append(ProfileRecord(k, int(s), d, k * 40_000, exposure, u, pk, q))
        w.finish(message="synthetic capture")
    size = path.stat().st_size
    return {"n_profiles": int(steps.size), "n_rows": H, "n_valid_rows": n_valid, "file_bytes": size,
            "bytes_per_profile": size / max(1, steps.size), "step_deg": inc * kin.step_deg}
