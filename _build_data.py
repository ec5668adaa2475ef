"""Build hook (setuptools ``build_py``): ship the repository's top-level data folders in the wheel.

The repository keeps its data sets at the top (``jig_models/`` is the source of truth: the jig
models, head fixtures, application scenes and MSIS scenes). An installed package has no
repository around it, so the wheel carries a copy of each folder as package data under
``ulscal/data/<name>/``, next to the device profiles (``ulscal/data/devices/``), where
`ulscal.data_dir` finds it (``importlib.resources.files("ulscal") / "data" / name``). In a
checkout or an editable install that copy does not exist and `ulscal.data_dir` returns the
top-level folder itself, so there is one copy of the data in the tree.

Nothing is copied into the source tree: the files go straight to the build directory. The same
entries make ``sdist`` include the folders (and this file), so a wheel built from the sdist has
them too.
"""

from __future__ import annotations

import os
from pathlib import Path

from setuptools.command.build_py import build_py as _build_py

#: top-level folder → file patterns shipped as ``ulscal/data/<folder>/``
SHIPPED = {"jig_models": ("*.json", "README.md")}

_HERE = Path(__file__).resolve().parent


def shipped_files() -> dict[str, list[str]]:
    """Folder → the file names shipped from it (sorted; relative to the folder)."""
    out = {}
    for folder, patterns in SHIPPED.items():
        src = _HERE / folder
        out[folder] = sorted({p.name for pat in patterns for p in src.glob(pat) if p.is_file()})
    return out


class build_py(_build_py):
    """`build_py` that also copies `SHIPPED` into ``<build_lib>/ulscal/data/<folder>/``."""

    def _shipped_data_files(self):
        """`SHIPPED` as ``build_py.data_files`` entries ``(package, src_dir, build_dir, filenames)``."""
        entries = []
        for folder, names in shipped_files().items():
            if not names:
                raise RuntimeError(f"_build_data.py: no files to ship in {folder}/ (build from the checkout "
                                   "or from an sdist made by this hook)")
            entries.append(("ulscal", folder, os.path.join(self.build_lib, "ulscal", "data", folder), names))
        return entries

    def _get_data_files(self):                  # the wheel: what build_package_data copies
        return [*super()._get_data_files(), *self._shipped_data_files()]

    def get_data_files_without_manifest(self):  # the sdist's file list (egg_info's manifest_maker)
        return [*super().get_data_files_without_manifest(), *self._shipped_data_files()]

    def get_source_files(self):                 # the sdist carries this hook too
        return [*super().get_source_files(), os.path.basename(__file__)]
