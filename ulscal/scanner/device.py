"""Device profiles: every physical parameter of a scanner, as a data file.

The reference devices ``uls100`` and ``wide`` live in ``ulscal/data/devices/*.json`` (DESIGN §2).
For the virtual scanner a profile is the ground truth; for a real device it is the nominal
design that calibration refines. Load with `load_device` (by name or path, with optional
overrides as a nested dict), and build the optics for given water with `refractive_camera` and
`laser_window`.

Pose blocks in the files are ``{"R": 3×3 rows (design orientation, default identity),
"rotvec_deg": as-built misalignment applied on the left, "t_m": translation}``, i.e.
``R = R_from_rotvec(rotvec) @ R_design``. Ports are given in the head frame (``normal_head``,
pointing into the water) and converted here to the frame of the device behind them.
"""

from __future__ import annotations

from typing import Any

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ulscal.camera.pinhole import CameraModel
from ulscal.camera.refractive import RefractiveCamera
from ulscal.errors import UlscalError, document_errors, read_json_object
from ulscal.geometry.transforms import R_from_rotvec, invert, make_transform
from ulscal.optics.flatport import FlatPort, PortLayer
from ulscal.optics.glass import get_material

__all__ = [
    "DeviceProfileError", "SensorSpec", "OpticsSpec", "PortSpec", "LaserSpec", "HeadSpec",
    "DeviceProfile", "load_device", "list_devices", "pose_from_dict", "DEVICE_DIR",
]

DEVICE_DIR = Path(__file__).resolve().parent.parent / "data" / "devices"
SCHEMA = "ulscal.device/1"


class DeviceProfileError(UlscalError, ValueError):
    """A device profile is missing a field, has a wrong value, or cannot be found."""


