r"""The report's inputs: a scan cloud (checked) and its metadata sidecar.

A cloud is read with `ulscal.io.clouds.read_cloud` (PLY / E57 / LAS): ``xyz`` (N, 3) in the body
frame, metres, and optional per-point attributes (``sigma_m``, ``range_m``, ``frame``,
``row_px``, ``intensity``, ``incidence_rad`` …). The checks here turn every way a cloud can be
unusable into a `CloudInputError` naming the file and the problem; rows with non-finite
coordinates are dropped (and counted), attributes that do not make sense (a ``sigma_m`` that is
not positive and finite, say) are ignored with a note rather than trusted.

The sidecar written by ``ulscal convert`` is ``<cloud>.meta.json`` (looked for as
``cloud.ply.meta.json`` and as ``cloud.meta.json``), schema ``ulscal.cloudmeta/1``::

    {"schema": "ulscal.cloudmeta/1", "device_serial", "device_name", "calibration_checksum",
     "water": {"temperature_c", "salinity_psu", "n_water"}, "software_version", "created_utc",
     "source", "n_points", "n_profiles"}

A missing sidecar is not an error: the report header then says ``"unknown"``. A sidecar that is
present but unreadable, not JSON, or of another schema raises `MetaError`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ulscal.errors import read_json_object
from ulscal.io.cloud_meta import CLOUD_META_SCHEMA
from ulscal.metrology.errors import CloudInputError, MetaError

__all__ = ["Scan", "load_scan", "load_meta", "find_meta", "META_SCHEMA", "MIN_POINTS", "UNKNOWN"]

META_SCHEMA = CLOUD_META_SCHEMA            # the sidecar format is `ulscal.io.cloud_meta`
MIN_POINTS = 1000
UNKNOWN = "unknown"
_META_KEYS = ("device_serial", "device_name", "calibration_checksum", "software_version", "created_utc",
              "source", "n_points", "n_profiles", "blur_correction")


@dataclass
class Scan:
    """A checked scan.

    Attributes
    ----------
    path : Path
    xyz : ndarray, shape (N, 3)
        Body frame, m (finite).
    attributes : dict of str → ndarray (N,)
        The usable per-point attributes.
    meta : dict
        Header fields (``"unknown"`` where the sidecar is missing or silent); ``water`` is a dict.
    meta_path : Path or None
        The sidecar read, if any.
    sha256 : str
        Of the cloud file.
    notes : list of str
        What was dropped or ignored.
    """

    path: Path
    xyz: np.ndarray
    attributes: dict
    meta: dict
    meta_path: Path | None
    sha256: str
    notes: list = field(default_factory=list)

    def attr(self, name: str):
        """The attribute (N,) or None."""
        return self.attributes.get(name)


def find_meta(cloud_path) -> Path | None:
    """The sidecar of a cloud file, if one exists (``<cloud>.meta.json`` or ``<stem>.meta.json``)."""
    p = Path(cloud_path)
    for cand in (p.with_name(p.name + ".meta.json"), p.with_suffix(".meta.json")):
        if cand.exists():
            return cand
    return None


def load_meta(path) -> dict:
    """Read and check a sidecar; returns the header fields (``"unknown"`` for missing keys).

    Raises
    ------
    MetaError
        Unreadable, not JSON, not an object, or another schema.
    """
    path = Path(path)
    if not path.exists():
        raise MetaError(f"{path}: no such metadata file")
    doc = read_json_object(path, MetaError, "cloud metadata file")
    if doc.get("schema") != META_SCHEMA:
        raise MetaError(f"{path}: metadata schema is {doc.get('schema')!r}, expected {META_SCHEMA!r}")
    out = {k: doc.get(k, UNKNOWN) if doc.get(k) is not None else UNKNOWN for k in _META_KEYS}
    w = doc.get("water")
    if w is not None and not isinstance(w, dict):
        raise MetaError(f"{path}: 'water' must be an object with temperature_c, salinity_psu, n_water; got {w!r}")
    w = w or {}
    out["water"] = {k: (w.get(k) if w.get(k) is not None else UNKNOWN) for k in ("temperature_c", "salinity_psu", "n_water")}
    return out


def _unknown_meta() -> dict:
    return {**{k: UNKNOWN for k in _META_KEYS},
            "water": {k: UNKNOWN for k in ("temperature_c", "salinity_psu", "n_water")}}


def _check_meta_fits(meta: dict, meta_path, cloud_path, n_points: int) -> None:
    """A sidecar that states its cloud's point count must state this cloud's: else it belongs to
    another cloud, and the report's header (device, calibration, water) would be another's."""
    stated = meta.get("n_points")
    if isinstance(stated, bool) or not isinstance(stated, int):
        return
    if stated != n_points:
        where = meta_path if meta_path is not None else "the metadata given"
        raise MetaError(f"{where} describes a cloud of {stated} points (source {meta.get('source', 'unknown')}), "
                        f"but {cloud_path} holds {n_points}: it is the sidecar of another cloud; give this cloud's "
                        "own <cloud>.meta.json, or none (the header then says unknown)")


def load_scan(path, meta=None, *, min_points: int = MIN_POINTS) -> Scan:
    """Read and check a cloud and its metadata.

    Parameters
    ----------
    path : str or Path
        PLY, E57 or LAS cloud (body frame, m).
    meta : str or Path or dict, optional
        The sidecar to use (a file, or an already-read dict); default: `find_meta`.
    min_points : int
        Fewest usable points.

    Raises
    ------
    CloudInputError
        Missing or unreadable file, no points, too few finite points, attributes whose length
        differs from the point count.
    MetaError
        A sidecar that is present but malformed, or that states another point count than the
        cloud's (the sidecar of another cloud).
    """
    from ulscal.io.clouds import CloudFormatError, read_cloud

    path = Path(path)
    if not path.exists():
        raise CloudInputError(f"{path}: no such cloud file")
    try:
        raw = read_cloud(path)
    except CloudFormatError as e:
        raise CloudInputError(str(e)) from None
    xyz = np.asarray(raw.get("xyz"), dtype=float)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise CloudInputError(f"{path}: points must have shape (N, 3); got {xyz.shape}")
    n = xyz.shape[0]
    if n == 0:
        raise CloudInputError(f"{path}: the cloud holds no points")
    notes = []
    finite = np.all(np.isfinite(xyz), axis=1)
    if not finite.all():
        notes.append(f"{int((~finite).sum())} of {n} points with non-finite coordinates dropped")
    if finite.sum() < min_points:
        raise CloudInputError(f"{path}: only {int(finite.sum())} usable points (need at least {min_points} "
                              f"for a jig report)")
    attrs = {}
    for k, v in raw.items():
        if k == "xyz" or k.startswith("_"):
            continue
        a = np.asarray(v)
        if a.ndim != 1 or a.shape[0] != n:
            raise CloudInputError(f"{path}: attribute {k!r} has shape {a.shape} for {n} points")
        attrs[k] = a[finite]
    for k in ("sigma_m", "range_m"):
        if k in attrs:
            a = attrs[k].astype(float)
            if not (np.all(np.isfinite(a)) and np.all(a > 0)):
                notes.append(f"attribute {k!r} ignored: it holds values that are not finite and positive")
                del attrs[k]
            else:
                attrs[k] = a
    if "incidence_rad" in attrs:
        a = attrs["incidence_rad"].astype(float)
        if not (np.all(np.isfinite(a)) and np.all((a >= 0) & (a <= np.pi / 2 + 1e-9))):
            notes.append("attribute 'incidence_rad' ignored: values outside [0, π/2]")
            del attrs["incidence_rad"]
        else:
            attrs["incidence_rad"] = a
    if "frame" in attrs:
        attrs["frame"] = np.rint(attrs["frame"].astype(float)).astype(np.int64)
    if isinstance(meta, dict):
        meta_d, meta_path = meta, None
    else:
        meta_path = Path(meta) if meta is not None else find_meta(path)
        if meta_path is None:
            meta_d = _unknown_meta()
            notes.append("no metadata sidecar: device, calibration and water are unknown")
        else:
            meta_d = load_meta(meta_path)
    _check_meta_fits(meta_d, meta_path, path, n)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return Scan(path, xyz[finite], attrs, meta_d, meta_path, h.hexdigest(), notes)
