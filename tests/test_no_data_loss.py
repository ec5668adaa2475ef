"""No data loss: no command overwrites its own input, every cloud format is written
atomically with its sidecar, and SIGTERM cleans up like Ctrl-C."""

import hashlib
import os
import shutil
import signal

import cv2
import numpy as np
import pytest

from _captures import write_wall_capture
from ulscal.io.cloud_meta import cloud_meta_path
from ulscal.cli.main import main
from ulscal.io import clouds
from ulscal.io.clouds import read_cloud, write_cloud
from ulscal.io.files import OverwritesInputError, refuse_overwriting_inputs


def digest(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return write_wall_capture(tmp_path_factory.mktemp("cap"), [-450, 0, 450], yaw_deg=25.0, plan_deg=(-8.1, 8.1, 8.1))


def test_convert_refuses_to_overwrite_its_input(capture, tmp_path, capsys):
    c = tmp_path / "c.ply"                                   # the case that lost data: a capture named like a cloud
    shutil.copy(capture["path"], c)
    before = digest(c)
    assert main(["convert", str(c), "--cal", str(capture["cal"]), "--out", str(c), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "would destroy that input" in err and "--out" in err
    assert digest(c) == before and not cloud_meta_path(c).exists()
    # the sidecar may not be an input either, nor may --out be the calibration file
    meta_named = tmp_path / "x.ply.meta.json"
    shutil.copy(capture["path"], meta_named)
    assert main(["convert", str(meta_named), "--cal", str(capture["cal"]), "--out", str(tmp_path / "x.ply"),
                 "--no-progress"]) == 2
    assert "metadata sidecar" in capsys.readouterr().err
    cal_copy = tmp_path / "cal.ply"
    shutil.copy(capture["cal"], cal_copy)
    cal_before = digest(cal_copy)
    assert main(["convert", str(capture["path"]), "--cal", str(cal_copy), "--out", str(cal_copy),
                 "--no-progress"]) == 2
    assert digest(cal_copy) == cal_before
    # a hard link to the input is the input
    link = tmp_path / "link.ply"
    os.link(c, link)
    assert main(["convert", str(c), "--cal", str(capture["cal"]), "--out", str(link), "--no-progress"]) == 2
    assert digest(c) == before
    # and the ordinary case still converts
    assert main(["convert", str(capture["path"]), "--cal", str(capture["cal"]), "--out", str(tmp_path / "ok.ply"),
                 "--no-progress"]) == 0
    assert read_cloud(tmp_path / "ok.ply")["xyz"].shape[0] > 100


def test_refusal_by_folder_patterns_and_symlinks(tmp_path):
    inp = tmp_path / "report.json"
    inp.write_text("{}")
    with pytest.raises(OverwritesInputError, match="would write"):
        refuse_overwriting_inputs([("--out", tmp_path, ("report.json", "*.png"))], [("the scan", inp)])
    refuse_overwriting_inputs([("--out", tmp_path, ("*.png",))], [("the scan", inp)])     # no clash
    sym = tmp_path / "sym.json"
    sym.symlink_to(inp)
    with pytest.raises(OverwritesInputError):
        refuse_overwriting_inputs([("--out", sym)], [("the scan", inp)])


def test_calibrate_intrinsics_refuses_an_out_onto_an_input_image(tmp_path, capsys):
    imgs = tmp_path / "b2"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(6):
        cv2.imwrite(str(imgs / f"view_{i:03d}.png"), rng.integers(0, 255, (60, 80), dtype=np.uint8))
    victim = imgs / "view_005.png"
    before = digest(victim)
    assert main(["calibrate", "intrinsics", "--images", str(imgs), "--target", "chessboard:9x6:25",
                 "--out", str(victim)]) == 2
    err = capsys.readouterr().err
    assert "view_005.png" in err and "would destroy that input" in err
    assert digest(victim) == before
    assert sorted(p.name for p in imgs.iterdir()) == [f"view_{i:03d}.png" for i in range(6)]


@pytest.fixture
def small_cloud():
    rng = np.random.default_rng(3)
    return {"xyz": rng.normal(size=(500, 3)), "intensity": rng.uniform(0, 255, 500)}


def _interrupting(writer, exc_factory):
    """A cloud writer that writes half a file and is then interrupted."""
    def w(path, cloud, *rest):
        with open(path, "wb") as f:
            f.write(b"half a cloud")
        raise exc_factory()
    return w


@pytest.mark.parametrize("suffix", [".las", ".e57", ".ply"])
def test_an_interrupted_write_keeps_the_previous_cloud_and_sidecar(tmp_path, small_cloud, suffix, monkeypatch):
    out = tmp_path / f"good{suffix}"
    meta = tmp_path / f"good{suffix}.meta.json"
    write_cloud(out, small_cloud, sidecars={meta: '{"n": 1}\n'})
    before, meta_before = digest(out), meta.read_text()
    name = {".las": "_write_las", ".e57": "_write_e57", ".ply": "_write_ply"}[suffix]
    for exc in (KeyboardInterrupt, lambda: RuntimeError("disk full")):
        monkeypatch.setattr(clouds, name, _interrupting(getattr(clouds, name), exc))
        with pytest.raises((KeyboardInterrupt, RuntimeError)):
            write_cloud(out, {k: v[:100] for k, v in small_cloud.items()}, sidecars={meta: '{"n": 2}\n'})
        monkeypatch.undo()
        assert digest(out) == before and meta.read_text() == meta_before
        assert sorted(p.name for p in tmp_path.iterdir()) == [out.name, meta.name]       # no temp file left
    # a completed write replaces both, together
    write_cloud(out, {k: v[:100] for k, v in small_cloud.items()}, sidecars={meta: '{"n": 2}\n'})
    assert read_cloud(out)["xyz"].shape[0] == 100 and meta.read_text() == '{"n": 2}\n'


def test_sigterm_during_a_convert_write_leaves_the_previous_cloud(capture, tmp_path, monkeypatch, capsys):
    out = tmp_path / "cloud.las"
    assert main(["convert", str(capture["path"]), "--cal", str(capture["cal"]), "--out", str(out),
                 "--no-progress"]) == 0
    before, meta_before = digest(out), cloud_meta_path(out).read_text()
    handler_before = signal.getsignal(signal.SIGTERM)
    real = clouds._write_las

    def terminated_mid_write(path, cloud):
        real(path, cloud)
        with open(path, "r+b") as f:                    # half written …
            f.truncate(os.path.getsize(path) // 2)
        os.kill(os.getpid(), signal.SIGTERM)            # … when the SIGTERM arrives

    monkeypatch.setattr(clouds, "_write_las", terminated_mid_write)
    assert main(["convert", str(capture["path"]), "--cal", str(capture["cal"]), "--out", str(out),
                 "--temperature-c", "4", "--no-progress"]) == 143
    assert "terminated" in capsys.readouterr().err
    assert digest(out) == before and cloud_meta_path(out).read_text() == meta_before
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name, cloud_meta_path(out).name]
    assert signal.getsignal(signal.SIGTERM) is handler_before                   # the handler is restored


def test_atomic_writes_give_the_mode_of_a_plain_new_file(tmp_path):
    from ulscal.io.files import atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.json", "{}")
        assert (os.stat(tmp_path / "a.json").st_mode & 0o777) == 0o644
    finally:
        os.umask(old)
