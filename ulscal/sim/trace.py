"""The simulator's own ray tracer through flat ports, face by face with vector Snell's law.

The reconstruction back-projects with `FlatPort.back_project` (a closed form built on Snell's
invariant). The simulator must not share that code path, so it traces rays here with the
generic vector refraction `ulscal.optics.snell.refract` at each face in turn: an independent
implementation of the same physics, checked against the other by the round-trip tests.
"""

from __future__ import annotations

import numpy as np

from ulscal.optics.flatport import FlatPort
from ulscal.optics.snell import refract

__all__ = ["trace_out_through_port", "fresnel_transmittance"]


def trace_out_through_port(port: FlatPort, o, d):
    """Trace rays from inside a port (device frame) out into the water.

    Parameters
    ----------
    port : FlatPort
        Faces, layers and indices, in the frame of the device.
    o : ndarray, shape (N, 3)
        Ray origins inside the housing (m), before the inner face.
    d : ndarray, shape (N, 3)
        Unit directions in the inside gas.

    Returns
    -------
    o_water : ndarray, shape (N, 3)
        Points where the rays leave the outer face (m).
    d_water : ndarray, shape (N, 3)
        Unit directions in the water.
    transmittance : ndarray, shape (N,)
        Fraction of the power that crosses all faces (Fresnel, unpolarised).
    valid : ndarray of bool, shape (N,)
        False where a ray misses the port (runs away from it) or is totally reflected.
    """
    n = port.normal_cam
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    idx = port.indices
    planes = np.cumsum([port.distance_m, *(l.thickness_m for l in port.layers)])
    valid = (d @ n) > 1e-12
    T = np.ones(o.shape[0])
    for k, D in enumerate(planes):
        dn = d @ n
        t = (D - o @ n) / np.where(valid, dn, 1.0)
        valid &= t >= 0
        o = o + t[:, None] * d
        d_new, ok = refract(d, n, idx[k], idx[k + 1])
        T *= fresnel_transmittance(np.clip(np.abs(d @ n), 0, 1), idx[k], idx[k + 1])
        valid &= ok
        d = d_new
    return o, d, np.where(valid, T, 0.0), valid


def fresnel_transmittance(cos_i, n1, n2) -> np.ndarray:
    """Unpolarised Fresnel power transmittance at an interface for incidence cosines ``cos_i``."""
    cos_i = np.asarray(cos_i, dtype=np.float64)
    sin_t2 = (n1 / n2) ** 2 * (1.0 - cos_i**2)
    ok = sin_t2 < 1.0
    cos_t = np.sqrt(np.where(ok, 1.0 - sin_t2, 0.0))
    rs = ((n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)) ** 2
    rp = ((n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)) ** 2
    return np.where(ok, 1.0 - 0.5 * (rs + rp), 0.0)
