"""Point-cloud files: binary PLY and PCD with attributes, XYZ, E57 with the scan pose, LAS / LAZ,
ROS 2 bags (MCAP) of PointCloud2 — writers and readers.

A cloud is exchanged as a dict of arrays: ``xyz`` (N, 3) float64 in metres (body frame) and
any per-point attributes of length N (``intensity``, ``sigma_m``, ``range_m``, ``frame``,
``row_px`` …).

- **PLY** (binary little endian) through Open3D's tensor API, which keeps every attribute
  (the legacy API drops them); positions are stored as float64.
- **E57** through pye57: cartesian x/y/z (float64) and intensity, with the scan's pose
  (rotation quaternion w, x, y, z and translation) in the scan header; other attributes are not
  part of the E57 standard and are not written.
- **LAS 1.4** (point format 6) through laspy: x/y/z as scaled integers (scale 1e-5 m = 0.01 mm)
  and intensity (uint16); other attributes go to extra bytes. **LAZ** is the same, compressed
  by laspy's lazrs backend.
- **PCD** (binary), **XYZ** (ASCII), **ROS 2 bags** (``.mcap``), float32 coordinates relative to
  an offset (PLY, PCD: ``float32=True``) and normals (``normals=True``, any format): see
  `ulscal.io.cloud_formats`. A float32 file records its ``coordinate_offset_m`` in its header and
  in the ``.meta.json`` sidecar; `read_cloud` adds it back.

`write_cloud_chunks` writes a cloud held as a list of chunks without joining them: PLY, PCD and
XYZ are streamed by numpy (PLY in the layout Open3D writes, a few times faster than Open3D's
writer for clouds of millions of points), E57, LAS, LAZ and bags join the chunks and use
`write_cloud`.

Every format is written atomically: into a hidden temp file beside the target with the target's
suffix (``.NAME.tmp-XXXXXXXX.las``: the libraries pick the format from the name), fsync'ed and
renamed onto it, together with any sidecar files (``sidecars=``, e.g. the ``.meta.json`` of
``ulscal convert``) in the order of `ulscal.io.files.atomic_paths`. A failure, KeyboardInterrupt
or SIGTERM leaves the previous file (and sidecars) as they were and no temp file.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ulscal.errors import UlscalError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Mapping

    from _typeshed import StrPath
    from numpy.typing import ArrayLike

    #: A PLY header element: ``(name, count, [(property, numpy type code, or None for a list)])``.
    _PlyElement = tuple[str, int, list[tuple[str, str | None]]]

__all__ = ["write_cloud", "write_cloud_chunks", "read_cloud", "check_cloud_options", "CloudFormatError",
           "CLOUD_FORMATS"]


class CloudFormatError(UlscalError, ValueError):
    """Unknown cloud format, or a file that is not a readable cloud."""


def _check(cloud: dict[str, Any]) -> int:
    xyz = np.asarray(cloud.get("xyz"))
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise CloudFormatError(f"cloud['xyz'] must be (N, 3); got {xyz.shape}")
    n: int = xyz.shape[0]
    for k, v in cloud.items():
        if np.asarray(v).shape[:1] != (n,):
            raise CloudFormatError(f"attribute {k!r} has {np.asarray(v).shape[0]} values for {n} points")
    return n


#: The cloud formats `write_cloud` writes and `read_cloud` reads, by suffix.
CLOUD_FORMATS = (".ply", ".pcd", ".xyz", ".e57", ".las", ".laz", ".mcap")
_STREAMED = (".ply", ".pcd", ".xyz")


def write_cloud(path: StrPath, cloud: dict[str, Any], *, T_world_body: ArrayLike | None = None,
                sidecars: Mapping[StrPath, str | bytes] | None = None, float32: bool | None = None,
                normals: bool = False, bag_messages: str = "profile", frame_id: str | None = None) -> Path:
    """Write a cloud; the format follows the suffix (`CLOUD_FORMATS`: .ply, .pcd, .xyz, .e57,
    .las, .laz, .mcap).

    Every format is written into a hidden temp file in the same folder (with the same suffix),
    fsync'ed and renamed onto ``path`` (`ulscal.io.files.atomic_paths`): the file is the
    previous one or the complete new one, never partial, also on KeyboardInterrupt / SIGTERM.

    ``T_world_body`` (4×4) is the scan's pose, stored in the E57 scan header (and ignored by the
    other formats, whose points stay in the body frame). ``sidecars`` (path → bytes or str) are
    files that describe the cloud, e.g. its ``.meta.json``: written with it, all or none, in the
    order of `atomic_paths` (a stale sidecar never sits beside a new cloud).

    ``float32`` (PLY, PCD): coordinates as float32 relative to the cloud's rounded mean, recorded
    as ``coordinate_offset_m`` in the header and in a ``.meta.json`` sidecar; None (default):
    PCD float32 where every point lies within 100 m of the offset (< 10 µm), else float64; the
    other formats as they are (PLY float64). ``normals``: add
    ``nx ny nz`` estimated by Open3D. ``bag_messages`` (``"profile"`` or ``"scan"``) and
    ``frame_id`` (default ``ulscal_body``): the PointCloud2 messages of a ``.mcap`` bag
    (`ulscal.io.cloud_formats`)."""
    path = Path(path)
    _check(cloud)
    writer = _writer(path, float32, bag_messages)
    if normals or path.suffix.lower() in (".pcd", ".xyz") or float32:
        return write_cloud_chunks(path, [cloud], T_world_body=T_world_body, sidecars=sidecars, float32=float32,
                                  normals=normals, bag_messages=bag_messages, frame_id=frame_id)
    assert writer is not None  # only .pcd and .xyz have no writer, and they were written above
    with _atomic_cloud(path, sidecars) as tmp:
        if writer is _write_e57:
            writer(tmp, cloud, T_world_body)
        elif writer is _write_bag:
            writer(path, tmp, cloud, per=bag_messages, frame_id=frame_id)
        else:
            writer(tmp, cloud)
    return path


def check_cloud_options(path: StrPath, *, float32: bool | None = None, bag_messages: str = "profile") -> None:
    """A `CloudFormatError` for an unknown format or options it does not take (checked before
    any work, e.g. by ``ulscal convert``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_FORMATS:
        raise CloudFormatError(f"{path}: unknown cloud format {suffix!r}; use {', '.join(CLOUD_FORMATS)}")
    if float32 and suffix not in (".ply", ".pcd"):
        raise CloudFormatError(f"{path}: float32 coordinates are written to .ply and .pcd only, not {suffix!r}")
    if bag_messages not in ("profile", "scan"):
        raise CloudFormatError(f"{path}: bag messages per {bag_messages!r}; use 'profile' or 'scan'")


def _writer(path: Path, float32: bool | None = None, bag_messages: str = "profile") -> Callable[..., None] | None:
    """The writer of ``path``'s format (None for those only `write_cloud_chunks` streams)."""
    check_cloud_options(path, float32=float32, bag_messages=bag_messages)
    suffix = path.suffix.lower()
    writers: dict[str, Callable[..., None]] = {".ply": _write_ply, ".e57": _write_e57, ".las": _write_las,
                                               ".laz": _write_las, ".mcap": _write_bag}
    return writers.get(suffix)


def _write_bag(path: Path, tmp: Path, cloud: dict[str, Any], **options: Any) -> None:
    from ulscal.io.cloud_formats import write_bag

    write_bag(path, tmp, cloud, **options)


@contextlib.contextmanager
def _atomic_cloud(path: Path, sidecars: Mapping[StrPath, str | bytes] | None,
                  offset: np.ndarray | None = None) -> Iterator[Path]:
    """A temp path for the cloud; on a clean exit the sidecars are written beside their own
    temp paths and everything is committed together (`atomic_paths`, mode 0o644). A float32
    cloud's ``offset`` is added to its ``.meta.json`` sidecars as ``coordinate_offset_m``."""
    from ulscal.io.files import atomic_paths

    files = {Path(k): v for k, v in (sidecars or {}).items()}
    if offset is not None:
        files = {k: _with_offset(k, v, offset) for k, v in files.items()}
    with atomic_paths(path, *files, mode=0o644) as temps:
        yield temps[0]
        for tmp, data in zip(temps[1:], files.values()):
            tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else bytes(data))


