"""`ulscal convert` of raw captures: points against the forward-projected truth, chunking,
calibration checks, torn captures, the metadata sidecar."""

import json
import warnings

import numpy as np
import pytest

from ulscal.calib.calfile import write_calibration
from ulscal.calib.errors import SerialNumberMismatch
from ulscal.capture.errors import CalibrationChecksumMismatch, CaptureDamageWarning, RawCaptureError
from ulscal.capture.rawfile import CaptureHeader, RawCaptureWriter, ScanPlan
from ulscal.sim.synthetic import ground_truth_profiles, true_calibration
from ulscal.capture.convert import ConvertWarning, convert_capture
from ulscal.io.cloud_meta import cloud_meta_path
from ulscal.cli.main import main
from ulscal.io.clouds import read_cloud
from ulscal.optics.water import Water
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene

META_KEYS = {"schema", "device_serial", "device_name", "calibration_checksum", "water", "software_version",
             "created_utc", "source", "n_points", "n_profiles", "blur_correction"}


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """A short capture of a wall (both approach directions) by the true uls100, its exact truth,
    and the calibration with the device's true values."""
    d = tmp_path_factory.mktemp("capture")
    dev = load_device("uls100")
    cal = write_calibration(d / "cal.json", true_calibration(dev))
    steps = [-900, -450, 0, 450, 900, 900, 450, 0, -450]
    dirs = [1, 1, 1, 1, 1, -1, -1, -1, -1]
    water = Water(12.0, 30.0)
    recs, truth, n_water = ground_truth_profiles(dev, Scene.wall(1.1, yaw_deg=25.0, size_m=8.0), steps, dirs,
                                                 water=water)
    hdr = CaptureHeader(dev.serial_number, dev.name, cal.checksum, 12.0, 30.0,
                        ScanPlan(-16.2, 16.2, 8.1, len(recs)), rows_per_profile=dev.camera.height_px)
    path = d / "wall.ulsraw"
    with RawCaptureWriter.create(path, hdr) as w:
        for r in recs:
            w.append(r)
        w.finish()
    return {"dir": d, "dev": dev, "cal": cal, "cal_path": d / "cal.json", "path": path, "recs": recs,
            "truth": truth, "n_water": n_water, "header": hdr}


def truth_of(scan, frame, row):
    t = {(r.index, int(v)): p for r, tr in zip(scan["recs"], scan["truth"]) for v, p in zip(tr["rows"], tr["p_body"])}
    return np.array([t[(int(f), int(v))] for f, v in zip(frame, row)])


def test_capture_converts_onto_the_forward_projected_truth(scan, tmp_path):
    out = tmp_path / "cloud.ply"
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvertWarning)       # an intact, matching capture: no warning
        warnings.simplefilter("error", CaptureDamageWarning)
        # the profiles hold the exact projections of the fan's centre sheet, not blurred
        # measurements: nothing to correct (tests/test_laser_blur.py checks the correction)
        res = convert_capture(scan["path"], scan["cal_path"], out, chunk_profiles=4, progress=False,
                              blur_correction=False)
    c = read_cloud(out)
    n_truth = sum(len(t["rows"]) for t in scan["truth"])
    assert res["n_points"] == c["xyz"].shape[0] == n_truth > 3000       # every stripe row triangulated
    err = np.linalg.norm(c["xyz"] - truth_of(scan, c["frame"], c["row_px"]), axis=1)
    assert err.max() < 1e-5                                              # 0.01 mm: exact model, both directions
    # attributes: intensity is the row's peak, frame the profile index, quality the row's bits
    by_index = {r.index: r for r in scan["recs"]}
    rows = c["row_px"].astype(int)
    assert np.array_equal(c["intensity"], [by_index[int(f)].peak_dn[v] for f, v in zip(c["frame"], rows)])
    assert np.array_equal(c["quality"], [by_index[int(f)].quality[v] for f, v in zip(c["frame"], rows)])
    assert set(np.unique(c["frame"])) == set(by_index)
    assert np.all(c["sigma_m"] > 0) and np.all((c["range_m"] > 0.9) & (c["range_m"] < 2.0))
    # the metadata sidecar, with exactly the keys the jig report reads
    meta = json.loads(cloud_meta_path(out).read_text())
    assert set(meta) == META_KEYS and meta == res["meta"]
    assert meta["blur_correction"] is False                  # turned off for exact columns
    assert meta["schema"] == "ulscal.cloudmeta/1" and meta["device_serial"] == scan["dev"].serial_number
    assert meta["device_name"] == "uls100" and meta["calibration_checksum"] == scan["cal"].checksum
    assert meta["water"] == {"temperature_c": 12.0, "salinity_psu": 30.0, "n_water": pytest.approx(scan["n_water"],
                                                                                                  abs=1e-12)}
    assert meta["source"] == str(scan["path"].resolve()) and meta["n_points"] == n_truth
    assert meta["n_profiles"] == len(scan["recs"]) and meta["created_utc"].endswith("Z")
    t = res["timings_s"]
    assert t["total"] >= t["read"] + t["triangulate"] + t["write"] - 1e-6


