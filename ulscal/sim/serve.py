"""The virtual scanner served over the wire protocol: `build_emulator` from text settings.

One call composes a device profile, a scene (`ulscal.sim.scene.scene_from_spec`) or the fast
synthetic source, the faults and a link (pty or TCP) into an
`ulscal.sim.emulator.EmulatedScanner`. ``ulscal sim-device``, ``ulscal scan --port sim``, the
demo and the notebooks all build their emulator with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from _typeshed import StrPath

    from ulscal.sim.emulator import EmulatedScanner, ProfileSource

__all__ = ["build_emulator"]


def build_emulator(*, device: str, scene: str, source: str, seed: int, temperature_c: float, salinity_psu: float,
                   water_type: str, baud: int, pace: bool = True, address: int = 1, serial_number: str | None = None,
                   held: int = 2048, motion_steps_per_s: float | None = None, frame_rate_hz: float | None = None,
                   faults: Sequence[str] = (), truth_dir: StrPath | None = None, tcp_port: int | None = None,
                   host: str = "127.0.0.1", render_workers: int = 1) -> EmulatedScanner:
    """An `ulscal.sim.emulator.EmulatedScanner` on a pty (``tcp_port`` None) or a TCP port (not started).

    Parameters
    ----------
    device : str
        Device profile name or JSON path (the true device).
    scene : str
        Scene spec (`ulscal.sim.scene.SCENE_SPEC_GRAMMAR`); unused with ``source="synthetic"``.
    source : {"rendered", "synthetic"}
        Rendered frames with onboard stripe detection, or fast synthetic stripes at the line rate.
    seed : int
        Noise seed: a profile is a function of (seed, step, direction, settings).
    temperature_c, salinity_psu : float
        The water (°C, PSU).
    water_type : str
        Optical water type (`ulscal.sim.water_types`).
    baud : int
        Line rate the device paces its bytes at, bit/s.
    pace : bool
        Pace the bytes at ``baud`` (False: as fast as the link takes them).
    address : int
        Device address 1..247.
    serial_number : str, optional
        Overrides the device profile's.
    held : int
        Hold buffer, profiles.
    motion_steps_per_s, frame_rate_hz : float, optional
        Head speed (default: the profile's) and camera frame-rate limit (default: none).
    faults : sequence of str
        Fault specs (`ulscal.sim.faults.FAULT_GRAMMAR`).
    truth_dir : path, optional
        Rendered source: write each profile's exact truth there (`ulscal.sim.emulator.load_truth`).
    tcp_port : int, optional
        Serve on this TCP port (0: any free) instead of a pty.
    host : str
        TCP address to listen on.
    render_workers : int
        Rendered source: processes that render a scan line ahead (`ulscal.sim.parallel`; 1: the
        emulator's own thread). The profiles are the same.

    Raises
    ------
    SceneSpecError, JigModelError, DeviceProfileError, FaultSpecError
        A bad scene, device or fault spec (nothing is started).
    """
    from ulscal.optics.water import Water
    from ulscal.scanner.device import load_device
    from ulscal.sim.emulator import (CachedSource, EmulatedScanner, EmulatorConfig, PtyLink, RenderedSource,
                                     SyntheticSource, TcpLink, parse_fault_specs)

    dev = load_device(device)
    fc = parse_fault_specs(faults)
    src: ProfileSource
    if source == "synthetic":
        src = SyntheticSource.for_device(dev, seed=seed)
    else:
        from ulscal.sim.scene import scene_from_spec

        sc, _ = scene_from_spec(scene)
        src = CachedSource(RenderedSource(dev, sc, water=Water(temperature_c, salinity_psu), water_type=water_type,
                                          seed=seed, truth_dir=truth_dir, workers=render_workers, scene_spec=scene),
                           max_profiles=512)
    cfg = EmulatorConfig(address=address, serial_number=serial_number, baud=baud, pace=pace, max_held_profiles=held,
                         motion_steps_per_s=motion_steps_per_s, frame_rate_hz=frame_rate_hz)
    link = TcpLink(host, tcp_port) if tcp_port is not None else PtyLink()
    return EmulatedScanner(src, link=link, config=cfg, faults=fc)
