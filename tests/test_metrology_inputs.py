"""Report inputs: a cloud that cannot be measured, or a malformed sidecar, is a typed error
naming the problem; a missing sidecar is not an error (the header says "unknown")."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ulscal.errors import UlscalError
from ulscal.io.clouds import write_cloud
from ulscal.metrology.errors import CloudInputError, MetaError, RegistrationError
from ulscal.metrology.scan import META_SCHEMA, UNKNOWN, find_meta, load_meta, load_scan

META = {"schema": META_SCHEMA, "device_serial": "ULS100-SIM-0001", "device_name": "uls100",
        "calibration_checksum": "sha256:0123abcd", "water": {"temperature_c": 10.0, "salinity_psu": 35.0,
                                                             "n_water": 1.3406},
        "software_version": "0.1.0", "created_utc": "2026-01-01T00:00:00Z", "source": "scan.ulsraw",
        "n_points": 5000, "n_profiles": 50}


def _cloud(n=5000, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (n, 3))
    return {"xyz": xyz, "sigma_m": np.full(n, 1e-3), "frame": np.arange(n) // 100, "range_m": np.linalg.norm(xyz, axis=1)}


def test_errors_are_typed():
    for e in (CloudInputError, MetaError, RegistrationError):
        assert issubclass(e, UlscalError)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(CloudInputError, match="no such cloud file"):
        load_scan(tmp_path / "nope.ply")
    bad = tmp_path / "scan.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(CloudInputError, match="unknown cloud format"):
        load_scan(bad)
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a ply file at all")
    with pytest.raises(CloudInputError):
        load_scan(junk)


def test_too_few_points_and_non_finite_rows(tmp_path):
    p = write_cloud(tmp_path / "small.ply", _cloud(50))
    with pytest.raises(CloudInputError, match="only 50 usable points"):
        load_scan(p)
    c = _cloud(3000)
    c["xyz"][:7] = np.nan
    p = write_cloud(tmp_path / "nan.ply", c)
    s = load_scan(p)
    assert s.xyz.shape == (2993, 3) and np.all(np.isfinite(s.xyz))
    assert all(v.shape == (2993,) for v in s.attributes.values())
    assert any("7 of 3000 points" in n for n in s.notes)


def test_bad_attributes_are_ignored_not_trusted(tmp_path):
    c = _cloud(3000)
    c["sigma_m"][5] = -1.0
    s = load_scan(write_cloud(tmp_path / "a.ply", c))
    assert "sigma_m" not in s.attributes and any("sigma_m" in n for n in s.notes)
    assert s.attr("frame").dtype.kind == "i"


def test_sidecar_found_read_and_checked(tmp_path):
    p = write_cloud(tmp_path / "scan.ply", _cloud(3000))
    s = load_scan(p)                                      # no sidecar: unknown, not an error
    assert s.meta["device_serial"] == UNKNOWN and s.meta["water"]["salinity_psu"] == UNKNOWN
    assert s.meta_path is None and any("no metadata" in n for n in s.notes)
    for name in ("scan.ply.meta.json", "scan.meta.json"):
        side = tmp_path / name
        side.write_text(json.dumps({**META, "n_points": 3000}))
        assert find_meta(p) == side
        s = load_scan(p)
        assert s.meta["device_serial"] == "ULS100-SIM-0001" and s.meta["water"]["n_water"] == 1.3406
        side.unlink()
    m = {**META, "n_points": 3000}
    del m["calibration_checksum"]
    f = tmp_path / "m.json"
    f.write_text(json.dumps(m))
    assert load_meta(f)["calibration_checksum"] == UNKNOWN
    assert load_scan(p, meta=f).meta_path == f


@pytest.mark.parametrize("text, match", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    (json.dumps({**META, "schema": "ulscal.cloudmeta/0"}), "schema"),
    (json.dumps({**META, "water": 35.0}), "'water' must be an object"),
])
def test_malformed_sidecar_is_a_meta_error(tmp_path, text, match):
    f = tmp_path / "m.json"
    f.write_text(text)
    with pytest.raises(MetaError, match=match):
        load_meta(f)
    with pytest.raises(MetaError):
        load_scan(write_cloud(tmp_path / "s.ply", _cloud(2000)), meta=f)
    with pytest.raises(MetaError, match="no such metadata"):
        load_meta(tmp_path / "absent.json")


def test_a_sidecar_of_another_cloud_is_refused(tmp_path):
    """--meta naming another cloud (another point count) would put another device in the header."""
    p = write_cloud(tmp_path / "scan.ply", _cloud(3000))
    f = tmp_path / "other.meta.json"
    f.write_text(json.dumps(META))                       # 5000 points: another cloud's
    with pytest.raises(MetaError, match="5000 points.*holds 3000.*another cloud"):
        load_scan(p, meta=f)
    (tmp_path / "scan.ply.meta.json").write_text(json.dumps(META))
    with pytest.raises(MetaError, match="another cloud"):
        load_scan(p)
    no_count = {k: v for k, v in META.items() if k != "n_points"}
    f.write_text(json.dumps(no_count))
    assert load_scan(p, meta=f).meta["device_serial"] == "ULS100-SIM-0001"      # nothing to check it by
