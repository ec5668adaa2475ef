"""The calibration file (DESIGN §6): versioned JSON, validated on load, checksummed, atomic.

Schema ``ulscal.calibration/1``
-------------------------------
One JSON object. Keys carry their unit (docs/conventions.md); transforms are 4×4 row lists
``T_dst_src``; every optional section taken from a device profile says so in ``source``
(``"device_profile:<name>"``: for the virtual scanner the profile is the truth, for a real
device its nominal design until a later stage calibrates it)::

    schema          "ulscal.calibration/1"                                     required
    device          {serial_number: str (non-empty), name: str | null}          required
    intrinsics      {model: "k1k2" | "k1k2p1p2" | "k1k2p1p2k3" | "rational",     required
                     image_width_px, image_height_px: int > 0,
                     fx_px, fy_px (> 0), cx_px, cy_px: number,
                     dist_names: [str] in OpenCV order, dist: [number] (5 or 8, same length),
                     sigma: {fx_px, fy_px, cx_px, cy_px: number ≥ 0, dist: [number ≥ 0]},
                     rms_px: number ≥ 0, holdout_rms_px: number ≥ 0 | null,
                     n_views: int ≥ 1, n_corners: int ≥ 1, coverage_fraction: 0..1}
    laser_plane     {frame: "cam", normal: unit 3-vector, offset_m: number       optional
                     (plane n · p_cam = offset_m), sigma_normal_rad, sigma_offset_m,
                     rms_m: number ≥ 0, n_points: int ≥ 0}
    laser           {source, wavelength_nm, fan_angle_air_deg, T_head_laser: 4×4,  optional
                     window: PORT}
    camera_port     PORT = {source?, normal_head: unit 3-vector, distance_m ≥ 0,  optional
                     layers: [{thickness_m > 0, material: str}]}
    optics          {source, pixel_pitch_um: [2] > 0, f_number > 0,               optional
                     psf_sigma_px ≥ 0, focus_distance_m > 0} (the lens blur model of
                     `ulscal.laser.blur`; without it no along-stripe blur correction)
    T_head_cam      {source, matrix: 4×4}                                        optional
    head            {source, axis_body: unit 3-vector, axis_point_body_m: [3],    optional
                     zero_offset_deg, T_body_head0: 4×4}
    stepper         {source, motor_steps_per_rev: int > 0, gear_ratio > 0,        optional
                     microsteps: int > 0, step_deg > 0, backlash_arcmin ≥ 0,
                     sector_deg: [min, max], max_steps_per_s > 0}
    provenance      {software: "ulscal", software_version, created_utc (ISO 8601,  required
                     ends in Z), host, command_line: [str] | null, opencv_version,
                     python_version, target: object | null, images_used: [str],
                     images_rejected: {file: reason}, figures: {name: number | null},
                     outlier_rule: str | null, notes: [str]}
    checksum        {algorithm: "sha256", value: 64 lowercase hex digits}        required

Unknown keys are refused (a typo must not pass silently), except inside ``provenance`` and
``figures``. Numbers must be finite (no NaN / Infinity); duplicate keys are refused.

Checksum: SHA-256 of the canonical serialisation of the whole object without ``checksum``:
``json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
allow_nan=False)`` encoded as UTF-8 (`canonical_checksum`). Any edit of any value — one digit
of ``fx_px`` — changes it.

Writing is atomic: the text goes to a temporary file in the same folder, is flushed and
fsync'ed, then moved onto the target with ``os.replace``, so a failure never leaves a
half-written calibration file (and never clobbers the previous one).

Exports: OpenCV FileStorage YAML (`export_opencv_yaml`, written by ``cv2.FileStorage``) and
ROS ``camera_info`` YAML (`export_ros_camera_info`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from ulscal.calib.errors import CalibrationFileError, SerialNumberMismatch
from ulscal.camera.pinhole import CameraModel
from ulscal.io.files import atomic_write_bytes, atomic_write_text, to_plain

if TYPE_CHECKING:
    from collections.abc import Collection, Iterable, Mapping

    from _typeshed import StrPath
    from numpy.typing import ArrayLike

    from ulscal.calib.intrinsics import IntrinsicsResult
    from ulscal.calib.verdict import IntrinsicsVerdict
    from ulscal.scanner.device import DeviceProfile, PortSpec

__all__ = [
    "SCHEMA",
    "Calibration",
    "calibration_from_intrinsics",
    "device_sections",
    "make_provenance",
    "canonical_checksum",
    "validate_calibration",
    "write_calibration",
    "read_calibration",
    "export_opencv_yaml",
    "export_ros_camera_info",
]

SCHEMA = "ulscal.calibration/1"
_SCHEMA_PREFIX = "ulscal.calibration/"

_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_MODELS = ("k1k2", "k1k2p1p2", "k1k2p1p2k3", "rational")


# =============================================================================== the object
@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibration document (the JSON object) with convenient accessors.

    Build one with `calibration_from_intrinsics`, write it with `write_calibration`, read it with
    `read_calibration`. ``doc`` is the plain JSON-able dict; equality compares documents.
    """

    doc: dict[str, Any]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Calibration) and self.doc == other.doc

    @property
    def serial_number(self) -> str:
        sn: str = self.doc["device"]["serial_number"]
        return sn

    @property
    def device_name(self) -> str | None:
        name: str | None = self.doc["device"].get("name")
        return name

    @property
    def checksum(self) -> str | None:
        c = self.doc.get("checksum")
        value: str | None = c["value"] if isinstance(c, dict) else None
        return value

    @property
    def camera(self) -> CameraModel:
        """The calibrated camera (intrinsics section)."""
        i = self.doc["intrinsics"]
        return CameraModel(i["image_width_px"], i["image_height_px"], i["fx_px"], i["fy_px"], i["cx_px"],
                           i["cy_px"], tuple(i["dist"]))

    @property
    def intrinsics_sigma(self) -> dict[str, Any]:
        """``{"fx_px": σ, …, "k1": σ, …}``: standard deviations of the intrinsics."""
        i = self.doc["intrinsics"]
        s = i["sigma"]
        out = {k: s[k] for k in ("fx_px", "fy_px", "cx_px", "cy_px")}
        out.update(zip(i["dist_names"], s["dist"]))
        return out

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self.doc)


