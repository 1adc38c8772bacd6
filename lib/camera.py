"""Pinhole camera model of a static traffic camera above the road plane.

One model serves the scene simulator (:mod:`lib.simulate`: the true camera that renders a
synthetic scene and its ground truth) and the trajectory stage (:mod:`lib.trajectory`: the
camera recovered from the calibrated road-plane homography, used to fit a vehicle model's
image box to a detected box).

World frame: x along the main road, y across (left of +x travel), z up, metres; the road
plane is z = 0. Camera frame: x right, y down, z forward (``X_cam = R X + t``). Pixel
convention: ``(u, v)`` with origin at the top-left corner of the top-left pixel; ideal
(undistorted) pixels are ``u = f_x x / z + c_x``, ``v = f_y y / z + c_y``. The optional lens
model is one-term radial distortion on normalised coordinates, ``x_d = x (1 + k1 r^2)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CameraError", "PinholeCamera"]


class CameraError(ValueError):
    """The camera cannot be recovered from the given homography and intrinsics."""


@dataclass
class PinholeCamera:
    """Pinhole camera ``u ~ K (R X + t)`` with optional one-term radial distortion.

    Attributes
    ----------
    K : (3, 3) ndarray
        Camera matrix, pixels.
    R : (3, 3) ndarray
        World -> camera rotation (camera axes: x right, y down, z forward).
    t : (3,) ndarray
        World -> camera translation, m (``X_cam = R X + t``).
    k1 : float
        Radial distortion on normalised coordinates: ``x_d = x (1 + k1 r^2)`` (0: none).
    image_size : (int, int) or None
        ``(width, height)``, pixels, when known.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    k1: float = 0.0
    image_size: tuple[int, int] | None = None

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_spec(cls, cam: dict, resolution) -> "PinholeCamera":
        """Camera of a synthetic scene from the spec's ``camera`` block and ``resolution``.

        The camera sits at height ``height_m`` and horizontal distance ``distance_m`` from
        the world origin, at ``-distance_m * (cos yaw, sin yaw)`` (yaw 90 = on the -y side
        looking +y, perpendicular to the road; yaw 0 = behind the origin on the road axis
        looking +x), aimed at the origin unless ``pitch_deg`` is given, rolled by
        ``roll_deg``; focal length ``focal_px`` (square pixels), principal point at the image
        centre ``(w/2, h/2)``, distortion ``k1``.

        Parameters
        ----------
        cam : dict
            ``height_m, distance_m`` (m), ``yaw_deg``, optional ``pitch_deg``, ``roll_deg``
            (deg), ``focal_px`` (px), optional ``k1``.
        resolution : (int, int)
            ``[width, height]``, pixels.
        """
        w, h = int(resolution[0]), int(resolution[1])
        yaw = np.radians(cam["yaw_deg"])
        d, hc = float(cam["distance_m"]), float(cam["height_m"])
        C = np.array([-d * np.cos(yaw), -d * np.sin(yaw), hc])
        pitch = np.arctan2(hc, d) if cam.get("pitch_deg") is None else np.radians(cam["pitch_deg"])
        f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
        right = np.cross(f, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(f, right)
        roll = np.radians(cam.get("roll_deg", 0.0) or 0.0)
        if roll:
            cr, sr = np.cos(roll), np.sin(roll)
            right, down = cr * right + sr * down, -sr * right + cr * down
        R = np.vstack([right, down, f])
        t = -R @ C
        fp = float(cam["focal_px"])
        K = np.array([[fp, 0.0, w / 2.0], [0.0, fp, h / 2.0], [0.0, 0.0, 1.0]])
        return cls(K, R, t, float(cam.get("k1", 0.0) or 0.0), (w, h))

    @classmethod
    def from_homography(cls, H_image_to_world: np.ndarray, image_size=None, K=None,
                        principal_point=None) -> "PinholeCamera":
        """Recover ``K, R, t`` from the road-plane homography (no distortion).

        Without ``K``: square pixels, principal point given (or the image centre), and the
        focal length from the orthogonality and equal norms of the road-plane axes' images.
        Of the two poses the one with the camera above the road (centre z > 0) is kept.

        Parameters
        ----------
        H_image_to_world : ndarray (3, 3)
            Image (undistorted px) -> road plane (m).
        image_size : (w, h), optional
            Gives the principal point ``(w/2, h/2)`` when ``K`` is not known, pixels.
        K : ndarray (3, 3), optional
            Known camera matrix, pixels (then only the pose is recovered).
        principal_point : (cx, cy), optional
            Overrides ``image_size``, pixels.

        Raises
        ------
        CameraError
            When neither ``K`` nor a principal point is known, or the focal length is not
            recoverable (degenerate geometry).
        """
        G = np.linalg.inv(np.asarray(H_image_to_world, float))      # world -> image
        G = G / np.linalg.norm(G[:, :2])
        if K is None:
            if principal_point is None:
                if image_size is None:
                    raise CameraError("calibration has neither camera.K nor image_size; "
                                      "cannot recover the camera")
                principal_point = (image_size[0] / 2.0, image_size[1] / 2.0)
            cx, cy = map(float, principal_point)
            A = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]]) @ G
            a1, a2 = A[:, 0], A[:, 1]
            # unknown w = 1/f^2: w*c + d = 0 for orthogonality and equal norms
            c1, d1 = a1[0] * a2[0] + a1[1] * a2[1], a1[2] * a2[2]
            c2, d2 = (a1[0] ** 2 + a1[1] ** 2) - (a2[0] ** 2 + a2[1] ** 2), a1[2] ** 2 - a2[2] ** 2
            # equations: w*c1 + d1 = 0 ; w*c2 + d2 = 0  (least squares)
            den = c1 * c1 + c2 * c2
            w = -(c1 * d1 + c2 * d2) / den if den > 0 else np.nan
            if not np.isfinite(w) or w <= 0:
                raise CameraError("focal length not recoverable from the homography "
                                  "(degenerate view); give calibration camera.K")
            f = 1.0 / np.sqrt(w)
            K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        K = np.asarray(K, float)
        B = np.linalg.inv(K) @ G
        lam = (np.linalg.norm(B[:, 0]) + np.linalg.norm(B[:, 1])) / 2
        best = None
        for sgn in (1.0, -1.0):
            r1, r2, tt = sgn * B[:, 0] / lam, sgn * B[:, 1] / lam, sgn * B[:, 2] / lam
            M = np.column_stack([r1, r2, np.cross(r1, r2)])
            U, _, Vt = np.linalg.svd(M)
            R = U @ Vt
            if np.linalg.det(R) < 0:
                continue
            C = -R.T @ tt
            if best is None or C[2] > 0:
                best = (R, tt)
                if C[2] > 0:
                    break
        R, tt = best
        return cls(K, R, tt)

    # -- geometry -------------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (3,), m."""
        return -self.R.T @ self.t

    @property
    def dist(self) -> list[float]:
        """OpenCV distortion coefficients (k1, k2, p1, p2, k3)."""
        return [self.k1, 0.0, 0.0, 0.0, 0.0]

    def to_camera(self, X) -> np.ndarray:
        """World points (N, 3) -> camera coordinates (N, 3), m."""
        X = np.asarray(X, float).reshape(-1, 3)
        return X @ self.R.T + self.t

    def project(self, X, distort: bool = True) -> np.ndarray:
        """World points (N, 3) or (N, 2) (then z = 0), m -> pixels (N, 2).

        With ``distort`` the lens model is applied. Points behind the camera (and, for
        barrel distortion k1 < 0, beyond the radius ``1 / sqrt(-3 k1)`` where the model
        folds back) give NaN.
        """
        X = np.asarray(X, float)
        if X.ndim == 1:
            X = X[None]
        if X.shape[1] == 2:
            X = np.column_stack([X, np.zeros(len(X))])
        Xc = self.to_camera(X)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = Xc[:, 0] / z
            y = Xc[:, 1] / z
        x = np.where(z > 1e-9, x, np.nan)
        y = np.where(z > 1e-9, y, np.nan)
        if distort and self.k1:
            r2 = x * x + y * y
            g = 1.0 + self.k1 * r2
            if self.k1 < 0:  # beyond the fold of the barrel model nothing is imaged
                g = np.where(r2 < 1.0 / (-3.0 * self.k1), g, np.nan)
            x, y = x * g, y * g
        K = self.K
        return np.column_stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]])

    def project_homogeneous(self, X: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)``, m -> ideal pixels ``(..., 2)`` by the homogeneous
        product ``K (R X + t)``, over any leading shape (e.g. N boxes x P model points);
        no lens model and no test for points behind the camera."""
        Xc = X @ self.R.T + self.t
        p = Xc @ self.K.T
        return p[..., :2] / p[..., 2:3]

    def camera_to_pixels(self, Xc: np.ndarray) -> np.ndarray:
        """Camera coordinates (N, 3), m (in front of the camera) -> ideal pixels (N, 2)."""
        K = self.K
        return np.column_stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2],
                                K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]])

    def camera_to_distorted_pixels(self, Xc: np.ndarray) -> np.ndarray:
        """Camera coordinates (N, 3), m (in front of the camera) -> distorted pixels (M, 2).

        For barrel distortion (k1 < 0) the points beyond the fold radius ``1 / sqrt(-3 k1)``
        are left out (so ``M <= N``).
        """
        xn, yn = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
        r2 = xn * xn + yn * yn
        g = 1 + self.k1 * r2
        K = self.K
        pts = np.column_stack([K[0, 0] * xn * g + K[0, 2], K[1, 1] * yn * g + K[1, 2]])
        if self.k1 < 0:
            pts = pts[r2 < 1.0 / (-3.0 * self.k1)]
        return pts

    def depth(self, X) -> np.ndarray:
        """Camera-z depth (m) of world points (N, 3)."""
        return self.to_camera(X)[:, 2]

    def homography(self) -> np.ndarray:
        """World road plane (x, y, z = 0) -> undistorted image pixels, 3x3 (``H[2,2] = 1``)."""
        H = self.K @ np.column_stack([self.R[:, 0], self.R[:, 1], self.t])
        return H / H[2, 2]

    def image_to_world(self, uv) -> np.ndarray:
        """Undistorted pixels (N, 2) -> road-plane points (N, 2), m."""
        Hi = np.linalg.inv(self.homography())
        uv = np.asarray(uv, float).reshape(-1, 2)
        p = np.column_stack([uv, np.ones(len(uv))]) @ Hi.T
        return p[:, :2] / p[:, 2:3]

    def undistort_maps(self):
        """``cv2.remap`` maps that turn an undistorted rendering into the distorted image:
        for each output (distorted) pixel centre, the undistorted source pixel (OpenCV
        pixel-centre coordinates). Returns (map_x, map_y) float32 (h, w), pixels."""
        w, h = self.image_size
        K = self.K
        uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        xd = (uu - K[0, 2]) / K[0, 0]
        yd = (vv - K[1, 2]) / K[1, 1]
        rd = np.hypot(xd, yd)
        k1 = self.k1
        # solve r_u (1 + k1 r_u^2) = r_d by Newton on the monotonic branch
        r_max = np.inf if k1 >= 0 else 1.0 / np.sqrt(-3.0 * k1)
        ru = np.minimum(rd, 0.999 * r_max)
        for _ in range(40):
            f = ru * (1 + k1 * ru * ru) - rd
            ru = np.clip(ru - f / (1 + 3 * k1 * ru * ru), 0, 0.999 * r_max)
        ok = np.abs(ru * (1 + k1 * ru * ru) - rd) < 1e-9
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(rd > 0, ru / rd, 1.0)
        xu, yu = xd * s, yd * s
        mx = (K[0, 0] * xu + K[0, 2] - 0.5).astype(np.float32)
        my = (K[1, 1] * yu + K[1, 2] - 0.5).astype(np.float32)
        mx[~ok] = -1e4  # beyond the lens' image circle: black
        my[~ok] = -1e4
        return mx, my

    def to_dict(self) -> dict:
        """``{K, R, t, dist, image_size, center}`` as plain lists (for scene.yaml)."""
        return {"K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
                "dist": self.dist, "image_size": list(self.image_size),
                "center": self.center.tolist()}
