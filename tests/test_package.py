"""Packaging: the built-in data resolves through `ulscal.data_dir`, and ships in the wheel.

Fast checks without building a wheel (``.ci/wheel_smoke.sh`` builds one, installs it into a
fresh venv and runs the installed command): every loader of built-in data locates its folder
through the one resource function, every file of ``jig_models/`` is found (and loads) through a
loader, no module locates data outside the package, the build configuration ships every data
file and ``py.typed``, and ``python -m ulscal`` runs.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import ulscal
from ulscal import data_dir
from ulscal.calib.head import FIXTURE_DIR, list_head_fixtures, load_head_fixture
from ulscal.jigs.models import JIG_DIR, list_jigs, load_jig
from ulscal.protocol.table import TABLE_PATH, load_table
from ulscal.scanner.device import DEVICE_DIR, list_devices, load_device
from ulscal.sim.msis import SCENE_DIR, list_msis_scenes, load_msis_scene

ROOT = Path(__file__).resolve().parents[1]
PKG = Path(ulscal.__file__).resolve().parent
IN_CHECKOUT = PKG == ROOT / "ulscal"


def test_every_loader_locates_its_folder_through_data_dir():
    jigs = data_dir("jig_models")
    for name, d in [("ulscal.jigs.models.JIG_DIR", JIG_DIR), ("ulscal.calib.head.FIXTURE_DIR", FIXTURE_DIR),
                    ("ulscal.sim.msis.SCENE_DIR", SCENE_DIR)]:
        assert Path(d) == jigs, f"{name} = {d}, not data_dir('jig_models') = {jigs}"
    assert Path(DEVICE_DIR).resolve() == data_dir("devices").resolve()
    assert Path(TABLE_PATH).resolve().parent == PKG / "protocol"


def test_data_dir_is_the_package_copy_or_the_checkout_folder():
    d = data_dir("jig_models")
    assert d in (PKG / "data" / "jig_models", ROOT / "jig_models"), d
    if IN_CHECKOUT:                          # a checkout has one copy: the top-level folder
        assert d == ROOT / "jig_models" and not (PKG / "data" / "jig_models").exists()
    assert data_dir("devices") == PKG / "data" / "devices"
    with pytest.raises(FileNotFoundError, match="no_such_data"):
        data_dir("no_such_data")


def test_every_data_file_is_found_and_loads_through_a_loader():
    jigs, fixtures, scenes, devices = list_jigs(), list_head_fixtures(), list_msis_scenes(), list_devices()
    assert "test_jig" in jigs and {"uls100", "wide"} <= set(fixtures) & set(devices) and "pool" in scenes
    found = ({f"{n}.json" for n in jigs} | {f"head_fixture_{n}.json" for n in fixtures}
             | {f"msis_{n}.json" for n in scenes})
    files = {p.name for p in data_dir("jig_models").glob("*.json")}
    assert files == found, f"data files no loader finds: {sorted(files - found)}; missing: {sorted(found - files)}"
    for n in jigs:
        load_jig(n)
    for n in fixtures:
        load_head_fixture(n)
    for n in scenes:
        load_msis_scene(n)
    assert {p.stem for p in data_dir("devices").glob("*.json")} == set(devices)
    for n in devices:
        load_device(n)
    load_table(TABLE_PATH)


_FILE_PATH = re.compile(r"Path\(__file__\)(?:\.resolve\(\))?((?:\.parent\b)*)(?:\.parents\[(\d+)\])?")


def test_no_module_locates_data_outside_the_package():
    """A data folder is found with `ulscal.data_dir`, not by walking up from ``__file__`` out of
    ``ulscal/`` (the installed package has no repository around it)."""
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        if rel == Path("__init__.py"):
            continue                                     # data_dir itself: the checkout fallback
        for k, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in _FILE_PATH.finditer(line):
                ups = m.group(1).count(".parent") + (int(m.group(2)) + 1 if m.group(2) else 0)
                if ups > len(rel.parts):
                    bad.append(f"ulscal/{rel}:{k}: {line.strip()}")
    assert not bad, "paths outside the package (use ulscal.data_dir):\n" + "\n".join(bad)


@pytest.mark.skipif(not IN_CHECKOUT, reason="needs the source checkout (pyproject.toml, _build_data.py)")
def test_the_build_configuration_ships_every_data_file():
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    patterns = conf["package-data"]["ulscal"]
    assert "py.typed" in patterns and (PKG / "py.typed").is_file()
    for pat in patterns:
        assert list(PKG.glob(pat)), f"package-data pattern {pat!r} matches no file"
    shipped = {p.relative_to(PKG).as_posix() for pat in patterns for p in PKG.glob(pat)}
    assert {"data/devices/uls100.json", "protocol/messages.json"} <= shipped
    from ulscal.io.report_html import TEMPLATE_FILES

    assert {f"io/templates/{name}" for name in TEMPLATE_FILES} <= shipped          # the report builder's
    hook, cls = conf["cmdclass"]["build_py"].rsplit(".", 1)
    spec = importlib.util.spec_from_file_location(hook, ROOT / f"{hook}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert hasattr(mod, cls)
    names = mod.shipped_files()
    assert set(names) == {"jig_models"}
    assert {p.name for p in (ROOT / "jig_models").glob("*.json")} <= set(names["jig_models"])


def test_python_dash_m_ulscal():
    r = subprocess.run([sys.executable, "-m", "ulscal", "--version"], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"ulscal {ulscal.__version__}"
    r = subprocess.run([sys.executable, "-m", "ulscal", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("usage: ulscal "), (r.stdout[:200], r.stderr)
