"""Road-plane metres from two vanishing points, the principal point and a scale.

The calibration of BrnoCompSpeed (Sochor et al., IEEE T-ITS 2018; Dubska et al., BMVC 2014):
``vp1`` is the vanishing point of the road direction, ``vp2`` that of the perpendicular
direction on the road, ``pp`` the principal point (px), and ``scale`` the metres per unit of
the reconstructed road plane. With square pixels and no skew, orthogonality of the two
directions fixes the focal length (px)::

    f = sqrt(-(vp1 - pp) . (vp2 - pp))                                             (1)

In the data set's frame (pixel axes, camera centre ``C = (pp, 0)``, image plane ``z = f``) the
directions are ``d1 = (vp1 - pp, f)``, ``d2 = (vp2 - pp, f)``; the road-plane normal is ``n =
d1 x d2 / |d1 x d2|`` with ``n_z > 0`` (the third vanishing point's direction) and the plane is
``n . X + 10 = 0`` (its distance is arbitrary: ``scale`` is defined for exactly this plane). The
ray of pixel ``p`` is ``X(t) = C + t (p - pp, f)``, so it meets the plane at::

    t = -(n . C + 10) / (n . (p - pp, f))                                          (2)

and the road-plane coordinates of ``p`` (m) are ``scale * (X . e1, X . e2)`` with ``e1 = d1 /
|d1|`` (along the road) and ``e2 = n x e1`` (across), as in the data set's evaluation code
(``getWorldCoordinagesOnRoadPlane``). The map image -> plane is a homography;
:attr:`VanishingPointCalibration.H_image_to_world` is fitted exactly through four pixels.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .errors import CalibrationError
from .homography import dlt

__all__ = ["VanishingPointCalibration"]


class VanishingPointCalibration:
    """Image <-> road plane from ``vp1, vp2, pp`` (px) and ``scale`` (m per plane unit).

    Parameters
    ----------
    vp1, vp2 : (2,) px
        Vanishing points of the road direction and of the direction across it.
    pp : (2,) px
        Principal point.
    scale : float
        Metres per unit of the plane ``n . X + 10 = 0`` (eq. 2); raising it scales every
        distance and speed by the same factor.
    image_size : (w, h), optional
        Frame size (px), kept for the consumers that look for it.

    Attributes
    ----------
    focal_px : float
        Eq. (1).
    H_image_to_world : (3, 3)
        Homography pixel -> road-plane metres (x along the road, y across).

    Raises
    ------
    CalibrationError
        When ``(vp1 - pp) . (vp2 - pp) >= 0`` (no real focal length: the points are not two
        orthogonal directions seen by a camera with that principal point).
    """

    def __init__(self, vp1: Sequence[float], vp2: Sequence[float], pp: Sequence[float],
                 scale: float, image_size: Sequence[int] | None = None):
        self.vp1 = np.asarray(vp1, float)[:2]
        self.vp2 = np.asarray(vp2, float)[:2]
        self.pp = np.asarray(pp, float)[:2]
        self.scale = float(scale)
        self.image_size = tuple(image_size) if image_size is not None else None
        q = -float(np.dot(self.vp1 - self.pp, self.vp2 - self.pp))
        if not q > 0:
            raise CalibrationError("vanishing points: (vp1 - pp) . (vp2 - pp) must be negative "
                                   f"for a real focal length, got {-q:g} px^2")
        self.focal_px = float(np.sqrt(q))
        d1 = np.r_[self.vp1 - self.pp, self.focal_px]
        d2 = np.r_[self.vp2 - self.pp, self.focal_px]
        n = np.cross(d1, d2)
        n = n / np.linalg.norm(n)
        self.normal = n if n[2] >= 0 else -n
        self.centre = np.r_[self.pp, 0.0]
        self.offset = float(self.normal @ self.centre) + 10.0
        self.e1 = d1 / np.linalg.norm(d1)
        self.e2 = np.cross(self.normal, self.e1)
        self.camera = None
        w, h = self.image_size or (2 * self.pp[0], 2 * self.pp[1])
        src = np.array([[0.25 * w, 0.6 * h], [0.75 * w, 0.6 * h], [0.75 * w, 0.95 * h],
                        [0.25 * w, 0.95 * h]])
        self.H_image_to_world = dlt(src, self._plane(src))

    def plane_points(self, uv: np.ndarray) -> np.ndarray:
        """Points ``(N, 3)`` (plane units, the data set's frame) where the rays of pixels ``uv``
        meet the road plane (eq. 2; ``t`` is negative for the road's pixels in this frame, as in the
        data set's code); inf / NaN for rays parallel to it (the horizon)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        ray = np.column_stack([uv - self.pp, np.full(len(uv), self.focal_px)])
        den = ray @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -self.offset / den
        return self.centre + ray * t[:, None]

    def _plane(self, uv: np.ndarray) -> np.ndarray:
        X = self.plane_points(uv)
        return self.scale * np.column_stack([X @ self.e1, X @ self.e2])

    def image_to_world(self, uv, warn: bool = True) -> np.ndarray:
        """Road-plane metres ``(N, 2)`` (x along the road towards ``vp1``, y across) of pixels
        ``uv`` (N, 2)."""
        return self._plane(uv)

