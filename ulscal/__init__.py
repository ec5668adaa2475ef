"""ulscal: underwater line-laser scanner calibration, capture, reconstruction and metrology.

Frames, units and naming conventions are in ``docs/conventions.md``.
"""

__version__ = "0.1.0"
