"""Metrology of scans of the test jig: registration, features, measurements, deviations, reports.

Stages (each a module with plain functions on arrays; files only at the edges):

- `ulscal.metrology.scan` — read and check a cloud and its ``<cloud>.meta.json`` sidecar;
- `ulscal.metrology.registration` — ``T_jig_body``: coarse from the mounting pose (FPFH + RANSAC
  as fallback), point-to-plane ICP, fitness / RMSE, uniqueness restarts, pose covariance;
- `ulscal.metrology.bosses` — boss-face centres from a line scan (ray model of the step edges);
- `ulscal.metrology.fits` — robust planes, spheres fitted along the rays, range statistics;
- `ulscal.metrology.features` — every feature of the jig model (Table-1 lengths, PS, PF, SD,
  F, planes, angles) with its uncertainty and pass/fail;
- `ulscal.metrology.deviation` — signed cloud-to-mesh deviation, error vs range and incidence;
- `ulscal.metrology.report` — ``report.json`` + self-contained ``report.html`` + PNGs
  (`run_report`, the whole stage; ``ulscal report`` on the command line);
- `ulscal.metrology.synthetic` — a fast geometric line-scan simulator of the jig for tests.

Heavy imports (Open3D, SciPy, matplotlib) happen inside the functions that need them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ulscal.metrology.errors import CloudInputError, MetaError, MetrologyError, RegistrationError

if TYPE_CHECKING:
    from _typeshed import StrPath

    from ulscal.jigs.models import JigModel

__all__ = ["MetrologyError", "CloudInputError", "MetaError", "RegistrationError", "run_report"]


def run_report(cloud_path: StrPath, jig: StrPath | JigModel, out_dir: StrPath,
               meta: StrPath | dict[str, Any] | None = None, **kwargs: Any) -> dict[str, Any]:
    """Make the jig report of a scan; see `ulscal.metrology.report.run_report`."""
    from ulscal.metrology.report import run_report as _run

    return _run(cloud_path, jig, out_dir, meta, **kwargs)