def _with_offset(path: Path, data: str | bytes, offset: np.ndarray) -> str | bytes:
    if not path.name.endswith(".meta.json"):
        return data
    from ulscal.io.cloud_meta import cloud_meta_text

    doc = json.loads(data)
    if not isinstance(doc, dict):
        raise CloudFormatError(f"{path}: the metadata sidecar is not a JSON object")
    return cloud_meta_text({**doc, "coordinate_offset_m": [float(v) for v in offset]})


def write_cloud_chunks(path: StrPath, chunks: Iterable[dict[str, Any]], *, T_world_body: ArrayLike | None = None,
                       sidecars: Mapping[StrPath, str | bytes] | None = None, float32: bool | None = None,
                       normals: bool = False, bag_messages: str = "profile", frame_id: str | None = None) -> Path:
    """Write a cloud given as a sequence of chunks, each a dict like `write_cloud`'s with the
    same keys (in the same order) and kinds of values.

    PLY and PCD are streamed chunk by chunk — binary little endian, ``x y z`` (``double``, or
    ``float`` relative to the offset with ``float32``) and float attributes as ``double``,
    integer and boolean attributes as ``int`` (int32; values outside its range are refused), for
    PLY the layout Open3D writes and reads; XYZ as ASCII lines. Memory: the chunks plus one
    chunk's record array (with ``normals``: a normal per point). E57, LAS, LAZ and bags join the
    chunks and call `write_cloud` (``T_world_body``, ``bag_messages``, ``frame_id`` as there).
    Every format goes through a temp file, fsync and rename, with its ``sidecars``, as in
    `write_cloud`: the file is the previous one or the complete new one.
    """

    path = Path(path)
    chunks = list(chunks)
    if not chunks:
        raise CloudFormatError(f"{path}: no chunks to write")
    keys = list(chunks[0])
    if "xyz" not in keys:
        raise CloudFormatError(f"{path}: a cloud chunk needs 'xyz'; got keys {keys}")
    for k, c in enumerate(chunks):
        if list(c) != keys:
            raise CloudFormatError(f"{path}: chunk {k} has keys {list(c)}, chunk 0 has {keys}")
        _check(c)
    from ulscal.io import cloud_formats as cf

    suffix = path.suffix.lower()
    _writer(path, float32, bag_messages)
    if normals:
        chunks = cf.add_normals(chunks)
    if suffix not in _STREAMED:
        return write_cloud(path, {k: np.concatenate([np.asarray(c[k]) for c in chunks]) for k in chunks[0]},
                           T_world_body=T_world_body, sidecars=sidecars, bag_messages=bag_messages,
                           frame_id=frame_id)
    auto = float32 is None and suffix == ".pcd"
    offset = cf.coordinate_offset(path, chunks, required=not auto) if float32 or auto else None
    float32 = offset is not None
    with _atomic_cloud(path, sidecars, offset) as tmp, open(tmp, "wb") as f:
        if suffix == ".xyz":
            cf.write_xyz_chunks(path, f, chunks)
        else:
            fields = cf.record_layout(path, chunks, float32=float32)
            n = sum(np.asarray(c["xyz"]).shape[0] for c in chunks)
            f.write((cf.ply_header if suffix == ".ply" else cf.pcd_header)(n, fields, offset))
            cf.stream_records(path, f, chunks, fields, np.zeros(3) if offset is None else offset)
    return path


