"""GNSS reference drives: NMEA / CSV readers, local frame, lever arm, smoothing, clock offset,
track association and video-vs-GNSS comparison metrics.

The stage (``notebooks/50-align-gnss.ipynb``) validates the video measurement with a test
vehicle carrying a GNSS antenna, as the reference study did with a 20 Hz RTK receiver.

Time bases
----------
GNSS time is the receiver's **own** UTC time of each fix (the ``hhmmss.ss`` field of GGA / RMC
plus the RMC date), as POSIX seconds (float64, s since 1970-01-01 UTC). The time at which a
logger received a sentence is never used. Video time ``t`` is seconds from the clip's first frame.
The alignment maps one to the other::

    t_gnss_rel = t_utc - t_ref_utc           # t_ref_utc = params gnss.video_start_utc
                                              #             (or the first fix when null)
    t_gnss_rel = t_video + clock_offset_s     # the estimated clock offset

so ``clock_offset_s`` is how much the GNSS clock is *ahead* of the video's nominal start time.

Frames
------
Positions are converted to the crossing's local world frame with :class:`lib.geodesy.LocalFrame`
(the ``world_frame`` stored in ``calibration.json``): WGS84 -> local ENU about the origin, or
projected CRS (e.g. EPSG:5514) shifted by the origin.

Lever arm
---------
The antenna is not the reference point of the video measurement (the footprint centre of the
box). ``lever_arm = (along_m, across_m)`` is the antenna position relative to the reference
point, ``along`` forward along the heading, ``across`` to the LEFT of the heading (metres)::

    antenna = reference + along * (cos h, sin h) + across * (-sin h, cos h)

Smoothing
---------
GNSS positions are smoothed per gap-free segment with the project's smoothers
(:mod:`lib.smoothing`: ``savgol``, ``spline``, ``butterworth``, ``rts``; same parameters as the
trajectory stage) through :func:`fit_smoother` ``(t, x, y, method, **params) -> f(t, deriv)``,
which also evaluates between fixes (cubic Hermite on position/velocity). Speed is the norm of
the velocity and the acceleration is the tangential one ``a = (v . a_vec) / |v|`` (signed along
travel, negative while braking).

Modules
-------
``fixes``         the fixes table (:data:`FIX_COLUMNS`), :class:`ReadReport`, local coordinates
``nmea``          NMEA 0183 reader :func:`read_nmea`, the one writer :func:`write_nmea`
``csv_export``    receiver CSV exports (:func:`read_csv`)
``logs``          a crossing's GNSS logs (:func:`gnss_files`) and :func:`read_gnss` by suffix
``utc``           UTC / ISO / GPS time conversions
``track``         lever arm, heading, smoothing, the smoothed :class:`GnssTrack`
``offsets``       a video track against the GNSS path over a range of clock offsets
``clock``         clock alignment (:func:`estimate_clock_offset`)
``association``   which video track is the GNSS vehicle (:func:`associate`)
``comparison``    video vs GNSS metrics (:func:`compare`, :func:`drive_table`)
``stage``         the stage: :func:`align_drive`, :func:`run_alignment`, :func:`write_alignment`
``comma2k19``     the real-data check on a comma2k19 segment
``errors``        :class:`GnssError`, :class:`AssociationError`
``plots``         one drive's figure and heading (notebook 50; import ``lib.gnss.plots``)

Every public name of these modules is importable from ``lib.gnss``.
"""
from __future__ import annotations

from .association import associate
from .clock import estimate_clock_offset
from .comma2k19 import comma2k19_check
from .comparison import compare, drive_table
from .csv_export import read_csv
from .errors import AssociationError, GnssError
from .fixes import FIX_COLUMNS, ReadReport, to_local
from .logs import gnss_files, log_files, read_gnss
from .nmea import (
    KNOT_MS, NmeaStyle, course_from_heading, nmea_checksum, nmea_sentences, read_nmea,
    write_nmea)
from .stage import (
    align_drive, align_stage, jsonable, run_alignment, write_alignment, write_stage)
from .track import (
    GnssTrack, SmoothFn, antenna_to_reference, fit_smoother,
    heading_from_velocity, lever_offset, reference_to_antenna, segments, smoothing_from_params)
from .utc import GPS_EPOCH_POSIX, GPS_UTC_LEAP, gps_to_posix, parse_utc, utc_iso

__all__ = ["FIX_COLUMNS", "GPS_EPOCH_POSIX", "GPS_UTC_LEAP", "KNOT_MS",
           "AssociationError", "GnssError", "GnssTrack", "NmeaStyle", "ReadReport", "SmoothFn",
           "align_drive", "align_stage", "antenna_to_reference", "associate", "comma2k19_check", "compare",
           "course_from_heading", "drive_table", "estimate_clock_offset", "fit_smoother",
           "gnss_files", "log_files", "gps_to_posix", "heading_from_velocity", "jsonable", "lever_offset",
           "nmea_checksum", "nmea_sentences", "parse_utc", "read_csv", "read_gnss", "read_nmea",
           "reference_to_antenna", "run_alignment", "segments", "smoothing_from_params",
           "to_local", "utc_iso", "write_alignment", "write_nmea", "write_stage"]
