"""True pinhole camera of a synthetic scene.

World frame: x along the main road, y across (left of +x travel), z up, metres; origin = road
centre point. The camera sits at height ``height_m`` and horizontal distance ``distance_m``
from the origin, at ``-distance_m * (cos yaw, sin yaw)`` (yaw 90 = on the -y side looking
+y, perpendicular to the road; yaw 0 = behind the origin on the road axis looking +x), aimed
at the origin unless ``pitch_deg`` is given. Pixel convention: ``(u, v)`` with origin at the
top-left corner of the top-left pixel, principal point at the image centre ``(w/2, h/2)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Camera"]


@dataclass
class Camera:
    """Pinhole camera with optional one-term radial distortion.

    Attributes
    ----------
    K : (3, 3) ndarray
        Camera matrix, pixels.
    R : (3, 3) ndarray
        World -> camera rotation (camera axes: x right, y down, z forward).
    t : (3,) ndarray
        World -> camera translation, m (``X_cam = R X + t``).
    k1 : float
        Radial distortion on normalised coordinates: ``x_d = x (1 + k1 r^2)``.
    image_size : (int, int)
        ``(width, height)``, pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    k1: float
    image_size: tuple[int, int]

    @classmethod
    def from_spec(cls, cam: dict, resolution) -> "Camera":
        """Build from the spec's ``camera`` block and ``resolution`` [w, h]."""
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

    # -- geometry -----------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, m."""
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

        Points behind the camera (and, for barrel distortion k1 < 0, beyond the radius
        ``1 / sqrt(-3 k1)`` where the model folds back) give NaN.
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
        pixel-centre coordinates). Returns (map_x, map_y) float32 (h, w)."""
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
