"""Writing simulated data sets: PNG images + JSON manifest + NPZ ground truth.

Layout of a scan folder (``ulscal sim scan``)::

    manifest.json        device, scene, water, seed, per-frame step/direction/angle/exposure/file
    frames/000000.png    8- or 16-bit images (laser-off frames are marked in the manifest)
    ground_truth.npz     per stripe row: frame, row, u_px, p_body, p_cam, object_index,
                         incidence_rad, expected_e, n_crossings (concatenated over frames)

All files are written atomically (temporary name, then rename), so an interrupted run never
leaves a half-written file under its final name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ulscal.io.files import atomic_write_text, to_plain

__all__ = ["write_png", "ScanWriter", "read_scan"]


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an 8- or 16-bit single-channel image losslessly."""
    import cv2

    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"images are written as uint8 or uint16; got {image.dtype}")
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), image):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)


class ScanWriter:
    """Accumulates frames of a simulated scan and writes the folder described above."""

    def __init__(self, out_dir, header: dict):
        self.out = Path(out_dir)
        (self.out / "frames").mkdir(parents=True, exist_ok=True)
        self.header = dict(header)
        self.frames: list[dict] = []
        self._gt: list[dict] = []

    def add(self, frame) -> None:
        k = len(self.frames)
        name = f"frames/{k:06d}.png"
        write_png(self.out / name, frame.image)
        self.frames.append({
            "index": k, "file": name, "laser_on": bool(frame.laser_on), "step": int(frame.step),
            "direction": int(frame.direction), "angle_deg": float(frame.angle_deg),
            "exposure_us": float(frame.exposure_us), "T_body_head": frame.T_body_head.tolist(),
            "stripe_rows": int(frame.gt.rows.size),
        })
        if frame.laser_on:
            g = frame.gt.as_dict()
            g["frame"] = np.full(frame.gt.rows.size, k, dtype=np.int64)
            self._gt.append(g)

    def close(self) -> Path:
        keys = ["frame", "rows", "u_px", "p_body", "p_cam", "object_index", "incidence_rad", "expected_e", "n_crossings"]
        arrays = {}
        for key in keys:
            parts = [g[key] for g in self._gt]
            arrays["row" if key == "rows" else key] = np.concatenate(parts) if parts else np.zeros(0)
        tmp = self.out / "ground_truth.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, self.out / "ground_truth.npz")
        manifest = {**self.header, "frames": self.frames, "ground_truth": "ground_truth.npz"}
        atomic_write_text(self.out / "manifest.json", json.dumps(to_plain(manifest), indent=1))
        return self.out / "manifest.json"


def read_scan(folder):
    """Read a simulated scan folder: ``(manifest, images list, ground-truth dict of arrays)``."""
    import cv2

    folder = Path(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    images = [cv2.imread(str(folder / f["file"]), cv2.IMREAD_UNCHANGED) for f in manifest["frames"]]
    with np.load(folder / manifest["ground_truth"]) as z:
        gt = {k: z[k] for k in z.files}
    return manifest, images, gt