def test_chunked_and_unchunked_conversions_are_identical(scan, tmp_path):
    clouds = []
    for n in (1, 4, 1000):
        out = tmp_path / f"c{n}.ply"
        convert_capture(scan["path"], scan["cal_path"], out, chunk_profiles=n, progress=False)
        clouds.append(read_cloud(out))
    for c in clouds[1:]:
        assert c.keys() == clouds[0].keys()
        for k in c:
            assert np.array_equal(c[k], clouds[0][k]), k


def test_calibration_of_another_device_is_refused(scan, tmp_path):
    other = tmp_path / "other.json"
    write_calibration(other, true_calibration(scan["dev"], serial_number="ULS100-SIM-0002"))
    out = tmp_path / "x.ply"
    with pytest.raises(SerialNumberMismatch, match="ULS100-SIM-0001"):
        convert_capture(scan["path"], other, out, progress=False)
    assert main(["convert", str(scan["path"]), "--cal", str(other), "--out", str(out), "--no-progress"]) == 2
    assert not out.exists() and not cloud_meta_path(out).exists()


def test_other_calibration_of_the_same_device_needs_permission(scan, tmp_path):
    doc = true_calibration(scan["dev"]).to_dict()
    doc["provenance"]["notes"] = ["a recalibration"]                # same device, other checksum
    recal = tmp_path / "recal.json"
    cal2 = write_calibration(recal, doc)
    assert cal2.checksum != scan["cal"].checksum
    out = tmp_path / "y.las"
    with pytest.raises(CalibrationChecksumMismatch, match="allow-other-calibration"):
        convert_capture(scan["path"], recal, out, progress=False)
    assert not out.exists()
    with pytest.warns(ConvertWarning, match="not the calibration"):
        res = convert_capture(scan["path"], recal, out, allow_other_calibration=True, progress=False)
    assert res["calibration_checksum"] == cal2.checksum != res["capture_calibration_checksum"]
    assert json.loads(cloud_meta_path(out).read_text())["calibration_checksum"] == cal2.checksum
    c = read_cloud(out)                                              # LAS: 0.01 mm integer grid
    assert np.max(np.linalg.norm(c["xyz"] - truth_of(scan, c["frame"], c["row_px"]), axis=1)) < 2e-5


