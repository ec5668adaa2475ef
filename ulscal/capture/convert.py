"""The conversion stage: a raw capture or a scan folder → a metric body-frame point cloud.

`convert_capture` converts a ``.ulsraw`` raw capture (`ulscal.capture.rawfile`) in chunks of
profiles, `convert_scan` a simulated scan folder of frames; both write the cloud (PLY / E57 /
LAS, `ulscal.io.clouds`) and its metadata sidecar ``<out>.meta.json``
(`ulscal.io.cloud_meta`, schema ``ulscal.cloudmeta/1``), the two committed together
(`ulscal.io.clouds.write_cloud_chunks`'s ``sidecars``). ``ulscal convert`` and ``ulscal scan``
(at the end of a scan), the demo and the notebooks call these functions.

Each stripe pixel is back-projected through the camera port into the water, intersected with
the laser fan refracted by its window and moved to the body frame by the profile's head step,
backlash compensated by its approach direction (`ulscal.scanner.assemble`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from ulscal.capture.errors import ConvertWarning
from ulscal.io.cloud_meta import cloud_meta_doc, cloud_meta_path, cloud_meta_text
from ulscal.io.clouds import CLOUD_FORMATS
from ulscal.io.files import refuse_overwriting_inputs

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence

    import numpy as np
    from _typeshed import StrPath

    from ulscal.calib.calfile import Calibration
    from ulscal.capture.rawfile import CaptureHeader, CaptureSummary
    from ulscal.optics.water import Water
    from ulscal.protocol.profile import ProfileRecord
    from ulscal.scanner.assemble import Cloud, ScannerModel

__all__ = ["convert", "convert_capture", "convert_scan", "refuse_overwriting_convert_inputs", "check_cloud_path",
           "ConvertWarning", "CLOUD_SUFFIXES"]

#: The cloud formats a conversion writes (`ulscal.io.clouds.CLOUD_FORMATS`).
CLOUD_SUFFIXES = CLOUD_FORMATS


def refuse_overwriting_convert_inputs(out_path: StrPath, inputs: Iterable[tuple[str, StrPath]], *,
                                      option: str = "--out") -> None:
    """Refuse (`ulscal.io.files.OverwritesInputError`) a cloud ``out_path`` — or its
    ``.meta.json`` sidecar — that is one of the ``inputs`` ((label, path) pairs): the capture,
    the scan folder's files, the calibration file."""
    meta = cloud_meta_path(out_path)
    refuse_overwriting_inputs([(f"{option} {out_path}", out_path),
                               (f"the metadata sidecar {meta} of {option} {out_path}", meta)],
                              inputs, hint=f"give {option} another file name")


def check_cloud_path(out_path: StrPath) -> Path:
    """``out_path`` as a Path if its suffix is a cloud format (`CLOUD_SUFFIXES`), else
    `ulscal.io.clouds.CloudFormatError` (checked before any work)."""
    from ulscal.io.clouds import CloudFormatError

    out = Path(out_path)
    if out.suffix.lower() not in CLOUD_SUFFIXES:
        raise CloudFormatError(f"{out}: unknown cloud format {out.suffix!r}; use {', '.join(CLOUD_SUFFIXES)}")
    return out


