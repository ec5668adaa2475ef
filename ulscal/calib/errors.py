"""Typed errors of the calibration stage (`ulscal.calib`).

Every message names the offending file, view or value, says why, and says what to do.

``CalibrationError``        the calibration itself cannot be done or trusted (too few views,
                            collinear corners, mismatched inputs, every view an outlier …);
``DetectionError``          one image gave no usable target corners (names the file; ``reason``
                            is a short machine-readable code, see `REASONS`);
``CalibrationFileError``    a calibration file is missing, not JSON, violates the schema or its
                            checksum does not match (the file was edited or corrupted);
``SerialNumberMismatch``    a valid calibration file that belongs to another device.
"""

from __future__ import annotations

from ulscal.errors import UlscalError

__all__ = [
    "CalibrationError",
    "DetectionError",
    "CalibrationFileError",
    "SerialNumberMismatch",
    "REASONS",
]

#: Reason codes of `DetectionError` and what each one means.
REASONS = {
    "unreadable": "the file cannot be read (missing, a directory, no permission)",
    "not_an_image": "the file is not a decodable image (wrong content for its name, or truncated)",
    "blank": "the image has no contrast (lens cap on, no light, or an empty frame)",
    "pattern_not_found": "no chessboard / ChArUco board of the requested size was found",
    "wrong_pattern_size": "a board of another size than the requested one was found",
    "shifted_grid": ("a grid of the requested size was found shifted by one square onto the board's margin "
                     "(typical when the squares are only a few pixels wide): the board is probably the right size"),
    "partial_grid": ("only part of the board's grid was found, and its squares continue beyond it: the detector "
                     "failed on the whole board (low resolution, blur, glare), not a board of another size"),
    "too_few_corners": "too few target corners were detected to use the view",
    "collinear_corners": "the detected corners lie on one line (no constraint on the view)",
}


class CalibrationError(UlscalError, ValueError):
    """A calibration cannot be computed or trusted from the given input."""


class DetectionError(CalibrationError):
    """No usable target corners in one image.

    Attributes
    ----------
    file : str
        The image's file name (or the name given for an in-memory image).
    reason : str
        One of the codes in `REASONS`.
    detail : str
        The human-readable explanation and what to do.
    """

    def __init__(self, file: str, reason: str, detail: str):
        if reason not in REASONS:
            raise ValueError(f"unknown DetectionError reason {reason!r}; known: {', '.join(REASONS)}")
        self.file = str(file)
        self.reason = reason
        self.detail = detail
        super().__init__(f"{self.file}: {reason.replace('_', ' ')}: {detail}")

    def __reduce__(self):  # picklable with its three arguments
        return (type(self), (self.file, self.reason, self.detail))


class CalibrationFileError(UlscalError, ValueError):
    """A calibration file cannot be read, violates the schema or fails its checksum."""


class SerialNumberMismatch(CalibrationFileError):
    """A calibration file belongs to a device with another serial number."""
