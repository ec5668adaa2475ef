"""Throughput of the virtual scanner; prints one JSON document.

- stripe frames/s: full frames (default noise, ground truth included) of a flat wall at 1 m,
  for both reference devices, and without ground truth (what `ulscal sim scan` pays per frame
  when ground truth is off);
- rig images/s: the factory calibration rig, laser off, in air (if the rig models exist);
- seconds per rig stop: one station stop (`render_rig_pair`: the laser-off image, its noise-free
  probe and the laser-on image);
- emulator profiles/s: `RenderedSource.profile` (render + onboard detector) on the demo's test jig,
  uls100, one profile every 4° over the sector, without ground truth — what bounds the demo's scan.

Best of several repeats on one core. Usage: python benchmarks/sim.py [--repeats R]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (sets one thread per library before numpy loads)

import argparse
import json

import numpy as np

from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    out = {"benchmark": "sim"}
    for name in ("uls100", "wide"):
        dev = load_device(name)
        vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=10.0))
        rng = np.random.default_rng(0)
        t_gt = best_time(lambda: vs.render(0, 1, rng=rng), args.repeats, warmup=True)
        t_nogt = best_time(lambda: vs.render(0, 1, rng=rng, ground_truth=False), args.repeats, warmup=True)
        out[f"stripe_{name}"] = {
            "image_px": [dev.camera.width_px, dev.camera.height_px],
            "frames_per_s_with_ground_truth": 1.0 / t_gt, "seconds_per_frame_with_ground_truth": t_gt,
            "frames_per_s_without_ground_truth": 1.0 / t_nogt,
        }
        try:
            from ulscal.jigs.models import load_jig
            from ulscal.sim.targets_render import render_rig_image

            rig = load_jig(f"calibration_rig_{name}")
            t_rig = best_time(lambda: render_rig_image(dev, rig, rng=np.random.default_rng(0)), args.repeats, warmup=True)
            out[f"rig_{name}"] = {"images_per_s": 1.0 / t_rig, "seconds_per_image": t_rig}
            from ulscal.sim.rig import render_rig_pair

            t_stop = best_time(lambda: render_rig_pair(dev, rig, seed=0, slide_m=0.01), args.repeats, warmup=False)
            out[f"rig_stop_{name}"] = {"seconds_per_stop": t_stop}
        except (ImportError, FileNotFoundError, KeyError, ValueError) as e:
            out[f"rig_{name}"] = {"skipped": str(e)}
    from ulscal.optics.water import Water
    from ulscal.sim.emulator import RenderedSource
    from ulscal.sim.scene import scene_from_spec

    dev = load_device("uls100")
    src = RenderedSource(dev, scene_from_spec("test_jig")[0], water=Water(10.0, 35.0))
    steps = np.arange(-700, 700, 37)
    kw = dict(exposure_us=src.default_exposure_us(), threshold_dn=10, gain_db=0.0, laser_power_pct=100, laser_on=True)
    t_prof = best_time(lambda: [src.profile(int(s), 1, **kw) for s in steps], args.repeats, warmup=True) / len(steps)
    out["emulator_uls100_test_jig"] = {"profiles_per_s": 1.0 / t_prof, "seconds_per_profile": t_prof,
                                       "profiles": int(len(steps))}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