def test_torn_capture_converts_its_complete_prefix_with_a_warning(scan, tmp_path, capsys):
    torn = tmp_path / "torn.ulsraw"
    data = scan["path"].read_bytes()
    # drop the end record and half of the last profile: a capture killed while writing it
    last = len(data)
    with RawCaptureWriter.create(tmp_path / "probe.ulsraw", scan["header"]) as w:
        for r in scan["recs"][:-1]:
            w.append(r)
        cut = (tmp_path / "probe.ulsraw").stat().st_size
    torn.write_bytes(data[:cut + (last - cut) // 3])
    out = tmp_path / "torn.ply"
    with warnings.catch_warnings(record=True) as ws:
        warnings.simplefilter("always")
        res = convert_capture(torn, scan["cal_path"], out, progress=False)
    ours = [(w.category, str(w.message)) for w in ws if w.category in (CaptureDamageWarning, ConvertWarning)]
    assert len(ours) == 2
    assert ours[0][0] is CaptureDamageWarning and "torn tail" in ours[0][1]
    assert ours[1][0] is ConvertWarning and "1 of 9 planned profiles are missing" in ours[1][1]
    assert res["n_profiles"] == len(scan["recs"]) - 1 and res["torn_bytes"] > 0 and res["n_missing"] == 1
    c = read_cloud(out)
    full = tmp_path / "full.ply"
    convert_capture(scan["path"], scan["cal_path"], full, progress=False)
    f = read_cloud(full)
    keep = f["frame"] != scan["recs"][-1].index
    assert np.array_equal(c["xyz"], f["xyz"][keep]) and np.array_equal(c["frame"], f["frame"][keep])
    assert json.loads(cloud_meta_path(out).read_text())["n_profiles"] == len(scan["recs"]) - 1
    # the CLI says so on stderr and still succeeds
    out2 = tmp_path / "torn2.ply"
    assert main(["convert", str(torn), "--cal", str(scan["cal_path"]), "--out", str(out2), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "torn tail" in err and out2.exists()


def test_water_override_and_bad_inputs(scan, tmp_path, capsys):
    out = tmp_path / "w.ply"
    assert main(["convert", str(scan["path"]), "--cal", str(scan["cal_path"]), "--out", str(out), "--no-progress",
                 "--temperature-c", "4", "--salinity-psu", "0", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    meta = json.loads(cloud_meta_path(out).read_text())
    n4 = Water(4.0, 0.0).refractive_index(532.0)
    assert meta["water"] == {"temperature_c": 4.0, "salinity_psu": 0.0, "n_water": pytest.approx(n4, abs=1e-12)}
    assert res["meta"] == meta
    # wrong water moves the points (refraction matters): the truth was captured at 12 °C, 30 PSU
    c = read_cloud(out)
    assert np.median(np.linalg.norm(c["xyz"] - truth_of(scan, c["frame"], c["row_px"]), axis=1)) > 1e-4
    # an unknown output format is refused before converting; so is an input that is no capture
    assert main(["convert", str(scan["path"]), "--cal", str(scan["cal_path"]), "--out", str(tmp_path / "c.txt"),
                 "--no-progress"]) == 2
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\0" * 100)
    assert main(["convert", str(junk), "--cal", str(scan["cal_path"]), "--out", str(out), "--no-progress"]) == 2
    assert "neither a raw capture" in capsys.readouterr().err
    empty = tmp_path / "empty.ulsraw"
    RawCaptureWriter.create(empty, scan["header"]).close()
    with pytest.raises(RawCaptureError, match="no complete profile"):
        convert_capture(empty, scan["cal_path"], tmp_path / "e.ply", progress=False)
    assert not (tmp_path / "e.ply").exists()


def test_scan_folder_conversion_writes_the_sidecar_too(scan, tmp_path):
    folder = tmp_path / "simscan"
    assert main(["sim", "scan", "--scene", "wall:1.0:15", "--sector-deg", "-1", "1", "--step-deg", "1",
                 "--temperature-c", "12", "--salinity-psu", "30", "--out", str(folder)]) == 0
    out = tmp_path / "scan.ply"
    assert main(["convert", str(folder), "--cal", str(scan["cal_path"]), "--out", str(out), "--no-progress"]) == 0
    meta = json.loads(cloud_meta_path(out).read_text())
    c = read_cloud(out)
    assert set(meta) == META_KEYS and meta["n_points"] == c["xyz"].shape[0] > 500
    assert meta["blur_correction"] is True                   # the calibration has the lens data
    n_laser = sum(f["laser_on"] for f in json.loads((folder / "manifest.json").read_text())["frames"])
    assert meta["n_profiles"] == n_laser >= 2 and meta["device_serial"] == scan["dev"].serial_number
    assert meta["source"] == str(folder.resolve()) and meta["water"]["temperature_c"] == 12.0


def test_a_frame_of_another_size_in_a_scan_folder_is_refused(scan, tmp_path, capsys):
    """Issue 20 item 7: an odd-sized frame was triangulated with the calibration of another size
    (bogus points at 6 m); it is refused naming the frame and both sizes, and nothing is written."""
    import cv2

    folder = tmp_path / "simscan"
    assert main(["sim", "scan", "--scene", "wall:1.0:15", "--sector-deg", "-1", "1", "--step-deg", "1",
                 "--out", str(folder)]) == 0
    frames = json.loads((folder / "manifest.json").read_text())["frames"]
    victim = folder / next(f["file"] for f in frames if f["laser_on"])
    img = cv2.imread(str(victim), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(victim), img[:-2, :-6])                          # 746 × 580
    out = tmp_path / "scan.ply"
    capsys.readouterr()
    assert main(["convert", str(folder), "--cal", str(scan["cal_path"]), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert victim.name in err and "746×580" in err and "752×582" in err and "Traceback" not in err
    assert not out.exists() and not cloud_meta_path(out).exists()
    cv2.imwrite(str(victim), np.dstack([img, img, img]))               # a colour frame of the right size
    assert main(["convert", str(folder), "--cal", str(scan["cal_path"]), "--out", str(out), "--no-progress"]) == 2
    assert "3 channels" in capsys.readouterr().err and not out.exists()


def test_chunked_ply_writer_reads_back_like_open3d_writes(tmp_path):
    from ulscal.io.clouds import CloudFormatError, write_cloud, write_cloud_chunks

    rng = np.random.default_rng(4)
    n = 5000
    cloud = {"xyz": rng.normal(size=(n, 3)), "intensity": rng.uniform(0, 255, n), "frame": rng.integers(0, 9000, n),
             "row_px": rng.integers(0, 582, n).astype(float), "quality": rng.integers(0, 64, n).astype(np.uint8)}
    write_cloud(tmp_path / "o3d.ply", cloud)
    chunks = [{k: v[i:i + 700] for k, v in cloud.items()} for i in range(0, n, 700)]
    write_cloud_chunks(tmp_path / "ours.ply", chunks)
    a, b = read_cloud(tmp_path / "o3d.ply"), read_cloud(tmp_path / "ours.ply")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    with pytest.raises(CloudFormatError, match="keys"):
        write_cloud_chunks(tmp_path / "bad.ply", [chunks[0], {"xyz": chunks[1]["xyz"]}])
    with pytest.raises(CloudFormatError, match="int32"):
        write_cloud_chunks(tmp_path / "big.ply", [{"xyz": np.zeros((1, 3)), "frame": np.array([2**40])}])
    assert not (tmp_path / "bad.ply").exists() and not (tmp_path / "big.ply").exists()
    assert not list(tmp_path.glob("*.tmp"))