# =============================================================================== building
_plain = to_plain


def make_provenance(*, images_used: Iterable[str] = (), images_rejected: Mapping[str, str] | None = None,
                    figures: Mapping[str, float | None] | None = None, target: dict[str, Any] | None = None,
                    command_line: Iterable[str] | None = None, outlier_rule: str | None = None,
                    notes: Iterable[str] = ()) -> dict[str, Any]:
    """The provenance block: software and library versions, UTC time, host, inputs, figures."""
    import datetime
    import platform
    import socket

    import cv2

    from ulscal import __version__

    prov: dict[str, Any] = _plain({
        "software": "ulscal",
        "software_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()
        .replace("+00:00", "Z"),
        "host": socket.gethostname(),
        "command_line": list(command_line) if command_line is not None else None,
        "opencv_version": cv2.__version__,
        "python_version": platform.python_version(),
        "target": target,
        "images_used": list(images_used),
        "images_rejected": dict(images_rejected or {}),
        "figures": dict(figures or {}),
        "outlier_rule": outlier_rule,
        "notes": list(notes),
    })
    return prov


def device_sections(device: DeviceProfile) -> dict[str, Any]:
    """Sections taken from a `DeviceProfile`: laser (fan, window), camera port, T_head_cam, head
    axis and zero offset, stepper constants — each with ``source = "device_profile:<name> (design)"``.

    Only *design* values are taken (the drawing, never the as-built misalignments that a virtual
    device's profile also holds as its ground truth): poses without their ``rotvec_deg``, the head
    axis along body z through the origin with zero offset 0. Calibration stages overwrite the
    sections they measure."""
    src = f"device_profile:{device.name} (design)"

    def port(p: PortSpec, with_source: bool = True) -> dict[str, Any]:
        d = {"normal_head": p.normal_head, "distance_m": p.distance_m,
             "layers": [{"thickness_m": t, "material": m} for t, m in p.layers]}
        if with_source:
            d = {"source": src, **d}
        return d

    L, h = device.laser, device.head
    sections: dict[str, Any] = _plain({
        "laser": {"source": src, "wavelength_nm": L.wavelength_nm, "fan_angle_air_deg": L.fan_angle_air_deg,
                  "T_head_laser": device.T_head_laser_design, "window": port(L.window, with_source=False)},
        "camera_port": port(device.camera_port),
        "optics": {"source": src, **device.optics.to_dict()},
        "T_head_cam": {"source": src, "matrix": device.T_head_cam_design},
        "head": {"source": src, "axis_body": [0.0, 0.0, 1.0], "axis_point_body_m": [0.0, 0.0, 0.0],
                 "zero_offset_deg": 0.0, "T_body_head0": h.T_body_head0},
        "stepper": {"source": src, "motor_steps_per_rev": h.motor_steps_per_rev, "gear_ratio": h.gear_ratio,
                    "microsteps": h.microsteps, "step_deg": h.step_deg, "backlash_arcmin": 0.0,
                    "sector_deg": list(h.sector_deg), "max_steps_per_s": h.max_steps_per_s},
    })
    return sections


