"""Streamed and exchange cloud formats of `ulscal.io.clouds`: PCD, XYZ, ROS 2 bags (MCAP),
float32 coordinates relative to an offset, and normals.

- **PCD** (v0.7, ``DATA binary``): ``x y z`` then every attribute (float → ``F 8``, integer and
  boolean → ``I 4``); Open3D and PCL read it.
- **XYZ** (ASCII): one point a line, ``x y z`` (µm, ``%.6f``) then the attributes; the first line
  is a ``#`` comment naming the columns (``numpy.loadtxt`` skips it).
- **float32** (PLY and PCD, ``float32=True``; the default of PCD where it keeps < 10 µm, as
  Open3D's legacy reader reads float32 PCD positions only): ``x y z`` stored as float32 relative to the
  ``coordinate_offset_m`` — the cloud's mean rounded to whole metres — recorded in the header
  (``comment ulscal coordinate_offset_m X Y Z`` in PLY, ``# ulscal coordinate_offset_m X Y Z`` in
  PCD) and in the ``.meta.json`` sidecar; `ulscal.io.clouds.read_cloud` adds it back. Refused when
  a point lies ``FLOAT32_MAX_SPAN_M`` or more from the offset (float32 keeps < 10 µm within).
- **ROS 2 bag** (``.mcap``, one MCAP file as rosbags writes it, no ROS install needed):
  ``sensor_msgs/msg/PointCloud2`` on ``/ulscal/points``, fields ``x y z intensity range sigma``
  (float32; NaN where the cloud lacks the attribute), one message per profile (``frame``
  attribute) or one per scan; ``header.frame_id`` ``ulscal_body`` unless given; stamps from a
  ``timestamp_us`` attribute if the cloud carries one, else 0.
- **normals** (``normals=True``): estimated by Open3D (30 nearest neighbours), oriented towards
  the body origin, stored as attributes ``nx ny nz``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ulscal.io.clouds import CloudFormatError

__all__ = ["FLOAT32_MAX_SPAN_M", "BAG_TOPIC", "BAG_FRAME_ID", "coordinate_offset", "add_normals",
           "record_layout", "stream_records", "ply_header", "pcd_header", "write_xyz_chunks", "read_xyz",
           "read_pcd", "write_bag", "read_bag", "decode_pointcloud2", "header_offset"]

#: float32 coordinates are refused this far (m) or farther from the offset (ulp/2 < 4 µm within).
FLOAT32_MAX_SPAN_M = 100.0
BAG_TOPIC = "/ulscal/points"
BAG_FRAME_ID = "ulscal_body"
_OFFSET_TAG = "ulscal coordinate_offset_m"


# ----------------------------------------------------------------------------- offset, normals
def coordinate_offset(path, chunks, *, required: bool = True):
    """The float32 offset of a cloud given as chunks: its mean rounded to whole metres; if a
    point lies `FLOAT32_MAX_SPAN_M` or more from it, a `CloudFormatError` (``required``) or None."""
    n = sum(np.asarray(c["xyz"]).shape[0] for c in chunks)
    total = sum(np.asarray(c["xyz"], dtype=np.float64).sum(axis=0) for c in chunks)
    offset = np.round(total / n) if n else np.zeros(3)
    span = max((float(np.abs(np.asarray(c["xyz"], dtype=np.float64) - offset).max(initial=0.0)) for c in chunks),
               default=0.0)
    if not span < FLOAT32_MAX_SPAN_M:
        if not required:
            return None
        raise CloudFormatError(f"{path}: a point lies {span:.1f} m from the cloud's mean {offset.tolist()}: float32 "
                               f"coordinates keep < 10 µm only within {FLOAT32_MAX_SPAN_M:g} m; write float64")
    return offset + 0.0                                # no -0.0 in the header


def header_offset(line: str):
    """The offset (3,) of a header comment line ``… ulscal coordinate_offset_m X Y Z``, else None."""
    if _OFFSET_TAG not in line:
        return None
    try:
        return np.array([float(v) for v in line.split(_OFFSET_TAG, 1)[1].split()[:3]], dtype=np.float64)
    except ValueError:
        raise CloudFormatError(f"malformed coordinate offset comment {line.strip()!r}") from None


def _offset_text(offset) -> str:
    return f"{_OFFSET_TAG} " + " ".join(repr(float(v)) for v in offset)


def add_normals(chunks) -> list[dict]:
    """The chunks with attributes ``nx ny nz``: normals estimated by Open3D over the whole cloud
    (30 nearest neighbours), oriented towards the body origin (the scanner)."""
    import open3d as o3d

    xyz = np.concatenate([np.asarray(c["xyz"], dtype=np.float64) for c in chunks])
    centre = xyz.mean(axis=0) if xyz.size else np.zeros(3)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz - centre))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=30))
    pc.orient_normals_towards_camera_location(-centre)
    nrm = np.asarray(pc.normals)
    out, start = [], 0
    for c in chunks:
        m = np.asarray(c["xyz"]).shape[0]
        out.append({**{k: v for k, v in c.items() if k not in ("nx", "ny", "nz")},
                    "nx": nrm[start:start + m, 0], "ny": nrm[start:start + m, 1], "nz": nrm[start:start + m, 2]})
        start += m
    return out


# ----------------------------------------------------------------------------- binary records
def record_layout(path, chunks, *, float32: bool) -> list[tuple[str, str]]:
    """``[(name, numpy type)]`` of the binary records of PLY and PCD: ``x y z`` (``<f4`` or
    ``<f8``), float attributes ``<f8``, integer and boolean attributes ``<i4``."""
    keys = list(chunks[0])
    coord = "<f4" if float32 else "<f8"
    fields = [("x", coord), ("y", coord), ("z", coord)]
    for k in keys:
        if k == "xyz":
            continue
        kinds = {np.asarray(c[k]).dtype.kind for c in chunks}
        if kinds <= set("f"):
            fields.append((k, "<f8"))
        elif kinds <= set("iub"):
            fields.append((k, "<i4"))
        else:
            raise CloudFormatError(f"{path}: attribute {k!r} must be all float or all integer; got kinds {kinds}")
        if not k.isidentifier():
            raise CloudFormatError(f"{path}: attribute name {k!r} is not a valid field name")
    return fields


def stream_records(path, f, chunks, fields, offset) -> None:
    """Write the chunks to the open file ``f`` as packed records of ``fields`` (`record_layout`),
    ``x y z`` less ``offset``; an integer attribute outside the int32 range is refused."""
    dt = np.dtype(fields)
    lim = np.iinfo(np.int32)
    for c in chunks:
        xyz = np.asarray(c["xyz"], dtype=np.float64) - offset
        rec = np.empty(xyz.shape[0], dtype=dt)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        for k, t in fields[3:]:
            a = np.asarray(c[k])
            if t == "<i4" and a.size and (a.min() < lim.min or a.max() > lim.max):
                raise CloudFormatError(f"{path}: integer attribute {k!r} exceeds the int32 range")
            rec[k] = a
        f.write(rec.data)


def ply_header(n: int, fields, offset) -> bytes:
    names = {"<f4": "float", "<f8": "double", "<i4": "int"}
    comment = "" if offset is None else f"comment {_offset_text(offset)}\n"
    return ("ply\nformat binary_little_endian 1.0\ncomment Created by ulscal\n" + comment + f"element vertex {n}\n"
            + "".join(f"property {names[t]} {name}\n" for name, t in fields) + "end_header\n").encode("ascii")


def pcd_header(n: int, fields, offset) -> bytes:
    size = {"<f4": ("4", "F"), "<f8": ("8", "F"), "<i4": ("4", "I")}
    comment = "" if offset is None else f"# {_offset_text(offset)}\n"
    return ("# .PCD v0.7 - Point Cloud Data file format (written by ulscal)\n" + comment + "VERSION 0.7\n"
            f"FIELDS {' '.join(k for k, _ in fields)}\nSIZE {' '.join(size[t][0] for _, t in fields)}\n"
            f"TYPE {' '.join(size[t][1] for _, t in fields)}\nCOUNT {' '.join('1' for _ in fields)}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n").encode("ascii")


def read_pcd(path) -> dict:
    """A PCD file (``DATA ascii`` or ``binary``, COUNT 1 fields with ``x y z``), the offset of
    ulscal's header comment added back."""
    path = Path(path)
    data = path.read_bytes()
    head, offset, pos = {}, np.zeros(3), 0
    while "DATA" not in head:
        nl = data.find(b"\n", pos)
        if nl < 0 or pos > 1 << 16:
            raise CloudFormatError(f"{path}: not a PCD file (no DATA line in the header)")
        line = data[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if line.startswith("#"):
            got = header_offset(line)
            offset = offset if got is None else got
        elif line:
            w = line.split()
            head[w[0].upper()] = w[1:]
    names, n = head.get("FIELDS", []), int(head.get("POINTS", ["0"])[0])
    if not {"x", "y", "z"} <= set(names) or any(c != "1" for c in head.get("COUNT", ["1"] * len(names))):
        raise CloudFormatError(f"{path}: ulscal reads PCD files with x, y, z and COUNT 1 fields")
    codes = {("F", "4"): "<f4", ("F", "8"): "<f8", ("I", "1"): "<i1", ("I", "2"): "<i2", ("I", "4"): "<i4",
             ("I", "8"): "<i8", ("U", "1"): "<u1", ("U", "2"): "<u2", ("U", "4"): "<u4", ("U", "8"): "<u8"}
    dt = np.dtype([(k, codes[(t, s)]) for k, t, s in zip(names, head["TYPE"], head["SIZE"])])
    kind = head["DATA"][0]
    if kind == "binary":
        if len(data) - pos < n * dt.itemsize:
            raise CloudFormatError(f"{path}: truncated PCD: the header promises {n} points")
        rec = np.frombuffer(data, dtype=dt, count=n, offset=pos)
        cols = {k: rec[k] for k in names}
    elif kind == "ascii":
        rows = np.loadtxt(data[pos:].decode("ascii").splitlines(), ndmin=2).reshape(-1, len(names))
        cols = {k: rows[:, i].astype(dt[k]) for i, k in enumerate(names)}
    else:
        raise CloudFormatError(f"{path}: PCD DATA {kind!r}: ulscal reads ascii and binary")
    out = {"xyz": np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64) + offset}
    out.update({k: cols[k].astype(cols[k].dtype.newbyteorder("=")) for k in names if k not in ("x", "y", "z")})
    return out