def convert_capture(capture_path: StrPath, cal_path: StrPath, out_path: StrPath, *, temperature_c: float | None = None,
                    salinity_psu: float | None = None, allow_other_calibration: bool = False,
                    chunk_profiles: int = 256, compensate_backlash: bool = True, blur_correction: bool = True,
                    progress: bool = True, cloud_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Convert a raw capture (``.ulsraw``) to a cloud file, in chunks of profiles.

    Memory stays flat while reading and triangulating (one chunk of profiles at a time); only
    the output cloud grows (≈ 65 B per point, kept as one array set per chunk and streamed to
    PLY chunk by chunk with `ulscal.io.clouds.write_cloud_chunks`; E57 and LAS join the chunks
    first, so twice that while they are written).

    Parameters
    ----------
    capture_path : path
        The capture (`ulscal.capture.rawfile`); a torn tail or damaged records are skipped with
        a `CaptureDamageWarning` and reported in the summary.
    cal_path : path
        Calibration file; must belong to the capture's device.
    out_path : path
        ``.ply`` (every attribute), ``.e57`` (xyz, intensity) or ``.las`` (xyz, intensity,
        the rest as extra bytes); ``<out>.meta.json`` is written next to it.
    temperature_c, salinity_psu : float, optional
        Water; default: the capture's header.
    allow_other_calibration : bool
        Convert even if the calibration's checksum is not the one recorded in the capture
        (issuing a `ConvertWarning`); default: refuse.
    chunk_profiles : int
        Profiles per `assemble_scan` call.
    compensate_backlash : bool
    blur_correction : bool
        Correct the stripe columns for the along-stripe blur (`ulscal.laser.blur`; needs the
        calibration's ``optics``, else a `ConvertWarning` says it was not done).
    progress : bool
        tqdm progress bar (profiles, points/s) on stderr.
    cloud_options : dict, optional
        Passed to `ulscal.io.clouds.write_cloud_chunks`: ``float32``, ``normals``,
        ``bag_messages``, ``frame_id``.

    Returns
    -------
    dict
        ``input``, ``output``, ``meta`` (the sidecar document), ``n_points``, ``n_profiles``,
        ``n_planned``, ``n_missing``, ``duplicates``, ``torn_bytes``, ``damaged`` (regions),
        ``calibration_checksum`` (used), ``capture_calibration_checksum`` (recorded),
        ``water``, ``timings_s`` (``read``, ``triangulate``, ``write``, ``total``),
        ``triangulated_points_per_s``, ``warnings``.

    Raises
    ------
    SerialNumberMismatch
        The calibration belongs to another device (nothing is written).
    CalibrationChecksumMismatch
        Another calibration than the capture's, without ``allow_other_calibration``.
    RawCaptureFormatError, RawCaptureError
        Not a capture, no intact header, or no complete profile in it.
    CloudFormatError
        Unknown output format (checked before converting).
    OverwritesInputError
        ``out_path`` or its ``.meta.json`` is the capture or the calibration file (checked
        before converting; nothing is written).
    """
    import time
    import warnings

    from ulscal.capture.errors import RawCaptureError
    from ulscal.capture.rawfile import read_header
    from ulscal.io.clouds import write_cloud_chunks

    if isinstance(chunk_profiles, bool) or not isinstance(chunk_profiles, int) or chunk_profiles < 1:
        raise ValueError(f"chunk_profiles must be an integer ≥ 1; got {chunk_profiles!r}")
    t_start = time.perf_counter()
    src = Path(capture_path)
    out = check_cloud_path(out_path)
    refuse_overwriting_convert_inputs(out, [("the input capture", src), ("the calibration file --cal", cal_path)])
    header = read_header(src)
    cal, calibration_note = _capture_calibration(src, cal_path, header, allow_other_calibration)
    notes: list[str] = []

    def note(msg: str) -> None:
        notes.append(msg)
        warnings.warn(msg, ConvertWarning, stacklevel=3)

    if calibration_note is not None:
        note(calibration_note)
    water, n_water, model = _scanner_model(cal, header, temperature_c, salinity_psu)
    if model.blur is None and blur_correction:
        note(f"{cal_path} has no 'optics' section (lens PSF, f-number, focus): the stripe columns are not corrected "
             "for the along-stripe blur (ulscal.laser.blur), so points where the laser grazes a curved surface "
             "read up to ≈ 0.3 px off (spheres ≈ 0.5 mm large in diameter on uls100)")
    parts, n_prof, n_pts, t_read, t_tri, s = _triangulate_capture(
        src, header, model, chunk_profiles, compensate_backlash=compensate_backlash,
        blur_correction=blur_correction, progress=progress, t_start=t_start)
    if n_prof == 0:
        raise RawCaptureError(f"{src}: no complete profile to convert ({'; '.join(s.problems) or 'the capture is empty'})")
    if s.missing:
        note(f"{src}: {len(s.missing)} of {header.plan.n_profiles} planned profiles are missing (first "
             f"{s.missing[:5]}); the cloud has gaps there")
    if not parts:
        raise RawCaptureError(f"{src}: none of the {n_prof} profiles has a stripe row that triangulates: no cloud")
    tw = time.perf_counter()
    meta = cloud_meta_doc(device_serial=header.serial_number, device_name=header.device_name or cal.device_name,
                          calibration_checksum=cal.checksum, temperature_c=water.temperature_c,
                          salinity_psu=water.salinity_psu, n_water=n_water, source=src, n_points=n_pts,
                          n_profiles=n_prof, blur_correction=blur_correction and model.blur is not None)
    write_cloud_chunks(out, parts, sidecars={cloud_meta_path(out): cloud_meta_text(meta)}, **(cloud_options or {}))
    del parts
    t_write = time.perf_counter() - tw
    total = time.perf_counter() - t_start
    return {
        "input": str(src), "output": str(out), "meta": meta, "n_points": n_pts, "n_profiles": n_prof,
        "n_planned": header.plan.n_profiles, "n_missing": len(s.missing), "duplicates": sorted(set(s.duplicates)),
        "torn_bytes": s.torn_bytes, "damaged": [d.to_dict() for d in s.damaged],
        "calibration_checksum": cal.checksum, "capture_calibration_checksum": header.calibration_checksum,
        "water": meta["water"], "chunk_profiles": chunk_profiles,
        "timings_s": {"read": t_read, "triangulate": t_tri, "write": t_write, "total": total},
        "triangulated_points_per_s": n_pts / t_tri if t_tri > 0 else None,
        "warnings": notes + list(s.problems),
    }


def _capture_calibration(src: Path, cal_path: StrPath, header: CaptureHeader,
                         allow_other_calibration: bool) -> tuple[Calibration, str | None]:
    """Read the calibration ``cal_path`` for the capture ``src`` and check it against the
    capture's ``header`` (`ulscal.capture.rawfile.CaptureHeader`): the device's serial number
    and the calibration checksum recorded at capture time.

    Returns
    -------
    (Calibration, str or None)
        The calibration, and the `ConvertWarning` message to issue (the capture records no
        checksum, or another calibration is allowed), else None.

    Raises
    ------
    SerialNumberMismatch
        The calibration belongs to another device.
    CalibrationChecksumMismatch
        Another calibration than the capture's, without ``allow_other_calibration``.
    """
    from ulscal.calib.calfile import read_calibration
    from ulscal.calib.errors import SerialNumberMismatch
    from ulscal.capture.errors import CalibrationChecksumMismatch

    try:
        cal = read_calibration(cal_path, expect_serial=header.serial_number)
    except SerialNumberMismatch as e:
        raise SerialNumberMismatch(f"{e} — the capture {src} was taken by {header.serial_number!r}") from None
    recorded = header.calibration_checksum
    if recorded is None:
        return cal, (f"{src} does not record the calibration it was captured with; converting with {cal_path} "
                     f"({(cal.checksum or '')[:16]}…)")
    if recorded != cal.checksum:
        msg = (f"{cal_path} (checksum {(cal.checksum or '')[:16]}…) is not the calibration {src} was captured with "
               f"(checksum {recorded[:16]}…)")
        if not allow_other_calibration:
            raise CalibrationChecksumMismatch(f"{msg}: use that calibration file, or allow this one explicitly "
                                              "(--allow-other-calibration / allow_other_calibration=True), e.g. to "
                                              "reprocess with a newer calibration of the same scanner")
        return cal, f"{msg}; converting with it as allowed"
    return cal, None


def _scanner_model(cal: Calibration, header: CaptureHeader, temperature_c: float | None,
                   salinity_psu: float | None) -> tuple[Water, float, ScannerModel]:
    """The water of the conversion (°C, PSU; the capture ``header``'s where not given), its
    refractive index at the laser's wavelength and the `ScannerModel` of ``cal`` in it."""
    from ulscal.optics.water import Water
    from ulscal.scanner.assemble import ScannerModel

    water = Water(header.temperature_c if temperature_c is None else temperature_c,
                  header.salinity_psu if salinity_psu is None else salinity_psu)
    n_water = water.refractive_index(cal.to_dict()["laser"]["wavelength_nm"])
    return water, n_water, ScannerModel.from_calibration(cal, n_water)


def _triangulate_capture(src: Path, header: CaptureHeader, model: ScannerModel, chunk_profiles: int, *,
                         compensate_backlash: bool, blur_correction: bool, progress: bool, t_start: float
                         ) -> tuple[list[dict[str, np.ndarray]], int, int, float, float, CaptureSummary]:
    """Read the capture ``src`` ``chunk_profiles`` profiles at a time and triangulate each chunk
    (`ulscal.scanner.assemble.assemble_scan`), with a tqdm bar (rate since ``t_start``, s).

    Returns
    -------
    parts : list of dict
        The output cloud, one dict of per-point arrays per chunk with points (`_chunk_points`).
    n_profiles, n_points : int
        Profiles read, points triangulated.
    read_s, triangulate_s : float
        Time spent reading and triangulating, s.
    summary : CaptureSummary
        The reader's summary (missing profiles, damage), complete.
    """
    import time

    from tqdm import tqdm

    from ulscal.capture.rawfile import iter_profiles
    from ulscal.scanner.assemble import assemble_scan

    parts: list[dict[str, np.ndarray]] = []  # one dict of per-point arrays per chunk: the output cloud
    t_read = t_tri = 0.0
    n_prof = n_pts = 0
    stream = iter_profiles(src, chunk_profiles=chunk_profiles)
    bar = tqdm(total=header.plan.n_profiles or None, unit="profile", desc="converting", disable=not progress,
               file=sys.stderr)
    try:
        it = cast("Iterator[list[ProfileRecord]]", iter(stream))  # chunk_profiles given: lists of records
        while True:
            ta = time.perf_counter()
            chunk = next(it, None)
            tb = time.perf_counter()
            t_read += tb - ta
            if chunk is None:
                break
            cloud = assemble_scan(model, [rec.as_assembly_tuple() for rec in chunk],
                                  compensate_backlash=compensate_backlash, blur_correction=blur_correction)
            part = _chunk_points(chunk, cloud)
            if part is not None:
                parts.append(part)
            t_tri += time.perf_counter() - tb
            n_prof += len(chunk)
            n_pts += int(cloud.p_body.shape[0])
            bar.update(len(chunk))
            bar.set_postfix_str(f"{n_pts / max(time.perf_counter() - t_start, 1e-9):,.0f} points/s")
    finally:
        bar.close()
        stream.close()
    return parts, n_prof, n_pts, t_read, t_tri, stream.summary


def _chunk_points(chunk: Sequence[ProfileRecord], cloud: Cloud) -> dict[str, np.ndarray] | None:
    """The per-point arrays of one chunk's ``cloud`` (`assemble_scan` of the profile records
    ``chunk``), or None when it has no point.

    Returns
    -------
    dict or None
        ``xyz`` (n, 3) m, body frame; ``intensity`` (n,) DN and ``quality`` (n,) uint8, the
        stripe row's peak and quality bits; ``range_m``, ``sigma_m`` (n,) m; ``frame`` (n,), the
        profile index; ``row_px`` (n,).
    """
    import numpy as np

    index = np.fromiter((rec.index for rec in chunk), dtype=np.int64, count=len(chunk))
    start = np.cumsum([0] + [rec.n_rows for rec in chunk[:-1]])
    flat = start[cloud.frame] + cloud.row_px.astype(np.int64)
    if not cloud.p_body.shape[0]:
        return None
    return {"xyz": cloud.p_body, "intensity": np.concatenate([rec.peak_dn for rec in chunk])[flat],
            "range_m": cloud.range_m, "sigma_m": cloud.sigma_m, "frame": index[cloud.frame],
            "row_px": cloud.row_px, "quality": np.concatenate([rec.quality for rec in chunk])[flat]}


def convert_scan(scan_dir: StrPath, cal_path: StrPath, out_path: StrPath, *, temperature_c: float | None = None,
                 salinity_psu: float | None = None, blur_correction: bool = True, progress: bool = True,
                 cloud_options: dict[str, Any] | None = None) -> int:
    """Convert a scan folder written by ``ulscal sim scan`` (``manifest.json`` + frames) to a
    cloud file and its ``<out>.meta.json``.

    The stripe is detected on every image row (centre of gravity over the laser-off background
    where the scan has laser-off frames, else over the black level); saturated rows are dropped.

    Parameters
    ----------
    scan_dir : path
    cal_path : path
        Calibration file; must belong to the scan's device (serial number).
    out_path : path
        A cloud format of `CLOUD_SUFFIXES` (``.ply``, ``.pcd``, ``.xyz``, ``.e57``, ``.las``,
        ``.laz``, ``.mcap``).
    temperature_c, salinity_psu : float, optional
        Water; default: the scan's manifest.
    blur_correction : bool
        Correct the stripe columns for the along-stripe blur (needs the calibration's ``optics``).
    progress : bool

    Returns
    -------
    int
        Points written.

    Raises
    ------
    OverwritesInputError
        ``out_path`` (or its sidecar) is a file of the scan folder or the calibration file
        (nothing is written).
    CloudFormatError, UlscalError
        Unknown output format; a calibration of another device; an unreadable frame.
    """
    import cv2
    import numpy as np
    from tqdm import tqdm

    from ulscal.calib.calfile import read_calibration
    from ulscal.calib.errors import SerialNumberMismatch
    from ulscal.capture.errors import RawCaptureFormatError
    from ulscal.errors import UlscalError, read_json_object
    from ulscal.io.clouds import write_cloud
    from ulscal.laser.peaks import detect_stripe
    from ulscal.optics.water import Water
    from ulscal.scanner.assemble import ScannerModel, assemble_scan

    scan_dir = Path(scan_dir)
    out = check_cloud_path(out_path)
    refuse_overwriting_convert_inputs(out, [("the input scan folder", scan_dir),
                                            *(("a file of the input scan folder", f) for f in sorted(scan_dir.rglob("*"))
                                              if not f.is_dir()),
                                            ("the calibration file --cal", cal_path)])
    if not (scan_dir / "manifest.json").is_file():
        raise RawCaptureFormatError(f"{scan_dir}: no manifest.json: not a scan folder of `ulscal sim scan` "
                                    "(manifest.json + frames/)")
    man = read_json_object(scan_dir / "manifest.json", RawCaptureFormatError, "scan folder manifest")
    serial = man.get("serial_number")
    if not isinstance(serial, str) or not serial:
        raise RawCaptureFormatError(f"{scan_dir / 'manifest.json'}: no serial_number: not a manifest of "
                                    "`ulscal sim scan`")
    try:
        cal = read_calibration(cal_path, expect_serial=serial)
    except SerialNumberMismatch as e:
        raise UlscalError(f"{e} — the scan {scan_dir} was taken by {serial}: use that scanner's calibration") from None
    w = man.get("water", {})
    water = Water(temperature_c if temperature_c is not None else w.get("temperature_c", 10.0),
                  salinity_psu if salinity_psu is not None else w.get("salinity_psu", 35.0))
    n_water = water.refractive_index(cal.to_dict()["laser"]["wavelength_nm"])
    model = ScannerModel.from_calibration(cal, n_water)
    black = float(man.get("device_profile", {}).get("sensor", {}).get("black_level_dn", 0.0))
    profiles, peaks = [], []
    background = None
    frames = man["frames"]
    cam = model.camera.camera
    want_hw = (int(cam.height_px), int(cam.width_px))
    it = tqdm(frames, desc="converting frames", unit="frame") if progress else frames
    for fr in it:
        img = cv2.imread(str(scan_dir / fr["file"]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UlscalError(f"{scan_dir / fr['file']}: not a readable image (the scan folder is damaged)")
        if img.ndim != 2 or img.shape != want_hw:
            size = f"{img.shape[1]}×{img.shape[0]}" + ("" if img.ndim == 2 else f"×{img.shape[2]} channels")
            raise UlscalError(f"{scan_dir / fr['file']}: a {size} frame, but the calibration {cal_path} is of a "
                              f"{want_hw[1]}×{want_hw[0]} single-channel camera: a frame of another camera (or a "
                              "cropped or colour one) cannot be triangulated with it; nothing was written")
        if not fr["laser_on"]:
            background = img
            continue
        if background is not None:
            diff = img.astype(np.float32) - background
        else:
            diff = img.astype(np.float32) - black
        noise = 1.4826 * float(np.median(np.abs(diff - np.median(diff))))
        sat = 255 if img.dtype == np.uint8 else 65535
        p = detect_stripe(img, background, black_level_dn=black, method="cog", threshold_dn=max(8.0, 10.0 * noise),
                          saturation_dn=sat)
        profiles.append((fr["step"], fr["direction"], p.u_px, p.valid & ~p.saturated, None, p.peak_dn))
        peaks.append(p.peak_dn)
    cloud = assemble_scan(model, profiles, blur_correction=blur_correction)
    rows = cloud.row_px.astype(int)
    intensity = np.array([peaks[f][r] for f, r in zip(cloud.frame, rows)]) if rows.size else np.zeros(0)
    n = int(cloud.p_body.shape[0])
    dev_name = man.get("device") if isinstance(man.get("device"), str) else None
    meta = cloud_meta_doc(device_serial=serial if serial is not None else cal.serial_number,
                          device_name=dev_name or cal.device_name, calibration_checksum=cal.checksum,
                          temperature_c=water.temperature_c, salinity_psu=water.salinity_psu, n_water=n_water,
                          source=scan_dir, n_points=n, n_profiles=len(profiles),
                          blur_correction=blur_correction and model.blur is not None)
    write_cloud(out, {"xyz": cloud.p_body, "intensity": intensity, "range_m": cloud.range_m,
                      "sigma_m": cloud.sigma_m, "frame": cloud.frame, "row_px": cloud.row_px},
                sidecars={cloud_meta_path(out): cloud_meta_text(meta)}, **(cloud_options or {}))
    return n


def convert(input_path: StrPath, cal_path: StrPath, out_path: StrPath, *, temperature_c: float | None = None, salinity_psu: float | None = None,
            allow_other_calibration: bool = False, chunk_profiles: int = 256, blur_correction: bool = True,
            progress: bool = True, cloud_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Convert a raw capture (`convert_capture`) or a scan folder (`convert_scan`), whichever
    ``input_path`` is; what ``ulscal convert INPUT`` runs.

    Returns
    -------
    dict
        The summary: `convert_capture`'s, or ``input``, ``output``, ``n_points`` for a scan folder.

    Raises
    ------
    UlscalError
        ``input_path`` is neither (or does not exist); and those of the two functions.
    """
    from ulscal.capture.rawfile import is_capture_file
    from ulscal.errors import UlscalError

    src = Path(input_path)
    if src.is_dir():
        n = convert_scan(src, cal_path, out_path, temperature_c=temperature_c, salinity_psu=salinity_psu,
                         blur_correction=blur_correction, progress=progress, cloud_options=cloud_options)
        return {"input": str(src), "output": str(out_path), "n_points": n}
    if not src.exists():
        raise UlscalError(f"{src}: no such capture file or scan folder")
    if not is_capture_file(src):
        raise UlscalError(f"{src}: neither a raw capture (.ulsraw) nor a scan folder (manifest.json + frames/)")
    return convert_capture(src, cal_path, out_path, temperature_c=temperature_c, salinity_psu=salinity_psu,
                           allow_other_calibration=allow_other_calibration, chunk_profiles=chunk_profiles,
                           blur_correction=blur_correction, progress=progress, cloud_options=cloud_options)