def read_cloud(path: StrPath) -> dict[str, Any]:
    """Read a cloud written by `write_cloud` (or any PLY/PCD/XYZ/E57/LAS/LAZ with x, y, z, or
    ROS 2 bag of PointCloud2); the coordinate offset of a float32 file is added back."""
    from ulscal.io import cloud_formats as cf

    path = Path(path)
    if not path.exists():
        raise CloudFormatError(f"{path}: no such file")
    suffix = path.suffix.lower()
    readers: dict[str, Callable[[Path], dict[str, Any]]] = {
        ".ply": _read_ply, ".pcd": cf.read_pcd, ".xyz": cf.read_xyz, ".e57": _read_e57, ".las": _read_las,
        ".laz": _read_las, ".mcap": cf.read_bag}
    if suffix not in readers:
        raise CloudFormatError(f"{path}: unknown cloud format {suffix!r}; use {', '.join(CLOUD_FORMATS)}")
    try:
        return readers[suffix](path)
    except CloudFormatError:
        raise
    except Exception as e:   # the libraries raise many types for a corrupt file
        raise CloudFormatError(f"{path}: not a readable {suffix[1:].upper()} cloud: {e}") from None


# ----------------------------------------------------------------------------- PLY
def _write_ply(path: Path, cloud: dict[str, Any]) -> None:
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud(o3d.core.Device("CPU:0"))
    # open3d's stubs give Tensor's dtype and device no defaults, and write_point_cloud a PathLike only
    pc.point.positions = o3d.core.Tensor(np.asarray(cloud["xyz"], dtype=np.float64))  # type: ignore[call-overload]
    for k, v in cloud.items():
        if k == "xyz":
            continue
        a = np.asarray(v)
        a = a.astype(np.float64 if a.dtype.kind == "f" else np.int32).reshape(-1, 1)
        pc.point[k] = o3d.core.Tensor(a)  # type: ignore[call-overload]  # stubs: as above
    if not o3d.t.io.write_point_cloud(str(path), pc, write_ascii=False):  # type: ignore[arg-type]  # as above
        raise CloudFormatError(f"{path}: Open3D could not write the PLY file")


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": None}
_PLY_MAX_HEADER = 1 << 16