# ----------------------------------------------------------------------------- XYZ
def write_xyz_chunks(path, f, chunks) -> None:
    """ASCII ``x y z`` (``%.6f`` m) and the attributes (float ``%.10g``, integer ``%d``)."""
    keys = [k for k in chunks[0] if k != "xyz"]
    kinds = {k: {np.asarray(c[k]).dtype.kind for c in chunks} for k in keys}
    for k in keys:
        if not (kinds[k] <= set("f") or kinds[k] <= set("iub")) or not k.isidentifier():
            raise CloudFormatError(f"{path}: attribute {k!r} must be all float or all integer with a plain name")
    fmt = ["%.6f"] * 3 + ["%.10g" if kinds[k] <= set("f") else "%d" for k in keys]
    f.write(("# ulscal cloud, body frame, metres: " + " ".join(["x", "y", "z", *keys]) + "\n").encode("ascii"))
    for c in chunks:
        cols = [np.asarray(c["xyz"], dtype=np.float64)] + [np.asarray(c[k]).reshape(-1, 1) for k in keys]
        if cols[0].shape[0]:
            np.savetxt(f, np.hstack([a.astype(np.float64) for a in cols]), fmt=fmt)


def read_xyz(path) -> dict:
    """An XYZ file: ``x y z`` and, if the first line is ulscal's ``# … : x y z NAME …`` comment,
    the named attributes (``frame``, ``row_px``, ``quality`` as integers)."""
    path = Path(path)
    with open(path, encoding="ascii") as f:
        first = f.readline()
    names = first.split(":", 1)[1].split() if first.startswith("# ulscal cloud") else ["x", "y", "z"]
    rows = np.loadtxt(path, comments="#", ndmin=2)
    if rows.size == 0:
        rows = np.zeros((0, len(names)))
    if rows.shape[1] < 3:
        raise CloudFormatError(f"{path}: an XYZ file needs at least 3 columns")
    names = names if len(names) == rows.shape[1] else ["x", "y", "z"] + [f"col{i}" for i in range(3, rows.shape[1])]
    out = {"xyz": rows[:, :3].copy()}
    for i, k in enumerate(names[3:], start=3):
        out[k] = rows[:, i].astype(np.int64) if k in ("frame", "row_px", "quality") else rows[:, i].copy()
    return out