def calibration_from_intrinsics(result: IntrinsicsResult, *, serial_number: str, device_name: str | None = None,
                                device: DeviceProfile | None = None, target: dict[str, Any] | None = None,
                                images_rejected: dict[str, Any] | None = None,
                                command_line: Iterable[str] | None = None, laser_plane: dict[str, Any] | None = None,
                                verdict: IntrinsicsVerdict | None = None) -> Calibration:
    """Build a calibration document from an `IntrinsicsResult`.

    Parameters
    ----------
    result : ulscal.calib.intrinsics.IntrinsicsResult
    serial_number : str
        The device the calibration belongs to.
    device_name : str, optional
        Defaults to ``device.name`` if a device is given.
    device : DeviceProfile, optional
        Source of the laser, port, T_head_cam, head and stepper sections (`device_sections`).
    target : dict, optional
        The target's description (``target.to_dict()``), for the provenance.
    images_rejected : dict, optional
        File → reason for images that gave no corners (detection); the outlier views of
        ``result.rejected`` are added.
    command_line : list of str, optional
    laser_plane : dict, optional
        A laser-plane section (see the schema).
    verdict : IntrinsicsVerdict, optional
        Its verdict, reasons and checks go into the provenance (``verdict``, ``reasons``,
        ``verdict_checks``).

    Returns
    -------
    Calibration
        Validated, without checksum (`write_calibration` adds it).
    """
    cam = result.camera
    nd = len(cam.dist)
    names = list(_DIST_NAMES[:nd])
    sig = {n: float(s) for n, s in zip(result.param_names, result.sigma)}
    rejected = dict(images_rejected or {})
    rejected.update(result.rejected)
    hold = result.holdout
    figures = {"rms_px": result.rms_px, "rms_opencv_px": result.rms_opencv_px,
               "holdout_rms_px": hold.holdout_rms_px if hold else None,
               "train_rms_px": hold.train_rms_px if hold else None,
               "residual_sigma_px": result.residual_sigma_px, "coverage_fraction": result.coverage,
               "n_views_used": result.n_views_used, "n_views_rejected": len(rejected),
               "worst_residual_px": result.worst[0]["residual_px"] if result.worst else None}
    doc = {
        "schema": SCHEMA,
        "device": {"serial_number": str(serial_number),
                   "name": device_name if device_name is not None else (device.name if device is not None else None)},
        "intrinsics": {
            "model": result.model,
            "image_width_px": cam.width_px, "image_height_px": cam.height_px,
            "fx_px": cam.fx_px, "fy_px": cam.fy_px, "cx_px": cam.cx_px, "cy_px": cam.cy_px,
            "dist_names": names, "dist": list(cam.dist),
            "sigma": {"fx_px": sig["fx_px"], "fy_px": sig["fy_px"], "cx_px": sig["cx_px"], "cy_px": sig["cy_px"],
                      "dist": [sig[n] for n in names]},
            "rms_px": result.rms_px,
            "holdout_rms_px": hold.holdout_rms_px if hold else None,
            "n_views": result.n_views_used, "n_corners": result.n_corners,
            "coverage_fraction": result.coverage,
        },
    }
    if laser_plane is not None:
        doc["laser_plane"] = laser_plane
    if device is not None:
        doc.update(device_sections(device))
    provenance = make_provenance(
        images_used=result.views, images_rejected=rejected, figures=figures, target=target,
        command_line=command_line, outlier_rule=result.outlier_rule.describe() if result.outlier_rule else None,
        notes=result.notes)
    if verdict is not None:
        provenance.update(verdict=verdict.verdict, reasons=list(verdict.reasons), verdict_checks=list(verdict.checks))
    doc["provenance"] = provenance
    doc = _plain(doc)
    validate_calibration(doc, require_checksum=False)
    return Calibration(doc)


# =============================================================================== validation
#: A schema check: ``check(value, json_path)``, violations go to its `_V` (what it returns is ignored).
_Check = Callable[[Any, str], object]


