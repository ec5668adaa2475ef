"""Small raw captures of a flat wall, for the tests of conversion and of safe writing."""

from __future__ import annotations

from pathlib import Path

from ulscal.calib.calfile import write_calibration
from ulscal.capture.rawfile import CaptureHeader, RawCaptureWriter, ScanPlan
from ulscal.optics.water import Water
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.synthetic import ground_truth_profiles, true_calibration


def write_wall_capture(folder, steps, *, yaw_deg: float, plan_deg: tuple) -> dict:
    """A uls100 capture of a wall 1.1 m away (12 °C, 30 PSU) at the motor ``steps``, each
    approached upward, and the true calibration beside it.

    Returns ``{"dir", "cal", "path"}`` (folder, calibration file, capture file).
    """
    d = Path(folder)
    dev = load_device("uls100")
    cal = write_calibration(d / "cal.json", true_calibration(dev))
    recs, _, _ = ground_truth_profiles(dev, Scene.wall(1.1, yaw_deg=yaw_deg, size_m=8.0), list(steps),
                                       [1] * len(steps), water=Water(12.0, 30.0))
    hdr = CaptureHeader(dev.serial_number, dev.name, cal.checksum, 12.0, 30.0, ScanPlan(*plan_deg, len(recs)),
                        rows_per_profile=dev.camera.height_px)
    path = d / "cap.ulsraw"
    with RawCaptureWriter.create(path, hdr) as w:
        for r in recs:
            w.append(r)
        w.finish()
    return {"dir": d, "cal": d / "cal.json", "path": path}