# ----------------------------------------------------------------------------- ROS 2 bag
_BAG_FIELDS = (("x", None), ("y", None), ("z", None), ("intensity", "intensity"), ("range", "range_m"),
               ("sigma", "sigma_m"))


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def write_bag(path, tmp: Path, cloud: dict, *, per: str = "profile", frame_id: str | None = None) -> None:
    """Write ``cloud`` to the MCAP file ``tmp`` as PointCloud2 messages (see the module doc):
    rosbags writes a bag folder (in a hidden temp folder beside ``tmp``) whose one ``.mcap`` file
    is moved onto ``tmp``; the folder is removed whatever happens."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    PointCloud2 = ts.types["sensor_msgs/msg/PointCloud2"]
    PointField = ts.types["sensor_msgs/msg/PointField"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    n = np.asarray(cloud["xyz"]).shape[0]
    rec = np.empty(n, dtype=[(name, "<f4") for name, _ in _BAG_FIELDS])
    xyz = np.asarray(cloud["xyz"], dtype=np.float64)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    for name, key in _BAG_FIELDS[3:]:
        rec[name] = np.asarray(cloud[key], dtype=np.float64) if key in cloud else np.nan
    fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, (name, _) in enumerate(_BAG_FIELDS)]
    if per == "profile" and "frame" in cloud and n:
        frame = np.asarray(cloud["frame"])
        order = np.argsort(frame, kind="stable")
        cuts = np.flatnonzero(np.diff(frame[order])) + 1
        groups = np.split(order, cuts)
    else:
        groups = [np.arange(n)]
    stamps_us = np.asarray(cloud["timestamp_us"], dtype=np.int64) if "timestamp_us" in cloud else np.zeros(n, np.int64)
    folder = Path(tempfile.mkdtemp(prefix=f".{Path(path).name}.tmp-bag-", dir=tmp.parent))
    try:
        with Writer(folder / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conn = w.add_connection(BAG_TOPIC, PointCloud2.__msgtype__, typestore=ts)
            for g in groups:
                t_ns = int(stamps_us[g[0]]) * 1000 if g.size else 0
                body = rec[g]
                msg = PointCloud2(header=Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                                frame_id=frame_id or BAG_FRAME_ID),
                                  height=1, width=int(g.size), fields=fields, is_bigendian=False,
                                  point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * int(g.size),
                                  data=np.frombuffer(body.tobytes(), dtype=np.uint8), is_dense=False)
                w.write(conn, t_ns, ts.serialize_cdr(msg, PointCloud2.__msgtype__))
        os.replace(folder / "bag" / "bag.mcap", tmp)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def read_bag(path) -> dict:
    """The PointCloud2 messages of a ROS 2 bag (an ``.mcap`` file or a bag folder) joined into
    one cloud: ``xyz`` and the float32 fields (``range`` → ``range_m``, ``sigma`` → ``sigma_m``)
    present in every message; ``_frame_id`` the first message's frame."""
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    names = {"range": "range_m", "sigma": "sigma_m"}
    parts, frame_id = [], None
    with Reader(Path(path)) as r:
        conns = [c for c in r.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        if not conns:
            raise CloudFormatError(f"{path}: no sensor_msgs/msg/PointCloud2 topic in the bag")
        for conn, _, raw in r.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            frame_id = frame_id or msg.header.frame_id
            parts.append(decode_pointcloud2(msg))
    keys = set.intersection(*(set(p) for p in parts))
    out = {"xyz": np.concatenate([np.column_stack([p["x"], p["y"], p["z"]]) for p in parts]).astype(np.float64)}
    for k in sorted(keys - {"x", "y", "z"}):
        out[names.get(k, k)] = np.concatenate([p[k] for p in parts]).astype(np.float64)
    out["_frame_id"] = frame_id
    return out


def decode_pointcloud2(msg) -> dict:
    """The fields of a PointCloud2 message as numpy arrays (count 1 fields)."""
    types = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
    endian = ">" if msg.is_bigendian else "<"
    dt = np.dtype({"names": [f.name for f in msg.fields], "formats": [endian + types[f.datatype] for f in msg.fields],
                   "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    rec = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dt, count=msg.width * msg.height)
    return {f.name: rec[f.name] for f in msg.fields}