class _V:
    """Collects schema violations with their JSON paths."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def err(self, path: str, msg: str) -> None:
        self.errors.append(f"{path}: {msg}")

    # ---- leaves
    def obj(self, d: Any, path: str, required: Mapping[str, _Check], optional: Mapping[str, _Check] | tuple[()] = (),
            open_: bool = False) -> None:
        """Check an object: required and optional keys → checker(value, path); unknown keys refused."""
        if not isinstance(d, dict):
            self.err(path, f"must be an object; got {type(d).__name__}")
            return
        for k, chk in required.items():
            if k not in d:
                self.err(f"{path}.{k}", "required key is missing")
            else:
                chk(d[k], f"{path}.{k}")
        for k, chk in dict(optional).items():
            if k in d:
                chk(d[k], f"{path}.{k}")
        if not open_:
            known = set(required) | set(dict(optional))
            for k in d:
                if k not in known:
                    self.err(f"{path}.{k}", f"unknown key (known: {', '.join(sorted(known))})")

    def num(self, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
            nullable: bool = False) -> _Check:
        def chk(v: Any, path: str) -> None:
            if v is None and nullable:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.err(path, f"must be a number; got {json.dumps(v)[:40]}")
                return
            if not math.isfinite(v):
                self.err(path, "must be finite")
                return
            if lo is not None and (v < lo or (lo_open and v == lo)):
                self.err(path, f"must be {'>' if lo_open else '≥'} {lo}; got {v}")
            if hi is not None and v > hi:
                self.err(path, f"must be ≤ {hi}; got {v}")
        return chk

    def int_(self, lo: int | None = None) -> _Check:
        def chk(v: Any, path: str) -> None:
            if isinstance(v, bool) or not isinstance(v, int):
                self.err(path, f"must be an integer; got {json.dumps(v)[:40]}")
            elif lo is not None and v < lo:
                self.err(path, f"must be ≥ {lo}; got {v}")
        return chk

    def str_(self, nonempty: bool = False, nullable: bool = False, choices: Collection[str] | None = None,
             pattern: str | None = None) -> _Check:
        def chk(v: Any, path: str) -> None:
            if v is None and nullable:
                return
            if not isinstance(v, str):
                self.err(path, f"must be a string; got {json.dumps(v)[:40]}")
            elif nonempty and not v.strip():
                self.err(path, "must not be empty")
            elif choices is not None and v not in choices:
                self.err(path, f"must be one of {list(choices)}; got {v!r}")
            elif pattern is not None and not re.fullmatch(pattern, v):
                self.err(path, f"has the wrong format; got {v!r}")
        return chk

    def vec(self, n: int | None, unit: bool = False, elem: _Check | None = None) -> _Check:
        elem = elem or self.num()

        def chk(v: Any, path: str) -> None:
            if not isinstance(v, list) or (n is not None and len(v) != n):
                self.err(path, f"must be a list of {n if n is not None else 'some'} numbers; got "
                               f"{json.dumps(v)[:60]}")
                return
            before = len(self.errors)
            for i, x in enumerate(v):
                elem(x, f"{path}[{i}]")
            if unit and len(self.errors) == before:
                nrm = math.sqrt(sum(x * x for x in v))
                if abs(nrm - 1.0) > 1e-6:
                    self.err(path, f"must be a unit vector; its norm is {nrm:.9g}")
        return chk

    def pose(self) -> _Check:
        def chk(v: Any, path: str) -> None:
            if (not isinstance(v, list) or len(v) != 4
                    or not all(isinstance(r, list) and len(r) == 4 for r in v)):
                self.err(path, "must be a 4×4 matrix (list of 4 rows of 4 numbers)")
                return
            before = len(self.errors)
            for i, r in enumerate(v):
                for j, x in enumerate(r):
                    self.num()(x, f"{path}[{i}][{j}]")
            if len(self.errors) != before:
                return
            T = np.asarray(v, dtype=float)
            R = T[:3, :3]
            if not np.allclose(T[3], [0, 0, 0, 1], atol=0.0):
                self.err(path, f"last row must be [0, 0, 0, 1]; got {T[3].tolist()}")
            elif not (np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0):
                self.err(path, "its 3×3 part is not a rotation matrix (to 1e-9)")
        return chk

    def list_of(self, elem: _Check) -> _Check:
        def chk(v: Any, path: str) -> None:
            if not isinstance(v, list):
                self.err(path, "must be a list")
                return
            for i, x in enumerate(v):
                elem(x, f"{path}[{i}]")
        return chk

    def any_json(self, nullable: bool = True) -> _Check:
        def chk(v: Any, path: str) -> None:
            if v is None and not nullable:
                self.err(path, "must not be null")
        return chk


def _check_intrinsics(v: _V, d: Any, path: str) -> None:
    """The ``intrinsics`` section: its keys and types, the distortion terms consistent with the
    model, then `_check_plausible_intrinsics` (violations go to ``v``)."""
    num, int_, str_, vec = v.num, v.int_, v.str_, v.vec
    before = len(v.errors)
    v.obj(d, path, {
        "model": str_(choices=_MODELS),
        "image_width_px": int_(1), "image_height_px": int_(1),
        "fx_px": num(0, lo_open=True), "fy_px": num(0, lo_open=True), "cx_px": num(), "cy_px": num(),
        "dist_names": v.list_of(str_(choices=_DIST_NAMES)),
        "dist": vec(None),
        "sigma": lambda s, p: v.obj(s, p, {"fx_px": num(0), "fy_px": num(0), "cx_px": num(0), "cy_px": num(0),
                                            "dist": vec(None, elem=num(0))}),
        "rms_px": num(0), "holdout_rms_px": num(0, nullable=True),
        "n_views": int_(1), "n_corners": int_(1), "coverage_fraction": num(0, 1),
    })
    if not isinstance(d, dict) or len(v.errors) > before:
        return
    nd = len(d["dist"])
    if nd not in (5, 8):
        v.err(f"{path}.dist", f"must hold 5 or 8 coefficients (k1, k2, p1, p2, k3[, k4, k5, k6]); got {nd}")
    if d["dist_names"] != list(_DIST_NAMES[:nd]):
        v.err(f"{path}.dist_names", f"must be {list(_DIST_NAMES[:nd])} (OpenCV order); got {d['dist_names']}")
    if len(d["sigma"]["dist"]) != nd:
        v.err(f"{path}.sigma.dist", f"must have {nd} entries like dist; got {len(d['sigma']['dist'])}")
    if (d["model"] == "rational") != (nd == 8):
        v.err(f"{path}.model", f"model {d['model']!r} does not match {nd} distortion coefficients")
    _check_plausible_intrinsics(v, d, path)


def _check_plausible_intrinsics(v: _V, d: dict[str, Any], path: str) -> None:
    """Physical plausibility (schema-valid numbers can still describe no camera, and make the
    ray tracer search without end): a field of view between 1° and 170°, square-ish pixels,
    the principal point near the image, finite distortion of sane size."""
    w, h = d["image_width_px"], d["image_height_px"]
    side = max(w, h)
    if side > 100_000:
        v.err(f"{path}.image_width_px", f"an image of {w}×{h} px is not a camera's")
    for k in ("fx_px", "fy_px"):
        f = d[k]
        if not 0.04 * side <= f <= 60.0 * side:
            v.err(f"{path}.{k}", f"{f:g} px is not a focal length for a {w}×{h} image (a field of view "
                                 f"between 1° and 170° needs {0.04 * side:g}..{60 * side:g} px): the file is "
                                 "damaged or was edited; recalibrate")
    if d["fx_px"] > 0 and d["fy_px"] > 0 and not 0.5 <= d["fx_px"] / d["fy_px"] <= 2.0:
        v.err(f"{path}.fy_px", f"fx/fy = {d['fx_px'] / d['fy_px']:.3g}: pixels that far from square are not "
                               "a camera's (0.5..2)")
    for k, n in (("cx_px", w), ("cy_px", h)):
        if not -0.5 * n <= d[k] <= 1.5 * n:
            v.err(f"{path}.{k}", f"{d[k]:g} px: the principal point lies far outside the {w}×{h} image")
    if any(abs(c) > 1e4 for c in d["dist"]):
        v.err(f"{path}.dist", f"a distortion coefficient of magnitude > 1e4 ({max(abs(c) for c in d['dist']):g}) "
                              "describes no lens")


def _check_port(v: _V, d: Any, path: str) -> None:
    """A flat port (``camera_port``, ``laser.window``): normal, distance, layers."""
    v.obj(d, path, {"normal_head": v.vec(3, unit=True), "distance_m": v.num(0),
                    "layers": v.list_of(lambda L, p: v.obj(L, p, {"thickness_m": v.num(0, lo_open=True),
                                                                  "material": v.str_(nonempty=True)}))},
          {"source": v.str_(nonempty=True)})


def _check_provenance(v: _V, d: Any, path: str) -> None:
    """The ``provenance`` section (open: further keys are allowed)."""
    num, str_ = v.num, v.str_
    v.obj(d, path, {
        "software": str_(choices=("ulscal",)), "software_version": str_(nonempty=True),
        "created_utc": str_(pattern=r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z"),
        "host": str_(), "command_line": lambda c, p: None if c is None else v.list_of(str_())(c, p),
        "images_used": v.list_of(str_()),
        "images_rejected": lambda r, p: (v.err(p, "must be an object file → reason") if not isinstance(r, dict)
                                         else [str_()(x, f"{p}.{k}") for k, x in r.items()]),
        "figures": lambda f, p: (v.err(p, "must be an object name → number") if not isinstance(f, dict)
                                 else [num(nullable=True)(x, f"{p}.{k}") for k, x in f.items()]),
    }, {"opencv_version": str_(), "python_version": str_(), "target": v.any_json(),
        "outlier_rule": str_(nullable=True), "notes": v.list_of(str_())}, open_=True)


def validate_calibration(doc: object, *, require_checksum: bool = True) -> None:
    """Check a calibration document against schema ``ulscal.calibration/1``.

    Raises
    ------
    CalibrationFileError
        Listing every violation with its path (e.g. ``intrinsics.fx_px: must be > 0``).
    """
    if not isinstance(doc, dict):
        raise CalibrationFileError(f"a calibration must be a JSON object; got {type(doc).__name__}")
    schema = doc.get("schema")
    if schema != SCHEMA:
        if isinstance(schema, str) and schema.startswith(_SCHEMA_PREFIX):
            raise CalibrationFileError(f"schema {schema!r} is not supported by this ulscal (it reads {SCHEMA!r}): "
                                       "use the ulscal version that wrote the file, or recalibrate")
        raise CalibrationFileError(f"not a ulscal calibration: 'schema' is {schema!r}, expected {SCHEMA!r}")
    v = _V()
    num, int_, str_, vec, pose = v.num, v.int_, v.str_, v.vec, v.pose

    src: dict[str, _Check] = {"source": str_(nonempty=True)}
    required: dict[str, _Check] = {
        "schema": lambda x, p: None,
        "device": lambda d, p: v.obj(d, p, {"serial_number": str_(nonempty=True), "name": str_(nullable=True)}),
        "intrinsics": lambda d, p: _check_intrinsics(v, d, p),
        "provenance": lambda d, p: _check_provenance(v, d, p),
    }
    optional: dict[str, _Check] = {
        "laser_plane": lambda d, p: v.obj(d, p, {
            "frame": str_(choices=("cam",)), "normal": vec(3, unit=True), "offset_m": num(),
            "sigma_normal_rad": num(0), "sigma_offset_m": num(0)}, {"rms_m": num(0), "n_points": int_(0)}),
        "laser": lambda d, p: v.obj(d, p, {**src, "wavelength_nm": num(0, lo_open=True),
                                           "fan_angle_air_deg": num(0, 180, lo_open=True), "T_head_laser": pose(),
                                           "window": lambda w, q: _check_port(v, w, q)}),
        "camera_port": lambda d, p: _check_port(v, d, p),
        "optics": lambda d, p: v.obj(d, p, {**src, "pixel_pitch_um": vec(2, elem=num(0, lo_open=True)),
                                            "f_number": num(0, lo_open=True), "psf_sigma_px": num(0),
                                            "focus_distance_m": num(0, lo_open=True)}),
        "T_head_cam": lambda d, p: v.obj(d, p, {**src, "matrix": pose()}),
        "head": lambda d, p: v.obj(d, p, {**src, "axis_body": vec(3, unit=True), "axis_point_body_m": vec(3),
                                          "zero_offset_deg": num(), "T_body_head0": pose()}),
        "stepper": lambda d, p: v.obj(d, p, {**src, "motor_steps_per_rev": int_(1), "gear_ratio": num(0, lo_open=True),
                                             "microsteps": int_(1), "step_deg": num(0, lo_open=True),
                                             "backlash_arcmin": num(0), "sector_deg": vec(2),
                                             "max_steps_per_s": num(0, lo_open=True)}),
        "checksum": lambda d, p: v.obj(d, p, {"algorithm": str_(choices=("sha256",)),
                                              "value": str_(pattern=r"[0-9a-f]{64}")}),
    }
    if require_checksum:
        required["checksum"] = optional.pop("checksum")
    v.obj(doc, "calibration", required, optional)
    if v.errors:
        n = len(v.errors)
        shown = "; ".join(v.errors[:12]) + (f"; … ({n - 12} more)" if n > 12 else "")
        raise CalibrationFileError(f"schema {SCHEMA} violated ({n} problem{'s' if n > 1 else ''}): {shown}")


# =============================================================================== checksum, I/O
def _canonical_bytes(doc: dict[str, Any]) -> bytes:
    body = {k: v for k, v in doc.items() if k != "checksum"}
    try:
        return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                          allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as e:
        raise CalibrationFileError(f"calibration is not serialisable as strict JSON: {e}") from None


def canonical_checksum(doc: dict[str, Any]) -> str:
    """SHA-256 (hex) of the canonical serialisation of ``doc`` without its ``checksum`` key."""
    return hashlib.sha256(_canonical_bytes(doc)).hexdigest()


_atomic_write_bytes = atomic_write_bytes


def write_calibration(path: StrPath, cal: Calibration | dict[str, Any]) -> Calibration:
    """Validate, checksum and write a calibration atomically (temp file + ``os.replace``).

    Parameters
    ----------
    path : path
    cal : Calibration or dict

    Returns
    -------
    Calibration
        The document as written, with its checksum.

    Raises
    ------
    CalibrationFileError
        If the document violates the schema (nothing is written).
    """
    doc = _plain(copy.deepcopy(cal.doc if isinstance(cal, Calibration) else cal))
    doc.pop("checksum", None)
    validate_calibration(doc, require_checksum=False)
    doc["checksum"] = {"algorithm": "sha256", "value": canonical_checksum(doc)}
    text = _dumps_pretty(doc) + "\n"
    _atomic_write_bytes(Path(path), text.encode("utf-8"))
    return Calibration(doc)


def _dumps_pretty(obj: Any, indent: int = 0) -> str:
    """JSON text with objects one key per line and lists of numbers (and rows of matrices) on one
    line each — readable 4×4 transforms; strict JSON (no NaN)."""
    pad = "  " * indent

    def scalar(x: Any) -> str:
        return json.dumps(x, ensure_ascii=False, allow_nan=False)

    def is_scalar(x: object) -> bool:
        return not isinstance(x, (dict, list))

    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f'{pad}  {scalar(str(k))}: {_dumps_pretty(v, indent + 1)}' for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(obj, list):
        if all(is_scalar(x) for x in obj) and (all(isinstance(x, (int, float)) for x in obj) or len(obj) <= 8):
            return "[" + ", ".join(scalar(x) for x in obj) + "]"
        if not obj:
            return "[]"
        items = [f"{pad}  {_dumps_pretty(v, indent + 1)}" for v in obj]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return scalar(obj)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, val in pairs:
        if k in out:
            raise CalibrationFileError(f"duplicate key {k!r} in the JSON: the file was edited by hand; restore it")
        out[k] = val
    return out


def _no_constants(name: str) -> NoReturn:
    raise CalibrationFileError(f"{name} is not a valid number in a calibration file")


def read_calibration(path: StrPath, *, expect_serial: str | None = None) -> Calibration:
    """Read and verify a calibration file.

    Checks, in order: the file is JSON (strict: no NaN, no duplicate keys), the schema and every
    field (`validate_calibration`), the checksum, and — if ``expect_serial`` is given — that it
    belongs to that device.

    Raises
    ------
    CalibrationFileError
        Unreadable, not JSON, schema violated, or checksum mismatch (edited / corrupted).
    SerialNumberMismatch
        The file belongs to another device.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise CalibrationFileError(f"{p}: no such calibration file; give the path of the device's cal.json") from None
    except OSError as e:
        raise CalibrationFileError(f"{p}: cannot read it: {e.strerror or e}") from None
    try:
        doc = json.loads(raw.decode("utf-8"), object_pairs_hook=_no_duplicates, parse_constant=_no_constants)
    except UnicodeDecodeError as e:
        raise CalibrationFileError(f"{p}: not UTF-8 text ({e}); it is not a calibration file or it is corrupt") from None
    except json.JSONDecodeError as e:
        raise CalibrationFileError(f"{p}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno}); the file is "
                                   "corrupt or truncated: restore it or recalibrate") from None
    except RecursionError:
        raise CalibrationFileError(f"{p}: nested too deeply to be a calibration file; the file is corrupt") from None
    except CalibrationFileError as e:
        raise CalibrationFileError(f"{p}: {e}") from None
    try:
        validate_calibration(doc, require_checksum=True)
    except CalibrationFileError as e:
        raise CalibrationFileError(f"{p}: {e}") from None
    stored = doc["checksum"]["value"]
    actual = canonical_checksum(doc)
    if stored != actual:
        raise CalibrationFileError(
            f"{p}: checksum mismatch (stored {stored[:16]}…, content gives {actual[:16]}…): the file was edited or "
            "corrupted after it was written; restore the original or recalibrate — never edit a calibration by hand")
    cal = Calibration(doc)
    if expect_serial is not None and cal.serial_number != str(expect_serial):
        raise SerialNumberMismatch(
            f"{p}: this calibration belongs to device {cal.serial_number!r}"
            f"{' (' + cal.device_name + ')' if cal.device_name else ''}, not to {str(expect_serial)!r}: use the "
            f"calibration file of {str(expect_serial)!r}")
    return cal