def pose_from_dict(d: dict[str, Any], what: str, *, design: bool = False) -> np.ndarray:
    """4×4 transform from a pose block (see the module docstring).

    ``design=True`` drops the as-built misalignment (``rotvec_deg``): the pose as drawn."""
    try:
        R = np.asarray(d.get("R", np.eye(3)), dtype=float)
        if "rotvec_deg" in d and not design:
            R = R_from_rotvec(np.radians(np.asarray(d["rotvec_deg"], dtype=float))) @ R
        t = np.asarray(d.get("t_m", [0.0, 0.0, 0.0]), dtype=float)
    except (TypeError, ValueError) as e:
        raise DeviceProfileError(f"{what}: bad pose block {d!r}: {e}") from None
    if R.shape != (3, 3) or t.shape != (3,):
        raise DeviceProfileError(f"{what}: R must be 3×3 and t_m a 3-vector; got {R.shape}, {t.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=2e-6) or np.linalg.det(R) < 0:
        raise DeviceProfileError(f"{what}: R is not a rotation matrix (to 2e-6)")
    # Re-orthonormalise the design matrix typed with 6 decimals.
    U, _, Vt = np.linalg.svd(R)
    return make_transform(U @ Vt, t)


@dataclass(frozen=True)
class SensorSpec:
    """Image sensor: photoelectrons → digital numbers (DN)."""

    full_well_e: float
    read_noise_e: float
    gain_e_per_dn: float
    adc_bits: int
    black_level_dn: float
    quantum_efficiency: float
    exposure_us: float
    dark_current_e_per_s: float

    @property
    def max_dn(self) -> int:
        n: int = 2 ** int(self.adc_bits) - 1              # int ** int types as Any
        return n


@dataclass(frozen=True)
class OpticsSpec:
    """Lens facts the renderer needs beyond the calibrated model."""

    pixel_pitch_um: tuple[Any, ...]
    f_number: float
    psf_sigma_px: float
    focus_distance_m: float

    def to_dict(self) -> dict[str, Any]:
        """The calibration file's ``optics`` section (without its ``source``)."""
        return {"pixel_pitch_um": list(self.pixel_pitch_um), "f_number": self.f_number,
                "psf_sigma_px": self.psf_sigma_px, "focus_distance_m": self.focus_distance_m}


@dataclass(frozen=True)
class PortSpec:
    """A flat port in the head frame: unit normal into the water, distance from the device
    behind it (camera centre or laser apex) along the normal, layers (thickness_m, material)."""

    normal_head: np.ndarray
    distance_m: float
    layers: tuple[Any, ...]  # of (thickness_m, material name)

    def build(self, R_head_dev: np.ndarray, wavelength_nm: float, n_water: float) -> FlatPort:
        """The `FlatPort` in the frame of the device whose rotation in the head is R_head_dev."""
        normal_dev = R_head_dev.T @ self.normal_head
        layers = tuple(PortLayer(t, float(get_material(m).index(wavelength_nm)), m) for t, m in self.layers)
        return FlatPort(normal_dev, self.distance_m, layers, n_water)


@dataclass(frozen=True)
class LaserSpec:
    """The line laser: a fan from a virtual apex in the laser frame's x–z plane (centre ray +z)."""

    wavelength_nm: float
    power_w: float
    fan_angle_air_deg: float
    beam_waist_m: float
    divergence_rad: float
    T_head_laser: np.ndarray
    window: PortSpec


@dataclass(frozen=True)
class HeadSpec:
    """Stepper head kinematics (true values for the virtual device)."""

    motor_steps_per_rev: int
    gear_ratio: float
    microsteps: int
    zero_offset_deg: float
    backlash_arcmin: float
    sector_deg: tuple[Any, ...]
    max_steps_per_s: float
    axis_body: np.ndarray          # unit rotation axis, body frame
    axis_point_body_m: np.ndarray  # a point on the axis, body frame
    T_body_head0: np.ndarray       # head pose at angle 0 (before the rotation about the axis)

    @property
    def step_deg(self) -> float:
        """Output angle of one (micro)step, degrees."""
        return 360.0 / (self.motor_steps_per_rev * self.microsteps * self.gear_ratio)

    @property
    def backlash_deg(self) -> float:
        return self.backlash_arcmin / 60.0


@dataclass(frozen=True)
class DeviceProfile:
    """All parameters of one scanner. Build optics for given water with the methods below."""

    name: str
    serial_number: str
    description: str
    camera: CameraModel
    optics: OpticsSpec
    sensor: SensorSpec
    T_head_cam: np.ndarray
    camera_port: PortSpec
    laser: LaserSpec
    head: HeadSpec
    raw: dict[str, Any]  # the (overridden) JSON document it was built from

    @property
    def T_head_laser(self) -> np.ndarray:
        return self.laser.T_head_laser

    @property
    def T_head_laser_design(self) -> np.ndarray:
        """The laser's pose in the head as designed (without the as-built misalignment)."""
        return pose_from_dict(self.raw["laser"]["T_head_laser"], "laser.T_head_laser", design=True)

    @property
    def T_head_cam_design(self) -> np.ndarray:
        """The camera's pose in the head as designed (without the as-built misalignment)."""
        return pose_from_dict(self.raw["T_head_cam"], "T_head_cam", design=True)

    @property
    def T_cam_laser(self) -> np.ndarray:
        T: np.ndarray = invert(self.T_head_cam) @ self.laser.T_head_laser
        return T

    def camera_port_model(self, n_water: float) -> FlatPort:
        return self.camera_port.build(self.T_head_cam[:3, :3], self.laser.wavelength_nm, n_water)

    def refractive_camera(self, n_water: float) -> RefractiveCamera:
        """Camera + its port in water of index ``n_water`` (camera frame)."""
        return RefractiveCamera(self.camera, self.camera_port_model(n_water))

    def laser_window(self, n_water: float) -> FlatPort:
        """The laser window as a `FlatPort` in the laser frame (origin at the fan apex)."""
        return self.laser.window.build(self.laser.T_head_laser[:3, :3], self.laser.wavelength_nm, n_water)

    def with_overrides(self, overrides: dict[str, Any]) -> "DeviceProfile":
        """A new profile with ``overrides`` (nested dict) merged into the document."""
        return _build(_deep_merge(copy.deepcopy(self.raw), overrides), source=f"{self.name}+overrides")


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_merge(base[k], v)
        else:
            base[k] = v
    return base


def _port(d: dict[str, Any], what: str) -> PortSpec:
    n = np.asarray(d["normal_head"], dtype=float)
    if n.shape != (3,) or not np.linalg.norm(n) > 0:
        raise DeviceProfileError(f"{what}.normal_head must be a non-zero 3-vector")
    layers = tuple((float(l["thickness_m"]), str(l["material"])) for l in d.get("layers", []))
    for _, m in layers:
        try:
            get_material(m)
        except KeyError as e:
            raise DeviceProfileError(f"{what}: {e.args[0]}") from None
    return PortSpec(n / np.linalg.norm(n), float(d["distance_m"]), layers)


def _build(doc: dict[str, Any], source: str) -> DeviceProfile:
    if doc.get("schema") != SCHEMA:
        raise DeviceProfileError(f"{source}: schema is {doc.get('schema')!r}, expected {SCHEMA!r}")
    with document_errors(source, DeviceProfileError):
        c = doc["camera"]
        camera = CameraModel(c["width_px"], c["height_px"], c["fx_px"], c["fy_px"], c["cx_px"], c["cy_px"],
                             tuple(c["dist"]))
        optics = OpticsSpec(tuple(c["pixel_pitch_um"]), float(c["f_number"]), float(c["psf_sigma_px"]),
                            float(c["focus_distance_m"]))
        s = doc["sensor"]
        sensor = SensorSpec(float(s["full_well_e"]), float(s["read_noise_e"]), float(s["gain_e_per_dn"]),
                            int(s["adc_bits"]), float(s["black_level_dn"]), float(s["quantum_efficiency"]),
                            float(s["exposure_us"]), float(s.get("dark_current_e_per_s", 0.0)))
        L = doc["laser"]
        laser = LaserSpec(float(L["wavelength_nm"]), float(L["power_w"]), float(L["fan_angle_air_deg"]),
                          float(L["beam_waist_m"]), float(L["divergence_rad"]),
                          pose_from_dict(L["T_head_laser"], "laser.T_head_laser"), _port(L["window"], "laser.window"))
        h = doc["head"]
        axis = np.asarray(h["axis_body"], dtype=float)
        head = HeadSpec(int(h["motor_steps_per_rev"]), float(h["gear_ratio"]), int(h.get("microsteps", 1)),
                        float(h["zero_offset_deg"]), float(h["backlash_arcmin"]), tuple(h["sector_deg"]),
                        float(h["max_steps_per_s"]), axis / np.linalg.norm(axis),
                        np.asarray(h["axis_point_body_m"], dtype=float),
                        pose_from_dict(h["T_body_head0"], "head.T_body_head0"))
        prof = DeviceProfile(str(doc["name"]), str(doc["serial_number"]), str(doc.get("description", "")),
                             camera, optics, sensor, pose_from_dict(doc["T_head_cam"], "T_head_cam"),
                             _port(doc["camera_port"], "camera_port"), laser, head, doc)
    lo, hi = head.sector_deg
    if not lo < hi:
        raise DeviceProfileError(f"{source}: sector_deg must be (min, max) with min < max; got {head.sector_deg}")
    return prof


def list_devices() -> list[str]:
    """Names of the built-in device profiles."""
    return sorted(p.stem for p in DEVICE_DIR.glob("*.json"))


def load_device(name_or_path: str | Path = "uls100", overrides: dict[str, Any] | None = None) -> DeviceProfile:
    """Load a device profile by built-in name (``uls100``, ``wide``) or from a JSON file.

    Parameters
    ----------
    name_or_path : str or Path
    overrides : dict, optional
        Nested dict merged into the document before it is built, e.g.
        ``{"head": {"backlash_arcmin": 30}}``.
    """
    p = Path(name_or_path)
    if not p.suffix:
        p = DEVICE_DIR / f"{name_or_path}.json"
    if not p.exists():
        raise DeviceProfileError(
            f"no device profile {name_or_path!r}; built-in: {', '.join(list_devices())}, or give a path to a JSON file"
        )
    doc = read_json_object(p, DeviceProfileError, "device profile")
    if overrides:
        doc = _deep_merge(doc, overrides)
    return _build(doc, str(p))
