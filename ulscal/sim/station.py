"""The factory calibration station on the virtual scanner: its images rendered into a station folder.

`simulate_station` writes the folder that `ulscal.calib.station.run_station` reads
(``station.json``, ``boards/``, ``rig/``, ``head/``), from a device profile taken as the true
device. The two are composed by their caller — ``ulscal calibrate station --sim``, the demo, a
notebook — so that the calibration code does not import the simulator (docs/architecture.md).
"""

from __future__ import annotations

import json
from functools import lru_cache
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.calib.station import DEFAULT_RIG_SLIDES_M, STATION_SCHEMA

if TYPE_CHECKING:
    from _typeshed import StrPath

__all__ = ["simulate_station"]


def simulate_station(device_name: str, out_dir: StrPath, *, rig_name: str | None = None, n_boards: int = 14,
                     board_target: str = "chessboard:9x6:30mm", seed: int = 0, progress: bool = True,
                     rig_slides: Sequence[float] = DEFAULT_RIG_SLIDES_M, workers: int | None = 1) -> Path:
    """Render the station's images on the virtual scanner (true device = the profile).

    Parameters
    ----------
    device_name : str
        Device profile (name or JSON path): the true device.
    out_dir : path
        The station folder to write (created).
    rig_name : str, optional
        Calibration rig model (default ``calibration_rig_<device>``).
    n_boards : int
        Board views for the intrinsics.
    board_target : str
        The board (`ulscal.jigs.targets.parse_target` grammar).
    seed : int
        Seeds every image's noise: same seed, same folder.
    progress : bool
        tqdm progress bars.
    rig_slides : sequence of float
        The rig stops: slide positions along the rig's slide axis, m
        (`ulscal.calib.station.rig_slides_m`); the first is the mounting position
        (T_head_cam), all feed the laser plane.
    workers : int or None
        Worker processes; 1 (the default) renders here, None as many as
        `ulscal.sim.parallel.worker_count` gives (``ULSCAL_WORKERS`` or the cores available).
        The folder does not depend on it. Workers start from a fork server, which imports the
        calling script again: a script that asks for workers must guard its top level with
        ``if __name__ == "__main__":`` (as for any `multiprocessing` pool).

    Returns
    -------
    Path
        ``out_dir``.
    """
    from tqdm import tqdm

    from ulscal.calib.head import load_head_fixture, plan_head_scan
    from ulscal.io.files import atomic_write_text
    from ulscal.jigs.models import load_jig
    from ulscal.jigs.targets import parse_target
    from ulscal.scanner.device import load_device
    from ulscal.sim.parallel import run_ordered
    from ulscal.sim.targets_render import random_board_poses

    dev = load_device(device_name)
    out = Path(out_dir)
    for sub in ("boards", "rig", "head"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    target = parse_target(board_target, what="board_target")
    rng = np.random.default_rng(seed)
    poses = random_board_poses(dev, target, n_boards, rng)
    rig_spec = str(rig_name or f"calibration_rig_{dev.name}")
    rig = load_jig(rig_spec)
    fixture = load_head_fixture(f"head_fixture_{dev.name}")
    steps, dirs = plan_head_scan(dev, fixture)
    # Every image is a function of its own seed and pose: rendered in worker processes where
    # cores allow (`ulscal.sim.parallel`), the folder is byte for byte the same.
    dev_spec = str(Path(device_name).resolve()) if Path(device_name).is_file() else str(device_name)
    rig_spec = str(Path(rig_spec).resolve()) if Path(rig_spec).is_file() else rig_spec
    ctx = (dev_spec, rig_spec, board_target, int(seed))
    jobs = ([(ctx, "board", k, np.asarray(T, float)) for k, T in enumerate(poses)]
            + [(ctx, "rig", j, float(slide)) for j, slide in enumerate(rig_slides)]
            + [(ctx, "head", k, (int(s), int(d))) for k, (s, d) in enumerate(zip(steps, dirs))])
    bar = tqdm(total=len(jobs), desc="station: board views, rig stops, head scan", unit="view",
               disable=not progress)
    try:
        done = list(run_ordered(_render_station_view, [(out, *j) for j in jobs], on_done=bar.update,
                                workers=workers, preload=["ulscal.sim.station"]))
    finally:
        bar.close()
    stops = [r for (_, kind, _, _), r in zip(jobs, done) if kind == "rig"]
    frames = [r for (_, kind, _, _), r in zip(jobs, done) if kind == "head"]
    station = {"schema": STATION_SCHEMA, "simulated": True, "device": dev.name, "serial_number": dev.serial_number,
               "board_target": board_target, "rig": rig.name, "rig_stops": stops,
               "head_scan": {"fixture": fixture.name, "frames": frames}, "seed": seed}
    atomic_write_text(out / "station.json", json.dumps(station, indent=1))
    return out


@lru_cache(maxsize=4)
def _station_models(device_name: str, rig_name: str, board_target: str) -> tuple[Any, Any, Any, Any, Any]:
    from ulscal.calib.head import load_head_fixture
    from ulscal.jigs.models import load_jig
    from ulscal.jigs.targets import parse_target
    from ulscal.scanner.device import load_device
    from ulscal.scanner.kinematics import HeadKinematics

    dev = load_device(device_name)
    return (dev, load_jig(rig_name), parse_target(board_target, what="board_target"),
            load_head_fixture(f"head_fixture_{dev.name}"), HeadKinematics.from_head_spec(dev.head))


def _render_station_view(out: Path, ctx: tuple[str, str, str, int], kind: str, k: int,
                         what: Any) -> dict[str, Any] | None:
    """Render and write one station view (a worker's job); returns its entry in station.json."""
    from ulscal.calib.acquire_station import head_frame_file, rig_stop_files
    from ulscal.geometry.transforms import invert
    from ulscal.sim.output import write_png
    from ulscal.sim.rig import render_rig_pair
    from ulscal.sim.targets_render import render_target_view

    device_name, rig_name, board_target, seed = ctx
    dev, rig, target, fixture, kin = _station_models(device_name, rig_name, board_target)
    if kind == "board":
        im = render_target_view(dev, target, what, rng=np.random.default_rng([seed, 1, k]))
        write_png(out / "boards" / f"board_{k:02d}.png", im.image)
        return None
    if kind == "rig":
        off, on = render_rig_pair(dev, rig, seed=seed, slide_m=what)
        f_off, f_on = rig_stop_files(k)
        write_png(out / "rig" / f_off, off.image)
        write_png(out / "rig" / f_on, on.image)
        return {"slide_m": what, "laser_off": f_off, "laser_on": f_on}
    s, d = what
    T_cam_board = invert(kin.T_body_head_at_step(s, d) @ dev.T_head_cam) @ fixture.T_body_board
    im = render_target_view(dev, fixture.target, T_cam_board, medium="water", n_water=1.0,
                            rng=np.random.default_rng([seed, 2, k]))
    name = head_frame_file(k)
    write_png(out / "head" / name, im.image)
    return {"file": name, "step": s, "direction": d}
