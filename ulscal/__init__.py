"""ulscal: underwater line-laser scanner calibration, capture, reconstruction and metrology.

Frames, units and naming conventions are in ``docs/conventions.md``.
"""

__version__ = "0.1.0"


def data_dir(name: str):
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