def _ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int, np.ndarray]:
    """``(format, elements, body offset, coordinate offset (3,))`` of a PLY file; ``elements`` is a list of
    ``(name, count, [(prop, numpy type code) | (prop, None) for a list property])``."""
    end = data.find(b"end_header", 0, _PLY_MAX_HEADER)
    if not data.startswith(b"ply") or end < 0:
        raise CloudFormatError(f"{path}: not a PLY file (no 'ply' … 'end_header' header)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise CloudFormatError(f"{path}: the PLY header is cut off")
    from ulscal.io.cloud_formats import header_offset

    fmt: str | None = None
    elements: list[_PlyElement] = []
    offset = np.zeros(3)
    for raw in data[:end].decode("ascii", "replace").splitlines()[1:]:
        w = raw.split()
        if w and w[0] == "comment" and header_offset(raw) is not None:
            offset = header_offset(raw)
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) >= 2:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _PLY_TYPES:
            elements[-1][2].append((w[2], _PLY_TYPES[w[1]]))
        elif w[0] == "property" and elements and len(w) == 5 and w[1] == "list":
            elements[-1][2].append((w[4], None))
        else:
            raise CloudFormatError(f"{path}: PLY header line {raw.strip()!r} is not understood")
    if fmt not in _PLY_FORMATS:
        raise CloudFormatError(f"{path}: PLY format {fmt!r}: ulscal reads ascii, binary_little_endian and "
                               "binary_big_endian")
    return fmt, elements, nl + 1, offset


def _read_ply(path: StrPath) -> dict[str, Any]:
    """Read the vertex element of a PLY file strictly: every promised vertex must be there and
    parse (a truncated or malformed file is an error, never points at zero); every vertex
    property becomes an attribute of its own name (``nx``, ``red`` …), ``x y z`` the points."""
    path = Path(path)
    data = path.read_bytes()
    fmt, elements, off, offset = _ply_header(path, data)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise CloudFormatError(f"{path}: no vertex element in the PLY file")
    endian = _PLY_FORMATS[fmt]
    k = names.index("vertex")
    name, n, props = elements[k]
    if any(t is None for _, t in props):
        raise CloudFormatError(f"{path}: a list property in the vertex element is not a point cloud")
    if not {"x", "y", "z"} <= {p for p, _ in props}:
        raise CloudFormatError(f"{path}: the PLY vertices have no x, y, z")
    if endian is None:
        rows = _ply_ascii_rows(path, data, off, elements[:k], n, len(props))
        cols = {p: rows[:, i] for i, (p, _) in enumerate(props)}
    else:
        for before in elements[:k]:
            if any(t is None for _, t in before[2]):
                raise CloudFormatError(f"{path}: a list element before the vertices: not a point cloud ulscal reads")
            off += before[1] * np.dtype([(p, endian + cast(str, t)) for p, t in before[2]]).itemsize  # no list: checked
        dt = np.dtype([(p, endian + cast(str, t)) for p, t in props])  # no list property: checked above
        need = n * dt.itemsize
        if len(data) - off < need:
            have = max(0, len(data) - off) // dt.itemsize if dt.itemsize else 0
            raise CloudFormatError(f"{path}: truncated PLY: the header promises {n} vertices, the file holds "
                                   f"{have}; the file is damaged (copy it again or re-export it)")
        rec = np.frombuffer(data, dtype=dt, count=n, offset=off)
        cols = {p: rec[p] for p, _ in props}
    out = {"xyz": np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64) + offset}
    for p, t in props:
        if p not in ("x", "y", "z"):
            out[p] = cols[p].astype(np.dtype(t).newbyteorder("="))
    return out


