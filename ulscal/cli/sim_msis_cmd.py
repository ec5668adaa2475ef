"""`ulscal sim msis`: a simulated MSIS (imaging sonar) recording with its exact ground truth.

Writes into --out: ``beams.bag`` (ROS1, the preset's driver layout: ``miniking_ros`` for the MiniKing,
``micron_scanline`` for the Micron and the Ictineu head; bins ranged at the nominal 1500 m/s as a
driver publishes them), ``beams.npz`` (the beams with the true sound speed and sampling interval),
``truth.json`` (scene truth: walls, corners, arcs, targets; settings; per-beam summary),
``truth.npz`` (per-beam truth: true sonar pose, first-return range, incidence, what was hit),
``poses_true.csv`` and ``poses_dr.csv`` (true and dead-reckoned vehicle poses), ``beams.seanet`` (the
Tritech SeaNet byte stream the head would send: read it with the true sound speed). The model is
described in docs/msis_simulator.md; the work is done by `ulscal.sim.msis`.
"""

from __future__ import annotations

import sys

SCENE_HELP = "pool (seed 000's 15×15×5 m pool), harbour (a marina), basin (a round 7 m basin) or a scene JSON file"


def add_sim_msis_parser(ss) -> None:
    """Add ``msis`` to the subparsers ``ss`` of ``ulscal sim``."""
    from ulscal.cli.validate import FINITE, NONNEG, SEED, Number, PathArg

    m = ss.add_parser(
        "msis", help="an MSIS (imaging sonar) recording with exact ground truth: ROS bag, beams, truth, poses",
        description=__doc__.split("\n\n", 1)[1].replace("`", ""))
    m.add_argument("--scene", default="pool", type=PathArg("name-or-file", "scene file"),
                   help=SCENE_HELP + " (default: %(default)s)")
    m.add_argument("--preset", default="micron", choices=["micron", "ictineu", "miniking"],
                   help="sonar head: micron (Micron DST, 13.5 m, 600 bins, 0.9°, inverted), ictineu (50 m, "
                        "500 bins, 1.8°), miniking (30 m, 200 bins, 0.9°) (default: %(default)s)")
    m.add_argument("--revolutions", type=Number(float, 0.0, 1000.0, lo_open=True), default=2.0,
                   help="360° turns of the head to record (may be fractional; at most 1000) (default: %(default)s)")
    m.add_argument("--trajectory", default="static", choices=["static", "line", "lawnmower", "circle"],
                   help="vehicle path from the scene's start pose: at rest, straight ahead, a lawnmower "
                        "pattern, or a constant turn (default: %(default)s)")
    m.add_argument("--speed-m-s", type=Number(float, 0.0, 20.0), default=None,
                   help="vehicle speed, 0..20 m/s (default: the scene's)")
    m.add_argument("--sonar-depth-m", type=Number(float, 0.0, 11000.0), default=None,
                   help="sonar depth, m (default: the scene's)")
    m.add_argument("--temperature-c", type=FINITE, default=None,
                   help="water temperature, °C (default: the scene's; sets the true sound speed)")
    m.add_argument("--salinity-psu", type=NONNEG, default=None, help="salinity, PSU (default: the scene's)")
    m.add_argument("--seed", type=SEED, default=0, help="random seed: same seed, same recording (default: %(default)s)")
    m.add_argument("--noise-free", action="store_true",
                   help="a pencil beam and only its geometric echoes (no speckle, noise, ringing, aeration, "
                        "multiples, surface or seabed; dead reckoning without noise): every first return is "
                        "exactly in the bin of its true range")
    m.add_argument("--out", required=True, type=PathArg("out-dir"),
                   help="output folder (created; refused if not empty, unless --force)")
    m.add_argument("--force", action="store_true", help="write into a non-empty --out (replaces the simulator's files)")
    m.set_defaults(func=run_sim_msis)


def run_sim_msis(args) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from ulscal.cli.validate import BadArgumentError, removing_new_folder_on_failure
    from ulscal.optics.water import Water
    from ulscal.sim.msis import load_msis_scene, msis_preset, simulate_msis, write_msis_dataset

    out = Path(args.out)                 # refused before the simulation, not after it
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise BadArgumentError(f"--out {out} is not empty: choose an empty or new folder, or pass --force to replace "
                               "the simulator's files in it (nothing was written)")
    scene = load_msis_scene(args.scene)
    preset = msis_preset(args.preset)
    zs = scene.sonar_depth_m if args.sonar_depth_m is None else args.sonar_depth_m
    water = None
    if args.temperature_c is not None or args.salinity_psu is not None or args.sonar_depth_m is not None:
        water = Water(scene.temperature_c if args.temperature_c is None else args.temperature_c,
                      scene.salinity_psu if args.salinity_psu is None else args.salinity_psu,
                      zs, acoustic_only=True)
    n = max(1, round(args.revolutions * preset.beams_per_turn))
    with tqdm(total=n, unit="beam", desc="simulating", file=sys.stderr, disable=None) as bar:
        res = simulate_msis(scene, preset, revolutions=args.revolutions, trajectory=args.trajectory,
                            speed_m_s=args.speed_m_s, seed=args.seed, noise_free=args.noise_free, water=water,
                            sonar_depth_m=args.sonar_depth_m, progress=bar.update)
    with removing_new_folder_on_failure(out):
        paths = write_msis_dataset(res, out, force=args.force)
    b = res.beams
    n_ret = int((res.hit_kind > 0).sum())
    print(f"wrote {len(b)} beams ({len(b) / preset.beams_per_turn:g} turns of the {preset.model}, "
          f"{b.max_bins} bins of {b.bin_length_m[0]:.5f} m at c = {res.sound_speed_m_s:.2f} m/s) of scene "
          f"{scene.name} ({res.trajectory.kind}, seed {args.seed}{', noise-free' if args.noise_free else ''}); "
          f"{n_ret} beams with a true first return in range, {scene.n_segments} wall segments, "
          f"{len(scene.corners)} corners: {paths['truth.json'].parent}")
    return 0
