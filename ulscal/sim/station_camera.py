"""The station's camera on the virtual scanner, with a simulated operator who moves the board.

`VirtualStationCamera` is a `ulscal.calib.acquire.FrameSource` (``grab() -> image``): each grab
the operator (`SimulatedOperator`) puts the board at a new pose and the camera renders it
(`ulscal.sim.targets_render.render_target_view`, in air, the device profile as the true
camera). It stands in for the scanner's camera over the wire protocol (``ScannerClient``'s
frame grab) in ``ulscal station acquire --port sim``: the firmware emulator's image source is
its scan scene, which has no hand-held board, so the board views are rendered in-process here.

The operator is a seeded policy. **Random** (no guidance): the board's centre at a pixel drawn
uniformly over the image, its distance uniform over ``distance_m`` (by default the range where
the printed board spans 30–85 % of the image height: 0.31–0.87 m for the 9 × 6 × 30 mm board on
the uls100), its normal leaning in a uniform direction by ``sqrt(U) · max_tilt_deg`` (45°), an
in-plane roll within ±20°. **Guided**: it hears a `ulscal.calib.acquire.Guidance` before each
grab and places the board roughly as told — the centre within ±6 % of the image of the target
pixel, the distance within ±10 % of the one asked for (clipped to ``distance_m``), the lean
direction within ±15° and the tilt within ±5° of those asked for, the roll as above. Either way
the operator watches the live image: a pose whose printed board would leave the image is pulled
towards the image centre (`ulscal.calib.acquire.board_pose_at`, 10 % at a time) until it fits.
With probability ``retake_prob`` (0.08) the operator does not move the board between two grabs (a
jitter of < 1 mm): the acquisition must refuse those as near-duplicates.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ulscal.calib.acquire import Guidance

__all__ = ["SimulatedOperator", "VirtualStationCamera"]


class SimulatedOperator:
    """A seeded operator who holds the board in front of the camera (module docstring).

    Parameters
    ----------
    device : DeviceProfile
        The true device (its camera decides what fits in the image).
    target : ChessboardTarget or CharucoTarget
    seed : int
    guided : bool
        Follow the guidance heard (`hear`); False: random poses whatever is said.
    distance_m : (float, float), optional
        Range of the board-centre distance, m (default: module docstring).
    max_tilt_deg : float
        Largest lean of the board against the image plane, degrees.
    retake_prob : float
        Probability of not moving the board between two grabs.
    """

    def __init__(self, device: Any, target: Any, *, seed: int = 0, guided: bool = True,
                 distance_m: tuple[float, float] | None = None, max_tilt_deg: float = 45.0,
                 retake_prob: float = 0.08) -> None:
        cam = device.camera
        self.device, self.target, self.guided = device, target, bool(guided)
        self.rng = np.random.default_rng([int(seed), 0x0A])
        x0, y0, x1, y1 = target.extent_m()
        self._size_m = max(x1 - x0, y1 - y0)
        H = cam.height_px
        f = min(cam.fx_px, cam.fy_px)
        if distance_m is None:
            distance_m = (f * self._size_m / (0.85 * H), f * self._size_m / (0.30 * H))
        self.distance_m = (float(distance_m[0]), float(distance_m[1]))
        if not 0 < self.distance_m[0] <= self.distance_m[1]:
            raise ValueError(f"distance_m must be (min, max) with 0 < min <= max; got {distance_m}")
        self.max_tilt_deg, self.retake_prob = float(max_tilt_deg), float(retake_prob)
        self._heard: Guidance | None = None
        self.last_pose: np.ndarray | None = None
        self.poses: list[np.ndarray] = []

    def hear(self, guidance: Guidance) -> None:
        """What the acquisition says should come next (ignored by a random operator)."""
        self._heard = guidance

    def _draw(self) -> tuple[float, float, float, tuple[float, float], float, float]:
        """(u, v, distance, lean direction, lean, roll) of the next pose."""
        cam = self.device.camera
        W, H = cam.width_px, cam.height_px
        rng = self.rng
        g = self._heard if self.guided else None
        roll = math.radians(rng.uniform(-20.0, 20.0))
        if g is None:
            u, v = rng.uniform(0.0, W), rng.uniform(0.0, H)
            d = rng.uniform(*self.distance_m)
            phi = rng.uniform(0.0, 2 * math.pi)
            tilt = math.sqrt(rng.uniform()) * self.max_tilt_deg
            return u, v, d, (math.cos(phi), math.sin(phi)), tilt, roll
        u = float(np.clip(g.target_px[0] + rng.uniform(-0.06, 0.06) * W, 0.0, W))
        v = float(np.clip(g.target_px[1] + rng.uniform(-0.06, 0.06) * H, 0.0, H))
        d = (float(np.clip(g.distance_m * rng.uniform(0.9, 1.1), *self.distance_m)) if g.distance_m is not None
             else rng.uniform(*self.distance_m))
        phi = math.atan2(g.lean_dir[1], g.lean_dir[0]) + math.radians(rng.uniform(-15.0, 15.0))
        tilt = float(np.clip(g.tilt_deg + rng.uniform(-5.0, 5.0), 0.0, self.max_tilt_deg))
        return u, v, d, (math.cos(phi), math.sin(phi)), tilt, roll

    def next_pose(self) -> np.ndarray:
        """Move the board (or, now and then, not) and return ``T_cam_board`` (4, 4), m."""
        from ulscal.calib.acquire import board_pose_at
        from ulscal.geometry.transforms import R_from_rotvec

        if self.last_pose is not None and self.rng.uniform() < self.retake_prob:
            T = self.last_pose.copy()                         # a retake without moving the board
            T[:3, :3] = R_from_rotvec(self.rng.normal(0.0, 1e-3, 3)) @ T[:3, :3]
            T[:3, 3] += self.rng.normal(0.0, 3e-4, 3)
        else:
            for _ in range(200):
                T = board_pose_at(self.device.camera, self.target, *self._draw())
                if T is not None:
                    break
            else:
                raise RuntimeError("the simulated operator found no pose that keeps the board in the image")
        self.last_pose = T
        self.poses.append(T)
        return T


class VirtualStationCamera:
    """The virtual scanner's camera looking at the operator's board: a `FrameSource`.

    Parameters
    ----------
    device : DeviceProfile
    target : ChessboardTarget or CharucoTarget
    operator : SimulatedOperator
    seed : int
        Image noise: grab ``k`` is rendered with the generator ``[seed, 3, k]``.
    """

    def __init__(self, device: Any, target: Any, operator: SimulatedOperator, *, seed: int = 0) -> None:
        self.device, self.target, self.operator, self.seed = device, target, operator, int(seed)
        self.n_grabs = 0

    def grab(self) -> np.ndarray:
        from ulscal.sim.targets_render import render_target_view

        T = self.operator.next_pose()
        im = render_target_view(self.device, self.target, T, rng=np.random.default_rng([self.seed, 3, self.n_grabs]))
        self.n_grabs += 1
        return im.image
