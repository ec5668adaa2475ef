"""`ulscal msis match` and `ulscal msis localize`: the acoustic image as a likelihood field (seed 001;
docs/msis_matching.md).

match: every revolution's acoustic image (motion-compensated with the navigation) becomes a
likelihood field I_i, every revolution's segmented returns a range scan S_j; S_j is matched on
I_i for the chosen pairs i ≠ j from the dead-reckoning prior (coarse-to-fine search, then a local
optimisation), with a covariance from the curvature of the negative log-likelihood. The matches
are chained in a pose graph with the dead reckoning into a corrected trajectory, and the fields,
placed by it, into a map for `localize`. Without --nav the vehicle is static.

localize: a particle filter from a uniform start over a map written by `match` (map.npz), its
particles weighted by the same score.

Exit codes: 0 done; 2 bad input (a recording with fewer than 2 full revolutions, a navigation
file that does not cover it, an unreadable map, bad options).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

MATCH_FILES = ("matches.json", "trajectory_corrected.csv", "map.npz")
LOCALIZE_FILES = ("localization.json", "localization.csv", "localization.png")


def add_msis_match_parsers(ss) -> None:
    """Register ``match`` and ``localize`` under ``ulscal msis``."""
    from ulscal.cli.msis_cmd import _output_folder_args, _recording_args
    from ulscal.cli.validate import SEED, Number, PathArg, Spec

    doc = (__doc__ or "").split("\n\n", 1)[1]
    m = ss.add_parser("match", help="scan matching between revolutions on the acoustic likelihood field (seed 001)",
                      description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    _recording_args(m)
    _nav_args(m)
    m.add_argument("--pairs", default="consecutive", metavar="WHICH",
                   type=Spec("consecutive, multi or I:J,I:J", _pairs_syntax, keep_text=True),
                   help="revolution pairs: consecutive (i, i+1), multi (gaps of 1, 2 and 4 revolutions), or any "
                        "pairs i ≠ j as a list I:J,I:J (default: %(default)s)")
    m.add_argument("--method", default="acoustic", choices=["acoustic", "sog", "ndt", "icp_point", "icp_line"],
                   help="acoustic likelihood field (seed 001), or a baseline on the range scans (default: %(default)s)")
    m.add_argument("--one-way", dest="both_ways", action="store_false",
                   help="match each pair one way only (j onto i); by default each pair is also matched the other way "
                        "(i onto j) and the two are fused, weighted by their covariances: smaller errors for twice "
                        "the matching time (docs/msis_matching.md)")
    m.add_argument("--no-png", action="store_true", help="do not draw the score surfaces")
    _output_folder_args(m)
    m.set_defaults(func=run_match)

    lo = ss.add_parser("localize", help="Monte Carlo localisation of a recording in an acoustic map (map.npz)",
                       description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    _recording_args(lo)
    _nav_args(lo)
    lo.add_argument("--map", required=True, metavar="MAP.npz", type=PathArg("in-file", "map"),
                    help="a map written by `ulscal msis match` (map.npz)")
    lo.add_argument("--particles", type=Number(int, 100, 10**6), default=40000,
                    help="particles of the uniform start, 100..10⁶ (default: %(default)s)")
    lo.add_argument("--seed", type=SEED, default=0, help="random seed (default: %(default)s)")
    _output_folder_args(lo)
    lo.set_defaults(func=run_localize)


def _nav_args(p) -> None:
    from ulscal.cli.msis_cmd import SONAR_POSE
    from ulscal.cli.validate import POSITIVE, PathArg

    p.add_argument("--nav", default=None, metavar="NAV.csv", type=PathArg("in-file", "navigation file"),
                   help="navigation on the recording's clock: a DVL/compass log time_s,u_m_s,v_m_s,heading_rad (fused "
                        "by the EKF) or poses time_s,x_m,y_m,theta_rad[,var_x,var_y,var_theta] (default: static)")
    p.add_argument("--sonar-pose", default="0,0,0", metavar="X,Y,DEG", type=SONAR_POSE,
                   help="mounting of the sonar on the vehicle: x, y in m, yaw in degrees (default: %(default)s)")
    p.add_argument("--fill", default="window", choices=["nearest", "window"],
                   help="gap filling of the acoustic images (default: %(default)s)")
    p.add_argument("--resolution-m", type=POSITIVE, default=None,
                   help="pixel size of the fields, m (default: the bin length, at least 0.15 m)")


def _bad_input(msg: str):
    from ulscal.cli.msis_cmd import _bad_input as bad

    return bad(msg)


def _prepare_out(args, names) -> Path:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _bad_input(f"--out {out} exists and is not a folder")
    existing = [n for n in names if (out / n).exists()]
    if existing and not args.force:
        raise _bad_input(f"--out {out} already holds {', '.join(existing)}: choose another folder or pass --force")
    from ulscal.io.files import refuse_overwriting_inputs

    refuse_overwriting_inputs([(f"--out {out}/{n}", out / n) for n in names],
                              [("the recording", args.recording), ("the navigation file", args.nav),
                               ("the map", getattr(args, "map", None))])
    return out


def _histories(args, min_revolutions: int):
    from ulscal.cli.msis_cmd import _open
    from ulscal.cli.validate import naming, reading
    from ulscal.msis.dead_reckoning import read_nav_csv, static_track
    from ulscal.msis.likelihood import FieldParams, Histories
    from ulscal.msis.poses import PoseCoverageError

    x_vs = args.sonar_pose                       # (x_m, y_m, theta_rad), checked by its argparse type
    track = None
    if args.nav:
        with reading("--nav", args.nav, "navigation file"):
            track = read_nav_csv(args.nav)
    beams = _open(args)
    if track is None:
        track = static_track(beams.time_s[0], beams.time_s[-1]) if len(beams) else static_track(0.0, 1.0)
    params = FieldParams(fill=args.fill, resolution_m=args.resolution_m)
    with naming(f"--nav {args.nav}" if args.nav else "the recording", PoseCoverageError):
        return Histories(beams, track, x_vehicle_sonar=x_vs, params=params, min_revolutions=min_revolutions)


def _pairs_syntax(text: str) -> str:
    """``--pairs`` is consecutive, multi or I:J,I:J with integers I ≠ J ≥ 0 (ValueError if not)."""
    if text not in ("consecutive", "multi"):
        for part in text.split(","):
            a, b = (int(v) for v in part.split(":"))
            if a == b or min(a, b) < 0:
                raise ValueError(text)
    return text


def _pairs(text: str, n: int) -> list[tuple[int, int]]:
    if text == "consecutive":
        return [(i, i + 1) for i in range(n - 1)]
    if text == "multi":
        from ulscal.msis.matching import multi_gap_pairs

        return multi_gap_pairs(n)
    out = []
    for part in text.split(","):
        try:
            a, b = (int(v) for v in part.split(":"))
        except ValueError:
            raise _bad_input(f"--pairs must be consecutive, multi or I:J,I:J; got {text!r}") from None
        if a == b or not (0 <= a < n and 0 <= b < n):
            raise _bad_input(f"--pairs {part}: revolutions must differ and lie in 0..{n - 1}")
        out.append((a, b))
    return out


def run_match(args) -> int:
    from ulscal.cli.validate import removing_new_folder_on_failure

    out = _prepare_out(args, MATCH_FILES)
    with removing_new_folder_on_failure(out):            # a failed or interrupted run leaves no folder
        return _match(args, out)


def _match(args, out: Path) -> int:
    from ulscal.io.files import atomic_write_text, to_plain
    from ulscal.msis.matching import correct_trajectory, match_pair, mosaic, save_match_png, score_surface
    from ulscal.msis.poses import write_poses_csv

    hist = _histories(args, 2)
    pairs = _pairs(args.pairs, len(hist))
    out.mkdir(parents=True, exist_ok=True)
    matches, rows = [], []
    for i, j in pairs:
        m = match_pair(hist, i, j, method=args.method, both_ways=args.both_ways)
        matches.append(m)
        row = m.to_dict()
        if not args.no_png:
            name = f"score_{i}_{j}.png"
            pyr = hist.field(i) if args.method == "acoustic" else hist._fields.get((args.method, i), hist.field(i))
            save_match_png(out / name, m, score_surface(pyr, hist.scan(j), m.x_ij))
            row["png"] = name
        rows.append(row)
        print(f"S_{j} on I_{i}: x {m.x_ij[0]:+.3f} m, y {m.x_ij[1]:+.3f} m, θ {math.degrees(m.x_ij[2]):+.2f}° "
              f"(σ {math.sqrt(m.cov[0, 0]):.3f} m, {math.sqrt(m.cov[1, 1]):.3f} m, "
              f"{math.degrees(math.sqrt(m.cov[2, 2])):.2f}°){' degenerate' if m.degenerate else ''}", file=sys.stderr)
    x_nodes, poses, graph = correct_trajectory(hist, matches)
    write_poses_csv(out / "trajectory_corrected.csv", poses)
    fmap = mosaic([hist.field_base(k) for k in range(len(hist))], x_world_frames=x_nodes)
    fmap.save(out / "map.npz")
    doc = {"recording": str(args.recording), "revolutions": len(hist), "navigation": hist.track.source,
           "method": args.method, "both_ways": bool(args.both_ways), "pairs": rows,
           "revolution_frames": [{"revolution": k, "time_s": hist.centre_time_s(k),
                                  "x_world_sonar_dead_reckoning": hist.x_world_sonar(k).tolist(),
                                  "x_world_sonar_corrected": x_nodes[k].tolist()} for k in range(len(hist))],
           "trajectory": "trajectory_corrected.csv", "map": "map.npz"}
    text = json.dumps(to_plain(doc, nonfinite="null"), indent=1)
    atomic_write_text(out / "matches.json", text)
    if args.json:
        print(text)
    print(f"wrote {out}: {len(rows)} pairs of {len(hist)} revolutions, trajectory_corrected.csv, map.npz",
          file=sys.stderr)
    return 0


def run_localize(args) -> int:
    from ulscal.cli.validate import removing_new_folder_on_failure

    out = _prepare_out(args, LOCALIZE_FILES)
    with removing_new_folder_on_failure(out):
        return _localize(args, out)


def _localize(args, out: Path) -> int:
    from ulscal.io.files import atomic_write_text, to_plain
    from ulscal.msis.likelihood import LikelihoodField
    from ulscal.msis.matching import MclParams, monte_carlo_localisation, save_localization_png

    fmap = LikelihoodField.load(args.map)
    hist = _histories(args, 1)
    res = monte_carlo_localisation(fmap.pyramid(hist.params.levels_m), hist,
                                   params=MclParams(n_particles=args.particles), seed=args.seed)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["time_s,x_m,y_m,theta_rad,sd_x_m,sd_y_m,sd_theta_rad,converged"]
    for k in range(res.time_s.size):
        x, s = res.x_world_sonar[k], res.spread[k]
        lines.append(",".join([repr(float(res.time_s[k])), *(repr(float(v)) for v in x), *(repr(float(v)) for v in s),
                               str(int(res.converged[k]))]))
    atomic_write_text(out / "localization.csv", "\n".join(lines) + "\n")
    save_localization_png(out / "localization.png", fmap, res)
    doc = {"recording": str(args.recording), "map": str(args.map), "revolutions": len(hist),
           "particles": args.particles, "first_converged_revolution": res.first_converged,
           "estimates": [{"revolution": k, "time_s": float(res.time_s[k]),
                          "x_world_sonar": {"x": float(res.x_world_sonar[k, 0]), "y": float(res.x_world_sonar[k, 1]),
                                            "theta": float(res.x_world_sonar[k, 2])},
                          "spread": res.spread[k].tolist(), "converged": bool(res.converged[k])}
                         for k in range(res.time_s.size)]}
    text = json.dumps(to_plain(doc, nonfinite="null"), indent=1)
    atomic_write_text(out / "localization.json", text)
    if args.json:
        print(text)
    print(f"wrote {out}: {len(hist)} revolutions localised, first converged: {res.first_converged}", file=sys.stderr)
    return 0
