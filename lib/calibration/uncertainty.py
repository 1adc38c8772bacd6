"""Calibration uncertainty: Monte-Carlo homography samples from the click error (px) and the
survey error (m) of the control points (parametric bootstrap), and the covariance of projected
world positions over those samples."""
from __future__ import annotations

import warnings
from typing import Mapping

import numpy as np
import pandas as pd

from .homography import fit_homography
from .lens import undistort_px
from .params import section


#: Samples x points per block in :func:`projected_covariance` (bounds memory, ~30 MB).
COV_CHUNK = 1_000_000
#: Free parameters of a plane-to-plane homography.
HOMOGRAPHY_DOF = 8


def variance_factor(err_norm, alpha: float = 0.05, n_params: int = HOMOGRAPHY_DOF) -> dict:
    """A-posteriori variance factor of a control-point fit and its chi-square test.

    With ``r_i`` the noise-normalised residual of point ``i`` (2-vector, its norm
    ``err_norm_i``; :func:`lib.calibration.homography.normalised_residuals`) and ``N``
    points, under the stated click and survey sigmas (eq. 1-3)::

        chi2 = sum_i |r_i|^2 ~ chi-square(dof),   dof = 2 N - n_params               (1)
        s0^2 = chi2 / dof                          (variance factor, 1 if the sigmas are right) (2)
        p    = P(chi-square(dof) >= chi2)                                              (3)

    The sigmas are too optimistic when ``p < alpha``; every sigma is then multiplied by
    ``s0`` (Koch, *Parameter Estimation and Hypothesis Testing in Linear Models*, sec. 4.2:
    the estimated variance of unit weight). A factor below 1 is never applied (few points
    say little about a small noise).

    Parameters
    ----------
    err_norm : (N,) array
        Norms of the normalised residuals (1).
    alpha : float
        Significance level of the test.
    n_params : int
        Parameters the fit estimated (8 for a homography).

    Returns
    -------
    dict
        ``chi2, dof, variance_factor (s0^2), p_value, scale (s0 or 1), scaled (bool)``;
        without degrees of freedom (4 points) ``dof = 0``, ``p_value`` None, not scaled.
    """
    from scipy.stats import chi2 as chi2_dist

    r = np.asarray([x for x in err_norm if x is not None], float)
    r = r[np.isfinite(r)]
    x2 = float(np.sum(r ** 2))
    dof = int(2 * len(r) - n_params)
    if dof <= 0:
        return {"chi2": x2, "dof": max(dof, 0), "variance_factor": None, "p_value": None,
                "scale": 1.0, "scaled": False}
    f = x2 / dof
    p = float(chi2_dist.sf(x2, dof))
    scaled = bool(p < float(alpha) and f > 1.0)
    return {"chi2": x2, "dof": dof, "variance_factor": f, "p_value": p,
            "scale": float(np.sqrt(f)) if scaled else 1.0, "scaled": scaled}


def monte_carlo(pts: pd.DataFrame, method: str, H: np.ndarray, params: Mapping,
                camera: Mapping | None = None) -> np.ndarray | None:
    """Monte-Carlo homography samples (K,3,3): the control points perturbed by N(0,
    click_sigma_px^2) per pixel axis and N(0, survey_sigma_m^2) per world axis, refitted by
    ``method`` (dlt_refined warm-starts from ``H``). Seeded by ``params.seed``."""
    sec = section(params)
    n = int(sec["n_monte_carlo"])
    cs, ss = float(sec["click_sigma_px"]), float(sec["survey_sigma_m"])
    if n <= 0 or (cs == 0 and ss == 0):
        return None
    rng = np.random.default_rng(int(sec["seed"]))
    uv = pts[["u", "v"]].to_numpy(float)
    xy = pts[["x", "y"]].to_numpy(float)
    out = np.empty((n, 3, 3))
    for k in range(n):
        uvk = uv + rng.normal(0.0, cs, uv.shape)
        xyk = xy + rng.normal(0.0, ss, xy.shape)
        Hk, _ = fit_homography(undistort_px(uvk, camera), xyk, method, sec, H0=H,
                               rng_seed=int(sec["seed"]) + k)
        out[k] = Hk if Hk is not None else np.nan
    return out[np.isfinite(out).all(axis=(1, 2))]


def projected_covariance(H_samples: np.ndarray | None, uv: np.ndarray,
                         camera: Mapping | None = None) -> np.ndarray:
    """Covariance of the world positions of image points over Monte-Carlo homographies.

    Parameters
    ----------
    H_samples : ndarray (K, 3, 3) or None
        Image (undistorted px) -> world (m) homography samples (:func:`monte_carlo`).
    uv : ndarray (N, 2)
        Raw image points, px (undistorted here with ``camera``).
    camera : dict, optional
        Lens model ``{"K", "dist"}`` (:func:`lib.calibration.lens.undistort_px`).

    Returns
    -------
    ndarray (N, 2, 2)
        Sample covariance, m^2, of each point's projection (samples mapping it beyond the
        horizon left out); zero without at least two samples. Computed in blocks of
        :data:`COV_CHUNK` samples x points.
    """
    cov = np.zeros((len(uv), 2, 2))
    if H_samples is not None and len(H_samples) > 1:
        und = undistort_px(uv, camera)
        S = H_samples
        chunk = max(1, COV_CHUNK // len(S))           # bounded memory per block
        for a in range(0, len(und), chunk):
            b = min(a + chunk, len(und))
            u, v = und[a:b, 0], und[a:b, 1]
            # broadcasting instead of a batched matmul: (K,1) * (n,) -> (K,n)
            r = [S[:, i, 0:1] * u + S[:, i, 1:2] * v + S[:, i, 2:3] for i in range(3)]
            with np.errstate(divide="ignore", invalid="ignore"):
                X = r[0] / r[2]                                 # (K,n)
                Y = r[1] / r[2]
            ok = np.isfinite(X) & np.isfinite(Y)
            cnt = ok.sum(0)
            X = np.where(ok, X, np.nan)
            Y = np.where(ok, Y, np.nan)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN columns
                dx = np.where(ok, X - np.nanmean(X, 0), 0.0)
                dy = np.where(ok, Y - np.nanmean(Y, 0), 0.0)
            den = np.maximum(cnt - 1, 1)
            cov[a:b, 0, 0] = np.sum(dx * dx, 0) / den
            cov[a:b, 1, 1] = np.sum(dy * dy, 0) / den
            cov[a:b, 0, 1] = cov[a:b, 1, 0] = np.sum(dx * dy, 0) / den
    return cov
