"""Acquisition of the station's rig stops and head scan through the scanner, into the station
folder `ulscal.calib.station.run_station` reads — the steps after the board views
(`ulscal.calib.acquire`), driven the same way: the scanner's own camera over the wire protocol.

The device is a `StationDevice` — ``capture_image(laser_on=, exposure_us=) -> (image, info)``,
``home()``, ``move_to_step(step)``, ``wait_idle()``: `ulscal.protocol.client.ScannerClient` as
it is, or a fake in a test. The laser is switched per image by ``capture_image``'s ``laser_on``
(the wire protocol's frame grab takes the laser state with it).

* **Rig** (`acquire_rig_stops`): for each stop of the plan (slide positions along the rig's slide
  axis, `ulscal.calib.station.rig_slides_m`; the first the home, mounting, position) the
  operator is asked to put the rig there (``ready(k, slide_m)`` returns when it is), then one
  laser-off and one laser-on image are grabbed, written as ``rig/laser_off.png`` and
  ``rig/laser_on.png`` (home) or ``rig/stop_NN_laser_off.png`` / ``…_laser_on.png`` (`rig_stop_files`),
  the entries of ``"rig_stops"`` in ``station.json`` (``slide_m`` and the file names).
* **Head** (`acquire_head_scan`): the head is homed, then moved through the head-scan plan
  (`ulscal.calib.head.plan_head_scan`: one sweep up approached with d = +1, the same positions
  back down with d = −1). A position that is not reached moving in its plan's direction (the
  first of each sweep) is approached from ``take_up_steps`` before it (within the sector), so
  that the gear's backlash is taken up as the plan says. At each position one laser-off image of
  the fixture's board is grabbed, ``head/head_NN.png``; ``"head_scan"`` in ``station.json`` holds
  the fixture and per frame the file, step and direction — the device's own (``image_info``)
  when it reports them, the plan's otherwise; a frame whose step is not the one asked for is an
  error.
* `record_station_steps` writes both sections (and the rig's name) into ``station.json``, its
  other keys kept.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ulscal.calib.errors import CalibrationError

if TYPE_CHECKING:
    from _typeshed import StrPath

__all__ = ["StationDevice", "rig_stop_files", "head_frame_file", "acquire_rig_stops", "acquire_head_scan",
           "record_station_steps", "update_station_json", "write_station_png", "DEFAULT_TAKE_UP_STEPS"]

#: Motor steps the head backs off before a position it would not otherwise reach in its plan's
#: direction (as the device's own take-up before a scan).
DEFAULT_TAKE_UP_STEPS = 20


class StationDevice(Protocol):
    """What the rig and head steps need of the scanner (`ScannerClient` has it)."""

    def capture_image(self, *, laser_on: bool = True, exposure_us: int = 0) -> tuple[np.ndarray, dict[str, Any]]: ...

    def home(self) -> None: ...

    def move_to_step(self, step: int) -> None: ...

    def wait_idle(self, *, timeout_s: float = 60.0) -> Any: ...


def rig_stop_files(k: int) -> tuple[str, str]:
    """The laser-off and laser-on file names of rig stop ``k`` in ``rig/`` (stop 0: the home pair)."""
    stem = "" if k == 0 else f"stop_{k:02d}_"
    return f"{stem}laser_off.png", f"{stem}laser_on.png"


def head_frame_file(k: int) -> str:
    """The file name of head-scan frame ``k`` in ``head/``."""
    return f"head_{k:02d}.png"


def write_station_png(path: StrPath, image: np.ndarray) -> Path:
    """Write one station image (uint8 or uint16) as PNG, atomically."""
    import cv2

    from ulscal.io.files import atomic_write_bytes

    p = Path(path)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise CalibrationError(f"{p.name}: the image could not be encoded as PNG")
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(p, png.tobytes())
    return p


def acquire_rig_stops(device: StationDevice, out_dir: StrPath, slides_m: Sequence[float], *,
                      ready: Callable[[int, float], object], exposure_us: int = 0,
                      on_stop: Callable[[int, dict[str, Any]], object] | None = None) -> list[dict[str, Any]]:
    """Grab the laser-off/on pair of every rig stop into ``out_dir/rig`` (module docstring).

    Parameters
    ----------
    device : StationDevice
    out_dir : path
        The station folder.
    slides_m : sequence of float
        The rig stops' slide positions, m; the first is the home (mounting) position.
    ready : callable ``(k, slide_m)``
        Returns when the rig is at stop ``k`` (the operator has put it there); raises to abort.
    exposure_us : int
        Exposure of both images, µs; 0 the device's.
    on_stop : callable ``(k, entry)``, optional
        Called after each stop is written.

    Returns
    -------
    list of dict
        ``station.json``'s ``"rig_stops"``: ``{"slide_m", "laser_off", "laser_on"}`` per stop.
    """
    if len(slides_m) == 0:
        raise CalibrationError("the rig plan has no stop: give at least the home stop")
    rig = Path(out_dir) / "rig"
    stops = []
    for k, slide in enumerate(slides_m):
        ready(k, float(slide))
        off, _ = device.capture_image(laser_on=False, exposure_us=int(exposure_us))
        on, _ = device.capture_image(laser_on=True, exposure_us=int(exposure_us))
        if np.shape(off) != np.shape(on):
            raise CalibrationError(f"rig stop {k}: the laser-off image is {np.shape(off)} px, the laser-on one "
                                   f"{np.shape(on)}")
        f_off, f_on = rig_stop_files(k)
        write_station_png(rig / f_off, off)
        write_station_png(rig / f_on, on)
        entry = {"slide_m": float(slide), "laser_off": f_off, "laser_on": f_on}
        stops.append(entry)
        if on_stop is not None:
            on_stop(k, entry)
    return stops


def acquire_head_scan(device: StationDevice, out_dir: StrPath, steps: Sequence[int], directions: Sequence[int], *,
                      fixture: str, sector_steps: tuple[int, int] | None = None,
                      take_up_steps: int = DEFAULT_TAKE_UP_STEPS, exposure_us: int = 0, home: bool = True,
                      timeout_s: float = 60.0,
                      on_frame: Callable[[int, dict[str, Any]], object] | None = None) -> dict[str, Any]:
    """Move the head through the head-scan plan and grab the fixture's board at each position
    into ``out_dir/head`` (module docstring).

    Parameters
    ----------
    device : StationDevice
    out_dir : path
        The station folder.
    steps, directions : sequences of int
        The plan (`ulscal.calib.head.plan_head_scan`): motor step and approach direction (±1).
    fixture : str
        The head fixture's name (``"head_scan"``'s ``"fixture"``).
    sector_steps : (int, int), optional
        The head's mechanical sector, motor steps: the take-up stays inside it.
    take_up_steps : int
        How far before a position the head backs off to approach it in its plan's direction.
    exposure_us : int
        Exposure of each image, µs; 0 the device's.
    home : bool
        Home the head first (a device moves only once homed); the head is then at step 0.
    timeout_s : float
        Longest wait for a move to end.
    on_frame : callable ``(k, entry)``, optional
        Called after each frame is written.

    Returns
    -------
    dict
        ``station.json``'s ``"head_scan"``: ``{"fixture", "frames": [{"file", "step", "direction"}]}``.

    Raises
    ------
    CalibrationError
        An empty plan, a direction other than ±1, a position that cannot be approached in its
        direction inside the sector, or a frame the device reports at another step.
    """
    if len(steps) != len(directions) or len(steps) == 0:
        raise CalibrationError(f"the head-scan plan has {len(steps)} steps and {len(directions)} directions: "
                               "give one direction per step, at least one")
    lo, hi = sector_steps if sector_steps is not None else (-(2 ** 31), 2 ** 31 - 1)
    head = Path(out_dir) / "head"
    at: int | None = None
    if home:
        device.home()
        device.wait_idle(timeout_s=timeout_s)
        at = 0
    frames = []
    for k, (s, d) in enumerate(zip(steps, directions)):
        s, d = int(s), int(d)
        if d not in (1, -1):
            raise CalibrationError(f"head-scan frame {k}: direction {d}, expected +1 or -1")
        if not lo <= s <= hi:
            raise CalibrationError(f"head-scan frame {k}: step {s} is outside the head's sector {lo}..{hi}")
        if at is None or (s - at) * d <= 0:            # not reached moving in direction d: take up first
            back = min(max(s - d * int(take_up_steps), lo), hi)
            if back == s:
                raise CalibrationError(f"head-scan frame {k}: step {s} cannot be approached with direction {d:+d} "
                                       f"inside the sector {lo}..{hi}")
            device.move_to_step(back)
            device.wait_idle(timeout_s=timeout_s)
        device.move_to_step(s)
        device.wait_idle(timeout_s=timeout_s)
        at = s
        img, info = device.capture_image(laser_on=False, exposure_us=int(exposure_us))
        got_s, got_d = int(info.get("step", s)), int(info.get("direction", d))
        if got_s != s:
            raise CalibrationError(f"head-scan frame {k}: asked for step {s}, the device took its image at step "
                                   f"{got_s}")
        name = head_frame_file(k)
        write_station_png(head / name, img)
        entry = {"file": name, "step": got_s, "direction": got_d}
        frames.append(entry)
        if on_frame is not None:
            on_frame(k, entry)
    return {"fixture": str(fixture), "frames": frames}


def update_station_json(out_dir: StrPath, changes: dict[str, Any], **defaults: Any) -> Path:
    """Set ``changes`` in ``out_dir/station.json`` (created with the station schema if missing)
    and the ``defaults`` whose keys it does not hold yet (None values skipped); other keys kept.
    Returns its path."""
    from ulscal.calib.station import STATION_SCHEMA
    from ulscal.errors import read_json_object
    from ulscal.io.files import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "station.json"
    meta: dict[str, Any] = (read_json_object(meta_path, CalibrationError, "station description")
                            if meta_path.exists() else {"schema": STATION_SCHEMA})
    for key, value in defaults.items():
        if value is not None and value != "":
            meta.setdefault(key, value)
    meta.update(changes)
    atomic_write_text(meta_path, json.dumps(meta, indent=1, allow_nan=False))
    return meta_path


def record_station_steps(out_dir: StrPath, *, rig: str, rig_stops: list[dict[str, Any]] | None = None,
                         head_scan: dict[str, Any] | None = None) -> Path:
    """Write ``"rig"``, ``"rig_stops"`` and ``"head_scan"`` (those given) into ``station.json``."""
    changes: dict[str, Any] = {"rig": str(rig)}
    if rig_stops is not None:
        changes["rig_stops"] = rig_stops
    if head_scan is not None:
        changes["head_scan"] = head_scan
    return update_station_json(out_dir, changes)