def _ply_ascii_rows(path: Path, data: bytes, off: int, before: list[_PlyElement], n: int, n_props: int) -> np.ndarray:
    lines = data[off:].decode("ascii", "replace").splitlines()
    lines = [ln for ln in lines if ln.strip()]
    skip = sum(e[1] for e in before)
    body = lines[skip:skip + n]
    if len(body) < n:
        raise CloudFormatError(f"{path}: truncated PLY: the header promises {n} vertices, the file holds "
                               f"{len(body)}")
    try:
        rows = np.array([[float(v) for v in ln.split()] for ln in body], dtype=np.float64) if n else \
            np.zeros((0, n_props))
    except ValueError as e:
        raise CloudFormatError(f"{path}: malformed ASCII PLY vertex ({e})") from None
    if rows.ndim != 2 or rows.shape[1] != n_props:
        raise CloudFormatError(f"{path}: malformed ASCII PLY: vertices must have {n_props} values each")
    return rows


# ----------------------------------------------------------------------------- E57
def _write_e57(path: Path, cloud: dict[str, Any], T_world_body: ArrayLike | None) -> None:
    import pye57

    from ulscal.geometry.transforms import quat_from_R

    xyz = np.asarray(cloud["xyz"], dtype=np.float64)
    data = {"cartesianX": xyz[:, 0].copy(), "cartesianY": xyz[:, 1].copy(), "cartesianZ": xyz[:, 2].copy()}
    if "intensity" in cloud:
        data["intensity"] = np.asarray(cloud["intensity"], dtype=np.float64)
    T = np.eye(4) if T_world_body is None else np.asarray(T_world_body, dtype=np.float64)
    q = quat_from_R(T[:3, :3])                       # (x, y, z, w)
    from ulscal.io.files import signals_held

    with signals_held():                             # a KeyboardInterrupt inside pye57 crashes its close
        e = pye57.E57(str(path), mode="w")
        try:
            e.write_scan_raw(data, name="ulscal scan", rotation=np.array([q[3], q[0], q[1], q[2]]),
                             translation=T[:3, 3])
        finally:
            e.close()


def _read_e57(path: Path) -> dict[str, Any]:
    import pye57

    from ulscal.geometry.transforms import transform_from_quat
    from ulscal.io.files import signals_held

    with signals_held():                             # as in _write_e57
        e = pye57.E57(str(path))
        try:
            raw = e.read_scan_raw(0)
            header = e.get_header(0)
            w, x, y, z = header.rotation
            translation = np.asarray(header.translation, dtype=np.float64)
        finally:
            e.close()
    out = {"xyz": np.column_stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]]).astype(np.float64)}
    if "intensity" in raw:
        out["intensity"] = np.asarray(raw["intensity"], dtype=np.float64)
    out["_T_world_body"] = transform_from_quat([x, y, z, w], translation)
    return out


# ----------------------------------------------------------------------------- LAS
_LAS_SCALE = 1e-5


def _write_las(path: Path, cloud: dict[str, Any]) -> None:
    import laspy

    xyz = np.asarray(cloud["xyz"], dtype=np.float64)
    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.scales = np.array([_LAS_SCALE] * 3)
    hdr.offsets = np.floor(xyz.min(axis=0)) if xyz.size else np.zeros(3)
    extras = [k for k in cloud if k not in ("xyz", "intensity")]
    for k in extras:
        hdr.add_extra_dim(laspy.ExtraBytesParams(name=k, type=np.float64))
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if "intensity" in cloud:
        las.intensity = np.clip(np.rint(np.asarray(cloud["intensity"], dtype=np.float64)), 0, 65535).astype(np.uint16)
    for k in extras:
        las[k] = np.asarray(cloud[k], dtype=np.float64)
    las.write(str(path))


def _read_las(path: Path) -> dict[str, Any]:
    import laspy

    las = laspy.read(str(path))
    out = {"xyz": np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64),
           "intensity": np.asarray(las.intensity).astype(np.float64)}
    for dim in las.point_format.extra_dimension_names:
        out[dim] = np.asarray(las[dim])
    return out
