"""Chessboard corner accuracy: ulscal's detector against plain OpenCV recipes.

Two yardsticks:

* **rendered** — noise-free (and, with ``--noise``, noisy) renders of a 9×6 chessboard on the
  ``uls100`` camera at three distance bands (`ulscal.sim.targets_render`), where the true
  corner pixels are known: RMS and max corner error (px);
* **real** — the 25 real 640×512 views in ``../shared/data/real/chessboard_9x6``: the RMS
  reprojection error of a 5-term calibration on all views (no ground truth; lower means the
  corners are more self-consistent). Reference (SOURCE.md): 0.149 px.

Recipes: ``ulscal`` (`ulscal.calib.detect.detect_corners`: per-corner half-window
``clip(floor(0.5 s), 2, 11)``), ``subpix11`` (findChessboardCorners + cornerSubPix 11×11,
the tutorial's), ``subpix5``, ``sb`` (findChessboardCornersSB with CALIB_CB_ACCURACY) and
``raw`` (findChessboardCorners alone).

Usage::

    python benchmarks/corner_detect.py [--views 8] [--noise]

prints one JSON document.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "chessboard_9x6"


def _recipes():
    import cv2
    import numpy as np

    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)

    def classic(img, size, win):
        ok, c = cv2.findChessboardCorners(img, size, None)
        if not ok:
            return None
        if win:
            c = cv2.cornerSubPix(img, c, (win, win), (-1, -1), crit)
        return c.reshape(-1, 2).astype(np.float64)

    def sb(img, size):
        ok, c = cv2.findChessboardCornersSB(img, size, cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
        return c.reshape(-1, 2).astype(np.float64) if ok else None

    return {
        "raw": lambda img, size: classic(img, size, 0),
        "subpix5": lambda img, size: classic(img, size, 5),
        "subpix11": lambda img, size: classic(img, size, 11),
        "sb": sb,
    }


def run(views: int = 8, noise: bool = False, seed: int = 7) -> dict:
    import cv2
    import numpy as np

    from ulscal.calib.detect import detect_corners
    from ulscal.calib.errors import DetectionError
    from ulscal.jigs.targets import ChessboardTarget
    from ulscal.scanner.device import load_device
    from ulscal.sim.targets_render import random_board_poses, render_target_view

    recipes = _recipes()
    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    size = (9, 6)
    rendered = {}
    rng = np.random.default_rng(seed)
    H = dev.camera.height_px
    f = dev.camera.fy_px
    span = tg.extent_m()[3] - tg.extent_m()[1]
    bands = {"large (board 70-85 % of height)": (f * span / (0.85 * H), f * span / (0.7 * H)),
             "medium (45-70 %)": (f * span / (0.7 * H), f * span / (0.45 * H)),
             "small (30-45 %)": (f * span / (0.45 * H), f * span / (0.3 * H))}
    for band, dist in bands.items():
        poses = random_board_poses(dev, tg, views, rng, distance_m=dist, max_roll_deg=180.0)
        errs = {k: [] for k in ["ulscal", *recipes]}
        fails = {k: 0 for k in errs}
        for T in poses:
            ti = render_target_view(dev, tg, T, rng=rng, noise=noise)
            truth = ti.corners_px
            for k in errs:
                if k == "ulscal":
                    try:
                        c = detect_corners(ti.image, tg).corners_px
                    except DetectionError:
                        c = None
                else:
                    c = recipes[k](ti.image, size)
                if c is None:
                    fails[k] += 1
                    continue
                e1 = np.linalg.norm(c - truth, axis=1)
                e2 = np.linalg.norm(c[::-1] - truth, axis=1)   # plain OpenCV may return the grid reversed
                errs[k].append(e1 if np.median(e1) < np.median(e2) else e2)
        rendered[band] = {k: ({"rms_px": float(np.sqrt(np.mean(np.concatenate(v) ** 2))),
                               "max_px": float(np.max(np.concatenate(v))), "failed_views": fails[k]}
                              if v else {"failed_views": fails[k]}) for k, v in errs.items()}
    real = {}
    files = sorted(REAL.glob("*.jpg"))
    if files:
        tgr = ChessboardTarget(9, 6, 1.0)
        imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
        objp = tgr.corners_board().astype(np.float32)
        for k in ["ulscal", *recipes]:
            t0 = time.perf_counter()
            pts = []
            for img, p in zip(imgs, files):
                if k == "ulscal":
                    pts.append(detect_corners(img, tgr, name=p.name).corners_px)
                else:
                    pts.append(recipes[k](img, size))
            dt = time.perf_counter() - t0
            if any(c is None for c in pts):
                real[k] = {"failed_views": sum(c is None for c in pts)}
                continue
            rms, *_ = cv2.calibrateCamera([objp] * len(pts), [c.astype(np.float32) for c in pts],
                                          (imgs[0].shape[1], imgs[0].shape[0]), None, None)
            real[k] = {"calibration_rms_px": float(rms), "detect_s_per_image": dt / len(files)}
    return {"noise": noise, "views_per_band": views, "rendered_uls100": rendered, "real_chessboard_9x6": real,
            "reference_real_rms_px": 0.149}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--noise", action="store_true")
    p.add_argument("--seed", type=int, default=7)
    a = p.parse_args(argv)
    json.dump(run(a.views, a.noise, a.seed), sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
