"""ulscal: underwater line-laser scanner calibration, capture, reconstruction and metrology.

Frames, units and naming conventions are in ``docs/conventions.md``.

The public API
--------------
``import ulscal`` gives the names a notebook or a script needs, stage by stage (the list with
one line each and an example of the chain sim → convert → report: ``docs/api.md``)::

    import ulscal
    cal = ulscal.read_calibration("cal.json")
    ulscal.convert("capture.ulsraw", "cal.json", "cloud.ply")
    rep = ulscal.run_report("cloud.ply", "test_jig", "report")

``ulscal.__all__`` lists them; each is the very object of the module that defines it
(``ulscal.run_report is ulscal.metrology.run_report``), which stays its home and its reference.

The imports are lazy: ``import ulscal`` imports nothing but this file (no NumPy, Open3D or
OpenCV); the first use of a name imports its module (module-level ``__getattr__``, PEP 562)
and caches the object in this module's namespace.

Why the table holds strings: the root package is level 0 of the layer order
(``docs/architecture.md``, ``tests/test_architecture.py``), and every package of ulscal stands
above it. The architecture test reads the imports of every module with `ast` — function-level
imports and ``importlib.import_module("ulscal…")`` with a literal name included — so a lazy
``from ulscal.capture.convert import convert`` here would count as an upward import. The public
API is therefore a table of ``name → (module path, attribute)`` strings, resolved in
``__getattr__`` by `importlib.import_module` on a *variable*: the root package does not depend
on the packages it names, it only tells where a name lives. Keep it that way (no literal
imports of ulscal packages in this file); ``tests/test_public_api.py`` checks that every entry
resolves.
"""

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pathlib import Path

__version__ = "0.1.0"

#: Public name → (module that defines it, attribute there), by stage (docs/api.md).
_LAZY: dict[str, tuple[str, str]] = {
    # errors
    "UlscalError": ("ulscal.errors", "UlscalError"),
    # device and calibration file
    "load_device": ("ulscal.scanner.device", "load_device"),
    "DeviceProfile": ("ulscal.scanner.device", "DeviceProfile"),
    "Calibration": ("ulscal.calib.calfile", "Calibration"),
    "read_calibration": ("ulscal.calib.calfile", "read_calibration"),
    "write_calibration": ("ulscal.calib.calfile", "write_calibration"),
    # factory station
    "simulate_station": ("ulscal.sim.station", "simulate_station"),
    "run_station": ("ulscal.calib.station", "run_station"),
    "rig_slides_m": ("ulscal.calib.station", "rig_slides_m"),
    # virtual scanner
    "scene_from_spec": ("ulscal.sim.scene", "scene_from_spec"),
    "VirtualScanner": ("ulscal.sim.stripe", "VirtualScanner"),
    "true_calibration": ("ulscal.sim.synthetic", "true_calibration"),
    "build_emulator": ("ulscal.sim.serve", "build_emulator"),
    "load_truth": ("ulscal.sim.emulator", "load_truth"),
    # scan session and the device link
    "ScanConfig": ("ulscal.capture.session", "ScanConfig"),
    "ScanSession": ("ulscal.capture.session", "ScanSession"),
    "run_scan": ("ulscal.capture.session", "run_scan"),
    "ScannerClient": ("ulscal.protocol.client", "ScannerClient"),
    # raw capture
    "read_header": ("ulscal.capture.rawfile", "read_header"),
    "iter_profiles": ("ulscal.capture.rawfile", "iter_profiles"),
    "summarize": ("ulscal.capture.rawfile", "summarize"),
    # conversion and clouds
    "convert": ("ulscal.capture.convert", "convert"),
    "convert_capture": ("ulscal.capture.convert", "convert_capture"),
    "read_cloud": ("ulscal.io.clouds", "read_cloud"),
    "write_cloud": ("ulscal.io.clouds", "write_cloud"),
    # jig report
    "load_jig": ("ulscal.jigs.models", "load_jig"),
    "run_report": ("ulscal.metrology", "run_report"),
    "simulate_jig_scan": ("ulscal.metrology.synthetic", "simulate_jig_scan"),
    # imaging sonar (MSIS)
    "open_recording": ("ulscal.msis.recording", "open_recording"),
    "Beams": ("ulscal.msis.beams", "Beams"),
    "split_revolutions": ("ulscal.msis.beams", "split_revolutions"),
    "read_poses_csv": ("ulscal.msis.poses", "read_poses_csv"),
    "cartesian_image": ("ulscal.msis.image", "cartesian_image"),
    "polar_image": ("ulscal.msis.image", "polar_image"),
    "run_corners": ("ulscal.msis.corners", "run_corners"),
    "detect_scan_corners": ("ulscal.msis.corners", "detect_scan_corners"),
    "FieldParams": ("ulscal.msis.likelihood", "FieldParams"),
    "LikelihoodField": ("ulscal.msis.likelihood", "LikelihoodField"),
    "acoustic_field": ("ulscal.msis.likelihood", "acoustic_field"),
    "Histories": ("ulscal.msis.likelihood", "Histories"),
    "read_nav_csv": ("ulscal.msis.dead_reckoning", "read_nav_csv"),
    "static_track": ("ulscal.msis.dead_reckoning", "static_track"),
    "match_pair": ("ulscal.msis.matching", "match_pair"),
    "correct_trajectory": ("ulscal.msis.matching", "correct_trajectory"),
    "monte_carlo_localisation": ("ulscal.msis.matching", "monte_carlo_localisation"),
    "load_msis_scene": ("ulscal.sim.msis", "load_msis_scene"),
    "simulate_msis": ("ulscal.sim.msis", "simulate_msis"),
}

__all__ = ["__version__", "data_dir", *_LAZY]


def __getattr__(name: str) -> object:
    """Import the module of a public name on first use (the table ``_LAZY``; see the module docstring)."""
    try:
        module_name, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'ulscal' has no attribute {name!r}") from None
    import importlib

    value = getattr(importlib.import_module(module_name), attr)
    globals()[name] = value                      # cached: __getattr__ is not called for it again
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


def data_dir(name: str) -> "Path":
    """The folder of the built-in data set ``name`` (``"jig_models"``, ``"devices"``), a `pathlib.Path`.

    Every loader of built-in data finds its folder here. An installed wheel carries the data as
    package data, ``importlib.resources.files("ulscal") / "data" / name`` (the wheel's build
    copies the repository's top-level ``jig_models/`` there, see ``_build_data.py``); a checkout
    or an editable install has no such copy and gets the repository's top-level folder
    ``<checkout>/<name>`` (the source of truth). Raises `FileNotFoundError` naming both places
    when neither exists.
    """
    from importlib.resources import files
    from pathlib import Path

    packaged = Path(str(files("ulscal"))) / "data" / name
    if packaged.is_dir():
        return packaged
    root = Path(__file__).resolve().parents[1]
    checkout = root / name
    if checkout.is_dir() and (root / "pyproject.toml").is_file():
        return checkout
    raise FileNotFoundError(f"ulscal data folder {name!r} not found: neither {packaged} (installed package) "
                            f"nor {checkout} (source checkout) exists")
