"""Camera calibration to the road plane: control points, homography fitting and selection,
residuals, leave-one-out check, Monte-Carlo uncertainty and JSON IO.

A static camera looking at a planar road maps the road plane to the image by a homography
``H`` (3x3). This package fits ``H`` (image pixels -> world metres) from control points
(``point_id,u,v`` plus world coordinates), by several methods, as in the reference study:

``lsq``          ``cv2.findHomography(src, dst, 0)`` (least squares on all points)
``dlt``          normalised DLT (Hartley normalisation + SVD), own implementation
``lmeds``        ``cv2.findHomography(..., cv2.LMEDS)``
``ransac``       ``cv2.findHomography(..., cv2.RANSAC, threshold)`` (threshold in METRES)
``dlt_refined``  DLT refined by ``scipy.optimize.least_squares`` minimising the geometric
                 error in metres on the road plane (optionally symmetric)
``ml``           maximum likelihood under the stated noise model: DLT refined by
                 ``scipy.optimize.least_squares`` minimising the Mahalanobis distance between
                 each clicked pixel and its surveyed point mapped into the image, with
                 covariance ``click_sigma_px^2 I + J survey_sigma_m^2 J^T`` (Hartley &
                 Zisserman 2004, sec. 4.2.6; ``J`` = d(pixel)/d(world) at the point)

Per-point residuals are reported in metres (world error of the projected image point), in
pixels (image error of the back-projected world point) and normalised by the noise model
(``err_norm``: the Mahalanobis distance above, in standard deviations) for each method. The
method with the lowest ``select_by`` figure is kept (ties within 0.1 % go to the simpler
method, in the order above): ``rms_norm`` (default) or the reference study's ``rms_m``.

Why not ``rms_m``: the click error is in pixels, and a pixel on a far point is decimetres on
the road, so the world error of the control points is dominated by the far points and is
smallest for the fits that minimise it (``lsq``, ``dlt_refined``), which bend ``H`` towards
the far points' click noise. On the 14 shipped scenes (50 noise draws each, true error along
the vehicles' paths) ``ml`` is the most accurate method in every scene, 4-42 % below ``lsq``
(``benchmarks/calibration_methods.py``).

With a lens model (``camera_matrix`` + ``dist_coeffs`` in params) the image points are
undistorted (``cv2.undistortPointsIter`` with ``P=K``, i.e. ideal pixel coordinates) before
fitting, and every projection applies the same model: ``H`` maps *undistorted* pixels.

Quality: leave-one-out check-point error per point (refit without the point, by the chosen
method); Monte-Carlo covariance of projected positions from the click error (px) and the
survey error (m) (parametric bootstrap: the control points are perturbed and ``H`` refitted
``n_monte_carlo`` times; the samples are kept and reused by :meth:`Calibration.covariance`);
a :class:`CalibrationWarning` when a point to project lies outside the convex hull of the
control points (extrapolation) or beyond the horizon.

Entry points: :func:`load_points`, :func:`fit`, :func:`calibrate`, :class:`Calibration`
(``save``/``load``, ``image_to_world``, ``world_to_image``, ``covariance``, ``inside_hull``),
and for picking points :func:`save_points`, :func:`write_points_template`,
:func:`export_pick_sheet`; all are importable from this package.

Modules
-------
``params``        the ``calibration`` params section (schema defaults), methods, lens block
``errors``        :class:`CalibrationError`, :class:`CalibrationWarning`
``points``        reading and validating ``points.csv``, collinearity and duplicate checks
``frames``        world frames of the control points (local x/y, WGS84, projected CRS)
``homography``    homography primitives and the fitting methods (:func:`fit_homography`)
``plausibility``  whether a homography can come from a pinhole camera above the road
``lens``          raw <-> undistorted pixels
``uncertainty``   Monte-Carlo homography samples, covariance of projected positions
``lines``         calibration without a survey: a pinhole camera (focal length, tilt, roll,
                  pan, height) fitted to line segments along / across the road and known
                  lengths (:func:`fit_lines`, ``segments.csv`` via :func:`read_segments`);
                  the stage's ``calibration.source: lines``
``result``        the fitted :class:`Calibration` (projection, hull, covariance, JSON IO)
``fitting``       residuals, leave-one-out, method selection, :func:`fit`
``stage``         the stage entry :func:`calibrate` (``points.csv`` or ``segments.csv`` ->
                  ``calibration.json``)
``picking``       picking control points by hand and the clicking UIs :class:`PointPicker` and
                  :class:`SegmentPicker` (road markings for ``source: lines``)
                  (notebook 01)
``drawing``       world grid and bird's-eye view (notebook 10)
``plots``         the stage's figures: points, grid, bird's-eye, uncertainty map (notebook 10;
                  import ``lib.calibration.plots``)
"""
from __future__ import annotations

from .drawing import birdseye, world_grid_lines
from .errors import CalibrationError, CalibrationWarning
from .fitting import TIE_REL, _convex_hull, fit  # noqa: F401 - _convex_hull: benchmarks
from .frames import WORLD_GROUPS
from .homography import (
    apply_h, dlt, fit_homography, hartley, jacobian, normalised_residuals, orient, refine,
    refine_ml)
from .lens import distort_px, undistort_px
from .lines import LineCalibration, fit_lines, read_segments, validate_segments
from .params import METHODS, SELECT_BY, section
from .picking import (
    POINT_COLUMNS, SEGMENT_KINDS, PointPicker, SegmentPicker, export_pick_sheet,
    picked_points_path, picked_segments_path, points_frame, save_points, save_segments,
    write_points_template)
from .plausibility import check_pinhole, pinhole_check
from .points import check_geometry, load_points, read_points_table, validate_points
from .result import Calibration
from .vanishing import VanishingPointCalibration
from .stage import (
    STAGE, calibrate, fit_segments, points_path, preview_video, read_frame, run_stage,
    segments_path, video_size)
from .uncertainty import monte_carlo

__all__ = ["METHODS", "POINT_COLUMNS", "SELECT_BY", "STAGE", "TIE_REL", "WORLD_GROUPS",
           "Calibration", "CalibrationError", "LineCalibration", "fit_lines", "read_segments",
           "validate_segments", "PointPicker", "SegmentPicker", "SEGMENT_KINDS",
           "picked_segments_path", "save_segments", "CalibrationWarning", "apply_h", "birdseye",
           "calibrate", "check_geometry", "check_pinhole", "distort_px", "dlt",
           "export_pick_sheet", "fit", "fit_homography", "hartley", "jacobian", "load_points",
           "monte_carlo", "normalised_residuals", "orient", "picked_points_path", "pinhole_check",
           "points_frame", "points_path", "preview_video", "read_frame", "read_points_table",
           "refine", "refine_ml", "run_stage", "save_points", "section", "undistort_px", "validate_points",
           "video_size", "fit_segments", "segments_path", "world_grid_lines", "write_points_template"]
