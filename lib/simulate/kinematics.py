"""Analytic longitudinal motion profiles: piecewise polynomials in time (jerk constant per
segment), so that ``v = ds/dt`` and ``a = dv/dt`` hold exactly.

Profiles (all speeds m/s, accelerations m/s^2 magnitudes, times s on the scene clock):

``constant``     cruise at v0.
``brake``        cruise at v0 until ``t_on``, then decelerate at D (optionally ramping the
                 deceleration from 0 to D at jerk J) to a stop, then rest.
``stop_go``      ``brake``, rest ``wait`` s, accelerate at A back to v0, cruise.
``accelerate``   rest until ``t_go``, accelerate at A up to v_max, cruise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Motion", "braking_distance", "braking_duration", "constant", "brake", "stop_go",
           "accelerate"]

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

    def end_state(self, t):
        """State (s, v, a) at time t of the last segment."""
        s, v, a, _ = self.evaluate(np.array([t]))
        return float(s[0]), float(v[0]), float(a[0])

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


def braking_distance(v0: float, D: float, J: float | None = None) -> float:
    """Distance (m) to stop from v0 (m/s) at deceleration D (m/s^2), with onset jerk J
    (m/s^3, None = step). Without jerk it is exactly ``v0**2 / (2 D)``."""
    if not J:
        return v0 * v0 / (2 * D)
    tau = D / J
    if v0 > D * tau / 2:
        v1 = v0 - J * tau * tau / 2
        return v0 * tau - J * tau ** 3 / 6 + v1 * v1 / (2 * D)
    tau = math.sqrt(2 * v0 / J)
    return v0 * tau - J * tau ** 3 / 6


def braking_duration(v0: float, D: float, J: float | None = None) -> float:
    """Time (s) from onset to standstill."""
    if not J:
        return v0 / D
    tau = D / J
    if v0 > D * tau / 2:
        return tau + (v0 - J * tau * tau / 2) / D
    return math.sqrt(2 * v0 / J)


def constant(t_enter, s0, v0) -> Motion:
    return Motion(t_enter).add(t_enter, s0, v0, 0.0, 0.0, "cruise")


def _brake_segments(m: Motion, t_on, s_on, v0, D, J):
    """Append braking segments from (t_on, s_on, v0); returns (t_stop, s_stop)."""
    if J:
        tau = D / J
        if v0 > D * tau / 2:
            m.add(t_on, s_on, v0, 0.0, -J, "brake")
            t1 = t_on + tau
            s1 = s_on + v0 * tau - J * tau ** 3 / 6
            v1 = v0 - J * tau * tau / 2
            m.add(t1, s1, v1, -D, 0.0, "brake")
            t_stop = t1 + v1 / D
            s_stop = s1 + v1 * v1 / (2 * D)
        else:
            tau = math.sqrt(2 * v0 / J)
            m.add(t_on, s_on, v0, 0.0, -J, "brake")
            t_stop = t_on + tau
            s_stop = s_on + v0 * tau - J * tau ** 3 / 6
    else:
        m.add(t_on, s_on, v0, -D, 0.0, "brake")
        t_stop = t_on + v0 / D
        s_stop = s_on + v0 * v0 / (2 * D)
    m.add(t_stop, s_stop, 0.0, 0.0, 0.0, "stopped")
    return t_stop, s_stop


def brake(t_enter, s0, v0, t_on, D, J=None) -> Motion:
    m = Motion(t_enter)
    if t_on > t_enter:
        m.add(t_enter, s0, v0, 0.0, 0.0, "cruise")
    _brake_segments(m, t_on, s0 + v0 * (t_on - t_enter), v0, D, J)
    return m


def stop_go(t_enter, s0, v0, t_on, D, wait, A, J=None, v_end=None) -> Motion:
    m = brake(t_enter, s0, v0, t_on, D, J)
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
