"""Open any MSIS recording as `Beams`, and describe it.

Recognised inputs (by content, then by name):

- a ROS1 bag (``.bag``) or a ROS2 bag folder (``metadata.yaml`` inside): `ulscal.msis.rosbag`;
- a raw capture ``.msisraw`` written by ``ulscal msis capture`` (SeaNet packets, crash-safe);
- a raw SeaNet byte stream (``.seanet``, ``.bin``, a serial log): every ``mtHeadData`` reply in it;
- a beams file ``.npz`` written by `Beams.save`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.msis.beams import Beams, BeamsFormatError, MsisError, split_revolutions

if TYPE_CHECKING:
    from collections.abc import Callable

    from _typeshed import StrPath

    from ulscal.msis.rosbag import BeamMapping

__all__ = ["RecordingError", "open_recording", "describe", "recording_kind"]


class RecordingError(MsisError):
    """A path that is no MSIS recording ulscal can read."""


def recording_kind(path: StrPath) -> str:
    """``"bag"``, ``"ros2"``, ``"msisraw"``, ``"seanet"`` or ``"beams"``; raises `RecordingError`."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros2"
        raise RecordingError(f"{path}: a folder without metadata.yaml is not a ROS2 bag")
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head.startswith(b"#ROSBAG V2.0"):
        return "bag"
    if head.startswith(b"\x89ULSRAW\n"):
        return "msisraw"
    if head.startswith(b"PK"):
        return "beams"
    suffix = path.suffix.lower()
    if suffix == ".bag":
        return "bag"
    if suffix in (".seanet", ".bin", ".log", ".raw") or b"@" in head:
        return "seanet"
    raise RecordingError(f"{path}: not a recording ulscal knows (a ROS bag, a .msisraw capture, a SeaNet "
                         "byte stream or a beams .npz)")


def open_recording(path: StrPath, *, topic: str | None = None, mapping: BeamMapping | str | None = None,
                   mounting: str | None = None, sound_speed_m_s: float | None = None,
                   progress: Callable[..., object] | None = None) -> Beams:
    """Read a recording (module doc) into `Beams`.

    Parameters
    ----------
    path : path-like
    topic, mapping : optional
        For bags: the beam topic and field mapping (`ulscal.msis.rosbag.read_bag`).
    mounting : str, optional
        ``"upright"`` or ``"inverted"``; default: what the recording says (the SeaNet HdCtrl
        ``invert`` bit, a beams file's setting), else upright.
    sound_speed_m_s : float, optional
        The water's sound speed: bins are re-ranged with it (exactly from the sampling interval
        where the recording has one, `Beams.with_sound_speed`).
    progress : callable, optional
        Called with a count of messages or bytes read.
    """
    kind = recording_kind(path)
    if kind in ("bag", "ros2"):
        from ulscal.msis.rosbag import read_bag

        beams = read_bag(path, topic=topic, mapping=mapping, mounting=mounting or "upright", progress=progress)
    elif kind == "msisraw":
        from ulscal.msis.capture_file import read_msisraw

        beams = read_msisraw(path, mounting=mounting)
    elif kind == "seanet":
        from ulscal.msis.seanet_beams import read_seanet_stream

        beams = read_seanet_stream(path, mounting=mounting)
    else:
        try:
            beams = Beams.load(path)
        except BeamsFormatError as e:
            raise RecordingError(str(e)) from None
        if mounting is not None and mounting != beams.info.mounting:
            beams = beams.with_mounting(mounting)
    if sound_speed_m_s is not None:
        beams = beams.with_sound_speed(sound_speed_m_s)
    return beams


def _angle_span_deg(head_angle_rad: np.ndarray, mode: str) -> dict[str, Any]:
    """The head angles covered, degrees: 0–360 for continuous recordings; for a sector scan the
    unwrapped span with its middle in (−180, 180] (a sector across ahead reads −45…45, not
    0…358)."""
    if mode != "sector":
        d = np.degrees(head_angle_rad)
        return {"min": float(d.min()), "max": float(d.max())}
    u = np.degrees(np.unwrap(head_angle_rad))
    lo, hi = float(u.min()), float(u.max())
    mid = 0.5 * (lo + hi)
    mid_w = (mid + 180.0) % 360.0 - 180.0
    if mid_w == -180.0:
        mid_w = 180.0
    return {"min": lo + mid_w - mid, "max": hi + mid_w - mid}


def describe(beams: Beams) -> dict[str, Any]:
    """A summary of a recording: beams, revolutions (full turns), settings, rates, time span.

    Returns
    -------
    dict
        JSON-ready; ``beams`` (count) and ``revolutions`` (number of full 360° turns) first.
    """
    rev = split_revolutions(beams)
    n = len(beams)
    t = beams.time_s
    steps = np.abs(np.diff(np.unwrap(beams.head_angle_rad)))
    steps = steps[steps > 1e-9]

    def uniq(a: np.ndarray, nd: int = 6) -> list[float | str]:
        v = np.unique(np.round(a[np.isfinite(a)], nd))
        return [float(x) for x in v[:8]] + (["…"] if v.size > 8 else [])

    return {
        "beams": n,
        "revolutions": rev.n_full,
        "mode": rev.mode,
        "scans": {"full": sum(k == "full" for k in rev.kind), "sweep": sum(k == "sweep" for k in rev.kind),
                  "partial": sum(k == "partial" for k in rev.kind)},
        "sweeps": sum(k == "sweep" for k in rev.kind),
        "time_span_s": float(t[-1] - t[0]) if n else 0.0,
        "start_time_s": float(t[0]) if n else None,
        "beam_rate_hz": beams.beam_rate_hz,
        "seconds_per_turn": (float(2 * np.pi / (np.median(steps) * beams.beam_rate_hz))
                             if steps.size and np.isfinite(beams.beam_rate_hz) else None),
        "step_deg": float(np.degrees(np.median(steps))) if steps.size else None,
        "head_angle_deg": _angle_span_deg(beams.head_angle_rad, rev.mode) if n else None,
        "bins": uniq(beams.n_bins.astype(float)),
        "bin_length_m": uniq(beams.bin_length_m),
        "range_m": uniq(beams.range_m, 3),
        "bits": beams.bits,
        "db_low": uniq(beams.db_low, 3),
        "db_span": uniq(beams.db_span, 3),
        "gain": uniq(beams.gain, 4),
        "ad_interval_s": uniq(beams.ad_interval_s, 12),
        "sound_speed_m_s": beams.sound_speed_m_s,
        "sonar": {"model": beams.info.model, "mounting": beams.info.mounting, "source": beams.info.source,
                  "frequency_hz": beams.info.frequency_hz if np.isfinite(beams.info.frequency_hz) else None},
        "median_db": float(np.median(beams.db[beams.valid_bins])) if n else None,
    }