# =============================================================================== exports
def _as_calibration(cal: Calibration | dict[str, Any]) -> Calibration:
    if isinstance(cal, Calibration):
        return cal
    if isinstance(cal, dict):
        validate_calibration(cal, require_checksum=False)
        return Calibration(cal)
    raise TypeError(f"expected a Calibration or its dict; got {type(cal).__name__}")


def export_opencv_yaml(path: StrPath, cal: Calibration | dict[str, Any]) -> Path:
    """Write the intrinsics as OpenCV FileStorage YAML (with ``cv2.FileStorage``), atomically.

    Nodes: ``image_width``, ``image_height`` (int), ``camera_matrix`` (3×3 double),
    ``distortion_coefficients`` (1×n double, OpenCV order), ``avg_reprojection_error`` (the true
    RMS, px), ``serial_number``, ``calibration_checksum``, ``calibration_time``.
    ``cv2.FileStorage(path, cv2.FILE_STORAGE_READ)`` reads it back.
    """
    import cv2

    cal = _as_calibration(cal)
    path = Path(path)
    cam = cal.camera
    K, dist = cam.to_opencv()
    # Written to memory by OpenCV, then to disk atomically like every artefact.
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    if not fs.isOpened():
        raise CalibrationFileError(f"{path}: OpenCV cannot open a FileStorage for writing")
    fs.write("calibration_time", cal.doc["provenance"]["created_utc"])
    fs.write("serial_number", cal.serial_number)
    fs.write("calibration_checksum", cal.checksum or "")
    fs.write("image_width", int(cam.width_px))
    fs.write("image_height", int(cam.height_px))
    fs.write("camera_matrix", np.asarray(K, dtype=np.float64))
    fs.write("distortion_coefficients", np.asarray(dist, dtype=np.float64).reshape(1, -1))
    fs.write("avg_reprojection_error", float(cal.doc["intrinsics"]["rms_px"]))
    atomic_write_text(path, fs.releaseAndGetString())
    return path


