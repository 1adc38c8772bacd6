"""Errors and warnings of the camera calibration."""


class CalibrationError(ValueError):
    """Bad control points or calibration params; the message names the file and the problem."""


class CalibrationWarning(UserWarning):
    """A projection outside the control points' convex hull (extrapolation) or beyond the
    horizon, or a questionable but usable input."""
