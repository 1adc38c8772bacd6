"""Analytic longitudinal motion profiles: piecewise polynomials in time (jerk constant per
segment), so that ``v = ds/dt`` and ``a = dv/dt`` hold exactly.

Profiles (all speeds m/s, accelerations m/s^2 magnitudes, times s on the scene clock):

``constant``     cruise at v0.
``brake``        cruise at v0 until ``t_on``, then decelerate at D (optionally ramping the
                 deceleration from 0 to D at jerk J, and easing off to ``ease_ratio * D``
                 over the last ``ease_s`` before standstill; :func:`brake_segments`) to a
                 stop, then rest.
``stop_go``      ``brake``, rest ``wait`` s, accelerate at A back to v0, cruise.
``accelerate``   rest until ``t_go``, accelerate at A up to v_max, cruise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Motion", "brake_segments", "braking_distance", "braking_duration", "constant",
           "brake", "stop_go", "accelerate"]

PHASES = ("cruise", "brake", "stopped", "accelerate")


@dataclass
class Motion:
    """Piecewise-cubic travelled distance ``s(t)`` starting at ``t_enter``.

    Each segment k starts at ``t0[k]`` with state ``s0, v0, a0`` and constant jerk ``j``.
    """

    t_enter: float
    t0: list = field(default_factory=list)
    s0: list = field(default_factory=list)
    v0: list = field(default_factory=list)
    a0: list = field(default_factory=list)
    j: list = field(default_factory=list)
    phase: list = field(default_factory=list)

    def add(self, t0, s0, v0, a0, j, phase):
        self.t0.append(float(t0)); self.s0.append(float(s0)); self.v0.append(float(v0))
        self.a0.append(float(a0)); self.j.append(float(j)); self.phase.append(phase)
        return self

    def evaluate(self, t):
        """Evaluate at times ``t`` (array, s).

        Returns
        -------
        s, v, a : ndarray
            Distance (m), speed (m/s), acceleration along travel (m/s^2); before
            ``t_enter`` the first segment is extrapolated.
        phase : ndarray of str
        """
        t = np.asarray(t, float)
        k = np.clip(np.searchsorted(np.asarray(self.t0), t, side="right") - 1, 0, len(self.t0) - 1)
        tau = t - np.asarray(self.t0)[k]
        s0, v0 = np.asarray(self.s0)[k], np.asarray(self.v0)[k]
        a0, j = np.asarray(self.a0)[k], np.asarray(self.j)[k]
        s = s0 + v0 * tau + a0 * tau ** 2 / 2 + j * tau ** 3 / 6
        v = v0 + a0 * tau + j * tau ** 2 / 2
        a = a0 + j * tau
        return s, v, a, np.asarray(self.phase, dtype=object)[k]

    @property
    def breakpoints(self) -> np.ndarray:
        """Segment start times, s."""
        return np.asarray(self.t0)

    def time_at(self, s_target: float, t_max: float = 1e5) -> float:
        """First time the distance reaches ``s_target`` (inf if never), s."""
        for k in range(len(self.t0)):
            t1 = self.t0[k + 1] if k + 1 < len(self.t0) else t_max
            s1 = self.evaluate(np.array([t1]))[0][0]
            if s1 >= s_target:
                lo, hi = self.t0[k], t1
                for _ in range(80):
                    mid = 0.5 * (lo + hi)
                    if self.evaluate(np.array([mid]))[0][0] >= s_target:
                        hi = mid
                    else:
                        lo = mid
                return hi
        return math.inf


def brake_segments(v0: float, D: float, J: float | None = None, ease_s: float = 0.0,
                   ease_ratio: float = 1.0) -> list[tuple[float, float, float]]:
    """Constant-jerk pieces ``(duration_s, a0, jerk)`` of a stop from ``v0`` (m/s).

    The braking law has up to three phases (Burckhardt's build-up / fully developed / release
    description of a service stop):

    1. **build-up** (when ``J`` is given): deceleration rises from 0 to ``D`` at jerk ``J``,
       lasting ``tau = D / J`` and removing ``D tau / 2`` of speed;
    2. **plateau**: constant deceleration ``D`` for ``t_p`` s;
    3. **release** (when ``ease_s > 0`` and ``ease_ratio < 1``): the driver eases off, the
       deceleration falls linearly from ``D`` to ``ease_ratio * D`` over the last ``ease_s``
       seconds, removing ``(1 + ease_ratio) D ease_s / 2``; the vehicle stands at its end.

    ``t_p = (v0 - D tau / 2 - (1 + r) D t_e / 2) / D``. When the speed is too low for the
    whole release, it is shortened (no plateau); when it is too low even for the build-up,
    the stop is a pure ramp of duration ``sqrt(2 v0 / J)``.
    """
    v0, D = float(v0), float(D)
    J = float(J) if J else 0.0
    r = min(max(float(ease_ratio), 0.0), 1.0)
    te = float(ease_s) if (ease_s and r < 1.0) else 0.0
    tau = D / J if J else 0.0
    dv_r = D * tau / 2
    if J and v0 <= dv_r:
        return [(math.sqrt(2 * v0 / J), 0.0, -J)]
    dv_e = (1 + r) * D * te / 2
    if v0 - dv_r < dv_e:
        te = 2 * (v0 - dv_r) / ((1 + r) * D)
        dv_e = v0 - dv_r
    tp = max((v0 - dv_r - dv_e) / D, 0.0)
    out = []
    if tau > 0:
        out.append((tau, 0.0, -J))
    if tp > 0:
        out.append((tp, -D, 0.0))
    if te > 0:
        out.append((te, -D, (1 - r) * D / te))
    return out


def _integrate(v0: float, pieces) -> tuple[float, float]:
    """Distance (m) and duration (s) of constant-jerk pieces starting at speed ``v0``."""
    s = t = 0.0
    v = v0
    for dt, a0, j in pieces:
        s += v * dt + a0 * dt ** 2 / 2 + j * dt ** 3 / 6
        v += a0 * dt + j * dt ** 2 / 2
        t += dt
    return s, t


def braking_distance(v0: float, D: float, J: float | None = None, ease_s: float = 0.0,
                     ease_ratio: float = 1.0) -> float:
    """Distance (m) to stop from v0 (m/s) with the braking law of :func:`brake_segments`.
    Without jerk and release it is exactly ``v0**2 / (2 D)``."""
    if not J and not (ease_s and ease_ratio < 1):
        return v0 * v0 / (2 * D)
    return _integrate(v0, brake_segments(v0, D, J, ease_s, ease_ratio))[0]


def braking_duration(v0: float, D: float, J: float | None = None, ease_s: float = 0.0,
                     ease_ratio: float = 1.0) -> float:
    """Time (s) from onset to standstill."""
    if not J and not (ease_s and ease_ratio < 1):
        return v0 / D
    return _integrate(v0, brake_segments(v0, D, J, ease_s, ease_ratio))[1]


def constant(t_enter, s0, v0) -> Motion:
    return Motion(t_enter).add(t_enter, s0, v0, 0.0, 0.0, "cruise")


def _brake_segments(m: Motion, t_on, s_on, v0, D, J, ease_s=0.0, ease_ratio=1.0):
    """Append braking segments from (t_on, s_on, v0); returns (t_stop, s_stop)."""
    t, s, v = float(t_on), float(s_on), float(v0)
    pieces = brake_segments(v0, D, J, ease_s, ease_ratio)
    for k, (dt, a0, j) in enumerate(pieces):
        m.add(t, s, v, a0, j, "brake")
        if k == len(pieces) - 1 and j == 0.0:
            # constant deceleration to standstill: closed form (exact stop position)
            s += v * v / (2 * -a0)
            t += v / -a0
            v = 0.0
            continue
        s += v * dt + a0 * dt ** 2 / 2 + j * dt ** 3 / 6
        v += a0 * dt + j * dt ** 2 / 2
        t += dt
    m.add(t, s, 0.0, 0.0, 0.0, "stopped")
    return t, s


def brake(t_enter, s0, v0, t_on, D, J=None, ease_s=0.0, ease_ratio=1.0) -> Motion:
    m = Motion(t_enter)
    if t_on > t_enter:
        m.add(t_enter, s0, v0, 0.0, 0.0, "cruise")
    _brake_segments(m, t_on, s0 + v0 * (t_on - t_enter), v0, D, J, ease_s, ease_ratio)
    return m


def stop_go(t_enter, s0, v0, t_on, D, wait, A, J=None, v_end=None, ease_s=0.0,
            ease_ratio=1.0) -> Motion:
    m = brake(t_enter, s0, v0, t_on, D, J, ease_s, ease_ratio)
    t_stop, s_stop = m.t0[-1], m.s0[-1]
    v_end = v0 if v_end is None else v_end
    t_go = t_stop + wait
    m.add(t_go, s_stop, 0.0, A, 0.0, "accelerate")
    t_acc = v_end / A
    m.add(t_go + t_acc, s_stop + v_end * v_end / (2 * A), v_end, 0.0, 0.0, "cruise")
    return m


def accelerate(t_enter, s0, t_go, A, v_max) -> Motion:
    m = Motion(t_enter)
    t_go = max(t_go, t_enter)
    if t_go > t_enter:
        m.add(t_enter, s0, 0.0, 0.0, 0.0, "stopped")
    m.add(t_go, s0, 0.0, A, 0.0, "accelerate")
    m.add(t_go + v_max / A, s0 + v_max * v_max / (2 * A), v_max, 0.0, 0.0, "cruise")
    return m