def _yaml_float(x: float) -> str:
    """A float that every YAML parser (1.1 and 1.2) reads as a float: always a '.', signed exponent."""
    x = float(x)
    if not math.isfinite(x):
        raise CalibrationFileError(f"cannot write a non-finite number {x} to camera_info YAML")
    s = repr(x)
    if "e" in s or "E" in s:
        mant, exp = s.lower().split("e")
        if "." not in mant:
            mant += ".0"
        if exp[0] not in "+-":
            exp = "+" + exp
        s = f"{mant}e{exp}"
    elif "." not in s:
        s += ".0"
    return s


def _yaml_matrix(name: str, rows: int, cols: int, data: ArrayLike) -> str:
    vals = ", ".join(_yaml_float(v) for v in np.asarray(data, dtype=float).ravel())
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{vals}]\n"


def export_ros_camera_info(path: StrPath, cal: Calibration | dict[str, Any], *, camera_name: str | None = None) -> Path:
    """Write ROS ``camera_info`` YAML (camera_calibration_parsers format), atomically.

    ``distortion_model`` is ``plumb_bob`` for 5 coefficients and ``rational_polynomial`` for 8.
    ``rectification_matrix`` is the identity (monocular). ``projection_matrix`` is ``[K | 0]``:
    the rectified image keeps the calibrated camera matrix (no new optimal matrix).
    ``camera_name`` defaults to the serial number (characters outside ``[A-Za-z0-9_]`` → ``_``).
    """
    cal = _as_calibration(cal)
    cam = cal.camera
    K, dist = cam.to_opencv()
    name = camera_name if camera_name is not None else re.sub(r"[^A-Za-z0-9_]", "_", cal.serial_number)
    if not re.fullmatch(r"[A-Za-z0-9_]+", name):
        raise CalibrationFileError(f"camera_name {name!r} must be letters, digits and '_' only")
    model = "plumb_bob" if dist.size == 5 else "rational_polynomial"
    P = np.zeros((3, 4))
    P[:, :3] = K
    text = (f"image_width: {cam.width_px}\n"
            f"image_height: {cam.height_px}\n"
            f"camera_name: \"{name}\"\n"                 # quoted: a serial 0123 is a string, not 83 (YAML 1.1 octal)
            + _yaml_matrix("camera_matrix", 3, 3, K)
            + f"distortion_model: {model}\n"
            + _yaml_matrix("distortion_coefficients", 1, dist.size, dist)
            + _yaml_matrix("rectification_matrix", 3, 3, np.eye(3))
            + _yaml_matrix("projection_matrix", 3, 4, P))
    path = Path(path)
    _atomic_write_bytes(path, text.encode("utf-8"))
    return path
