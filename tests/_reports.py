"""Small reports for the tests of the report builder, and the check that a page is self-contained."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np

#: Text a reader must never see in a report (a number that is not one).
NOT_A_NUMBER = re.compile(r"\b(nan|inf|infinity)\b", re.IGNORECASE)


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag in ("script", "link", "iframe", "object", "embed", "base"):
            self.tags.append(tag)
        for name, value in attrs:
            if name in ("src", "href", "srcset", "data", "poster", "action") and value is not None:
                self.refs.append(value)


def external_references(html: str) -> list[str]:
    """Everything in ``html`` that would load something from outside the page: a ``src`` /
    ``href`` other than a ``data:`` URI or an ``#anchor``, a CSS ``url(...)`` or ``@import``,
    and ``<script>``, ``<link>``, ``<iframe>`` … tags. Empty for a self-contained page."""
    p = _Refs()
    p.feed(html)
    bad = [r for r in p.refs if not (r.startswith("data:") or r.startswith("#"))]
    bad += [f"<{t}>" for t in p.tags]
    bad += [m.group(0) for m in re.finditer(r"url\((?!\s*['\"]?data:)[^)]*\)|@import", html)]
    return bad


def intrinsics_result(n_views: int = 8, seed: int = 4):
    """An intrinsics calibration of uls100's camera from synthetic corners (a second or two)."""
    from ulscal.calib.intrinsics import calibrate_intrinsics
    from ulscal.geometry.transforms import apply_points
    from ulscal.jigs.targets import ChessboardTarget
    from ulscal.scanner.device import load_device
    from ulscal.sim.targets_render import random_board_poses

    dev = load_device("uls100")
    target = ChessboardTarget(9, 6, 0.025)
    rng = np.random.default_rng(seed)
    obj = target.corners_board()
    imgs = []
    for T in random_board_poses(dev, target, n_views, rng):
        q, ok = dev.camera.project(apply_points(T, obj))
        assert ok.all()
        imgs.append(q + rng.normal(0.0, 0.1, q.shape))
    size = (dev.camera.width_px, dev.camera.height_px)
    return calibrate_intrinsics([obj] * n_views, imgs, size, names=[f"board_{k:02d}.png" for k in range(n_views)],
                                holdout=2)


def write_reports(root: Path) -> dict:
    """The intrinsics, station, jig and sonar-corners reports on small inputs, in ``root``.

    Returns ``{name: path of its HTML page}``. The station runs on 6 board views and 2 rig
    stops, the jig report on a 1° scan of the test jig (some of whose boss faces are too thinly
    sampled to be measured: the "not measured" cases); about 20 s in all.
    """
    from ulscal.calib.report import write_intrinsics_report
    from ulscal.calib.station import run_station
    from ulscal.io.clouds import write_cloud
    from ulscal.jigs.models import load_jig
    from ulscal.metrology import run_report
    from ulscal.metrology.synthetic import simulate_jig_scan
    from ulscal.sim.station import simulate_station

    root = Path(root)
    pages = {}
    html, _ = write_intrinsics_report(root / "intrinsics", intrinsics_result(),
                                      detection_rejected={"blurred.png": "no chessboard found"},
                                      meta={"serial_number": "0123", "images": "boards/"})
    pages["intrinsics"] = html
    images = simulate_station("uls100", root / "station_images", n_boards=6, seed=5, progress=False,
                              rig_slides=(0.0, 0.01))
    res = run_station(images, root / "cal.json", device="uls100", report_dir=root / "station", progress=False)
    pages["station"] = res.report_dir / "report.html"
    scan = simulate_jig_scan(load_jig("test_jig"), seed=3, step_deg=1.0)
    cloud = write_cloud(root / "scan.ply", scan.cloud)
    pages["jig"] = Path(run_report(cloud, "test_jig", root / "jig")["paths"]["html"])
    pages["corners"] = write_corners_page(root / "corners")
    return pages


def corners_doc() -> dict:
    """A small document of `ulscal.msis.corners_report.corners_document`'s schema (one corner,
    one scan, a corner whose covariance is unknown)."""
    corner = {"revolution": 0, "time": 1.5, "x": 2.0, "y": -1.25, "covariance": [[1e-4, 0.0], [0.0, 4e-4]],
              "angle_deg": 90.2, "orientation_deg": 12.0, "support": 40, "score": 0.93, "kind": "concave",
              "landmark": 0}
    return {"schema": "ulscal.msis_corners/1", "revolutions": 1, "frame": "sonar", "static": True, "preset": "pool",
            "recording": "/data/pool.ulsraw", "mode": "continuous",
            "corners": [corner, {**corner, "covariance": [[None, None], [None, None]], "score": None, "landmark": 1}],
            "scans": [{"revolution": 0, "beams": [0, 200], "returns": 180, "points": 170, "corners": 2, "why": "",
                       "segmentation": {"why": ""}}],
            "map": {"landmarks": [{"x": 2.0, "y": -1.25, "angle_deg": 90.2, "n_seen": 1, "revolutions": [0]}]},
            "repeatability": {"corners_after_the_first_scan": 0, "found_in_an_earlier_scan": 0, "fraction": None}}


def write_corners_page(folder: Path) -> Path:
    """`corners_html` of `corners_doc` with a small PNG, written to ``folder/corners.html``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ulscal.io.report_html import png_bytes
    from ulscal.msis.corners_report import corners_html

    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0, 1], [0, 1])
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "corners.html"
    path.write_text(corners_html(corners_doc(), png_bytes(fig, dpi=60)), encoding="utf-8")
    return path
