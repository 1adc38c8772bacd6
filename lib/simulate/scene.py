"""Scene model: road layout, lanes, vehicles (with their analytic motion), braking-study
scheduling, calibration markers.

Lanes (right-hand traffic), with ``n = road.lanes_per_direction`` and lane width ``w``:

* main road (along x, centred on y = 0, from x = -length/2 to +length/2):
  lanes ``0..n-1`` travel +x, lane 0 is the kerb lane at ``y = -(n - 0.5) w``, lane n-1 is
  next to the centre line at ``y = -0.5 w``; lanes ``n..2n-1`` travel -x, lane n is the kerb
  lane at ``y = +(n - 0.5) w``. The lane coordinate ``s`` (footprint centre) is 0 at the road
  end where the lane starts.
* cross road (along y at ``x = cross_x_m``): lanes ``0..m-1`` travel +y (kerb lane 0 at
  ``x = cross_x + (m - 0.5) w``), ``m..2m-1`` travel -y.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import kinematics as kin
from .spec import SpecError, StudyOverflow

KMH = 1 / 3.6

#: Nominal body dimensions (length, width, height), m.
DIMS = {"car": (4.6, 1.8, 1.45), "van": (5.4, 2.0, 2.3), "bus": (12.0, 2.55, 3.1)}

#: A braking-study anchor at t is given to the first stop whose earliest-scheduled phase (its
#: standstill or braking) is centred at most this many seconds before t: that stop is delayed
#: to centre its phase on t. Consecutive study stops are 4-5 s apart in the shipped scenes, so
#: the next stop could not have reached t any earlier (it would start after t).
ANCHOR_LOOKAHEAD_S = 8.0

#: Body colours (B, G, R) drawn with jitter.
PALETTE = [(235, 235, 235), (190, 192, 195), (120, 122, 125), (40, 40, 42), (140, 60, 25),
           (30, 30, 160), (40, 110, 30), (200, 200, 210), (60, 140, 200), (90, 40, 110),
           (20, 70, 120), (170, 170, 170)]


@dataclass
class Lane:
    road: str
    index: int
    p0: np.ndarray      # world xy of s = 0
    d: np.ndarray       # unit direction of travel
    length: float       # m

    def xy(self, s):
        s = np.asarray(s, float)
        return self.p0[None, :] + s[..., None] * self.d[None, :]

    @property
    def heading(self) -> float:
        return math.atan2(self.d[1], self.d[0])


@dataclass
class Vehicle:
    vid: str
    cls: str
    dims: tuple
    color: tuple            # BGR
    lane: Lane
    motion: kin.Motion
    gnss: bool = False
    antenna: tuple = (-0.4, 0.0)
    source: str = "vehicles"
    meta: dict = field(default_factory=dict)

    def state(self, t):
        """Per-time arrays: x, y, heading, s, v, a, phase, antenna_x, antenna_y, present."""
        t = np.asarray(t, float)
        s, v, a, ph = self.motion.evaluate(t)
        xy = self.lane.xy(s)
        hd = self.lane.heading
        c, si = math.cos(hd), math.sin(hd)
        al, ac = self.antenna
        ax = xy[:, 0] + al * c - ac * si
        ay = xy[:, 1] + al * si + ac * c
        present = (t >= self.motion.t_enter - 1e-12) & (s >= 0) & (s <= self.lane.length)
        return {"x": xy[:, 0], "y": xy[:, 1], "heading": np.full(len(t), hd), "s": s, "v": v,
                "a": a, "phase": ph, "antenna_x": ax, "antenna_y": ay, "present": present}

    def t_exit(self) -> float:
        return self.motion.time_at(self.lane.length)


class Road:
    """Road layout derived from the spec's ``road`` block."""

    def __init__(self, road: dict):
        self.cfg = road
        self.n = road["lanes_per_direction"]
        self.w = road["lane_width_m"]
        self.half = self.n * self.w
        self.length = road["length_m"]
        self.sidewalk = road["sidewalk_m"]
        self.cross_x = road["cross_x_m"]
        self.m = road["cross_lanes_per_direction"]
        self.cross_half = self.m * self.w
        self.cross_length = road["cross_length_m"]

    def lane(self, road: str, k: int) -> Lane:
        if road == "main":
            n, w, L = self.n, self.w, self.length
            if k < n:
                return Lane("main", k, np.array([-L / 2, -(n - k - 0.5) * w]), np.array([1.0, 0]), L)
            j = k - n
            return Lane("main", k, np.array([L / 2, (n - j - 0.5) * w]), np.array([-1.0, 0]), L)
        m, w, L, cx = self.m, self.w, self.cross_length, self.cross_x
        if k < m:
            return Lane("cross", k, np.array([cx + (m - k - 0.5) * w, -L / 2]), np.array([0, 1.0]), L)
        j = k - m
        return Lane("cross", k, np.array([cx - (m - j - 0.5) * w, L / 2]), np.array([0, -1.0]), L)

    def junction_box(self, margin: float = 1.0):
        """(x0, x1, y0, y1) of the junction area, or None."""
        if self.cross_x is None:
            return None
        return (self.cross_x - self.cross_half - margin, self.cross_x + self.cross_half + margin,
                -self.half - margin, self.half + margin)


def _color(rng) -> tuple:
    base = np.array(PALETTE[rng.integers(len(PALETTE))], float)
    base = np.clip(base * rng.uniform(0.85, 1.1) + rng.normal(0, 6, 3), 0, 255)
    return tuple(int(c) for c in base)


def _motion_from_entry(v: dict, lane: Lane, L: float, where: str, source: str) -> kin.Motion:
    v0 = v["v0_kmh"] * KMH
    prof = v["profile"]
    te, s0 = float(v["enter_s"]), float(v["s0_m"])
    if prof == "constant":
        return kin.constant(te, s0, v0)
    if prof == "accelerate":
        tgo = te if v["go_at_s"] is None else float(v["go_at_s"])
        return kin.accelerate(te, s0, tgo, v["accel_ms2"], v0)
    D, J = v["decel_ms2"], v["jerk_ms3"]
    law = (J, v["ease_s"], v["ease_ratio"])
    db = kin.braking_distance(v0, D, *law)
    if v["brake_at_s"] is not None:
        t_on = float(v["brake_at_s"])
    else:
        s_on = v["stop_at_m"] - db
        if s_on < s0:
            raise SpecError(f"{source}: {where}.stop_at_m: {v['stop_at_m']} m is too close: "
                            f"braking from {v['v0_kmh']} km/h at {D} m/s^2 takes {db:.2f} m")
        t_on = te + (s_on - s0) / v0
    s_stop = s0 + v0 * (t_on - te) + db
    if s_stop + L / 2 > lane.length:
        raise SpecError(f"{source}: {where}.decel_ms2: braking at {D} m/s^2 from "
                        f"{v['v0_kmh']} km/h (onset {t_on:.2f} s) cannot stop before the end "
                        f"of the road (stop at lane position {s_stop:.1f} m > "
                        f"{lane.length - L / 2:.1f} m)")
    if prof == "brake":
        return kin.brake(te, s0, v0, t_on, D, *law)
    return kin.stop_go(te, s0, v0, t_on, D, v["wait_s"], v["accel_ms2"], J,
                       ease_s=v["ease_s"], ease_ratio=v["ease_ratio"])


def _min_gap(lead: Vehicle | None, m: kin.Motion, lane: Lane, L: float, t1: float) -> float:
    """Smallest bumper gap (m) between ``lead`` and a follower with motion ``m``."""
    if lead is None:
        return math.inf
    t0 = m.t_enter
    tt = np.arange(t0, t1, 0.05)
    sl = lead.motion.evaluate(tt)[0]
    sf = m.evaluate(tt)[0]
    on = (tt >= lead.motion.t_enter) & (sl <= lane.length + lead.dims[0])
    if not on.any():
        return math.inf
    return float(np.min(sl[on] - sf[on] - (lead.dims[0] + L) / 2))


def _shift(m: kin.Motion, dt: float) -> kin.Motion:
    out = kin.Motion(m.t_enter + dt)
    for k in range(len(m.t0)):
        out.add(m.t0[k] + dt, m.s0[k], m.v0[k], m.a0[k], m.j[k], m.phase[k])
    return out


def _schedule(make, lead, lane, L, t_min, min_gap, t_horizon):
    """Earliest enter time >= t_min (0.05 s steps) keeping ``min_gap`` behind ``lead``."""
    base = make(0.0)
    T = t_min
    for _ in range(20000):
        m = _shift(base, T)
        if _min_gap(lead, m, lane, L, T + t_horizon) >= min_gap:
            return m, T
        T += 0.05
    raise RuntimeError("could not schedule a vehicle")


def _anchor(pending: list, make, lead, lane, L, m, T, min_gap, horizon, phases, i, source, pre):
    """Give the stop scheduled at enter time ``T`` the anchors it spans (see
    :data:`ANCHOR_LOOKAHEAD_S`), delaying it when it is the stop to span the next one.

    Parameters
    ----------
    pending : list of (index, anchor)
        The anchors not yet spanned, in time order; spanned ones are removed.
    make, lead, lane, L, min_gap, horizon
        As for :func:`_schedule`.
    m, T : Motion, float
        The stop's earliest schedule.
    phases : (float, float, float)
        Onset, standstill start and departure, s after the enter time.
    i : int
        The stop's index (messages).

    Returns
    -------
    (Motion, float, list)
        The schedule (delayed or not) and the anchors it spans.
    """
    t_on, t_hold, t_go = phases
    window = {"braking": (t_on, t_hold), "standstill": (t_hold, t_go)}
    held: list = []
    while pending:
        k, an = pending[0]
        a, b = (T + x for x in window[an["phase"]])
        if a <= an["t_s"] <= b:
            held.append(pending.pop(0))
            continue
        if a > an["t_s"]:
            raise SpecError(f"{source}: {pre}braking_study.anchors[{k}].t_s: stop {i + 1} "
                            f"starts its {an['phase']} at {a:.2f} s, after t = {an['t_s']} s, "
                            f"and no earlier stop came within {ANCHOR_LOOKAHEAD_S} s of it")
        if held or (a + b) / 2 + ANCHOR_LOOKAHEAD_S < an["t_s"]:
            break
        m, T = _schedule(make, lead, lane, L, T + an["t_s"] - (a + b) / 2, min_gap, horizon)
        a, b = (T + x for x in window[an["phase"]])
        if not a <= an["t_s"] <= b:
            raise SpecError(f"{source}: {pre}braking_study.anchors[{k}].t_s: stop {i + 1} "
                            f"cannot span t = {an['t_s']} s (its {an['phase']} is {a:.2f}-"
                            f"{b:.2f} s after keeping min_gap_m)")
    return m, T, held


def _occupancy(veh: Vehicle, box, t_max) -> tuple[float, float] | None:
    tt = np.arange(veh.motion.t_enter, t_max, 0.05)
    st = veh.state(tt)
    r = veh.dims[0] / 2 + 0.5
    inside = ((st["x"] + r > box[0]) & (st["x"] - r < box[1]) & (st["y"] + r > box[2])
              & (st["y"] - r < box[3]) & st["present"])
    if not inside.any():
        return None
    return float(tt[inside][0]) - 0.5, float(tt[inside][-1]) + 0.5


def build_vehicles(spec: dict, road: Road, source: str = "<spec>", prefix: str = "") -> list[Vehicle]:
    """All vehicles of the scene: the explicit ``vehicles`` then the braking study and its
    traffic (ids ``v01, v02, ...``). Raises :class:`SpecError` for impossible manoeuvres."""
    rng = np.random.default_rng([spec["seed"], 1])
    pre = (prefix + ".") if prefix else ""
    out: list[Vehicle] = []
    for i, v in enumerate(spec["vehicles"]):
        lane = road.lane(v["road"], v["lane"])
        dims = DIMS[v["cls"]]
        where = f"{pre}vehicles[{i}]"
        m = _motion_from_entry(v, lane, dims[0], where, source)
        col = tuple(int(c) for c in v["color"][::-1]) if v["color"] else _color(rng)
        out.append(Vehicle(v["id"] or "", v["cls"], dims, col, lane, m, v["gnss"],
                           tuple(v["antenna_m"]), "vehicles", {"index": i}))
    bs = spec["braking_study"]
    gen: list[Vehicle] = []
    if bs is not None:
        gen = _braking_study(spec, bs, road, rng, source, pre)
    # ids
    allv = out + sorted(gen, key=lambda v: v.motion.t_enter)
    width = max(2, len(str(len(allv))))
    used = {v.vid for v in allv if v.vid}
    k = 1
    for v in allv:
        if not v.vid:
            while f"v{k:0{width}d}" in used:
                k += 1
            v.vid = f"v{k:0{width}d}"
            used.add(v.vid)
            k += 1
    ids = [v.vid for v in allv]
    if len(set(ids)) != len(ids):
        raise SpecError(f"{source}: {pre}vehicles: duplicate vehicle ids {ids}")
    return allv


def _braking_study(spec, bs, road: Road, rng, source, pre) -> list[Vehicle]:
    dur = spec["duration_s"]
    lanes = list(bs["lanes"] or [bs["lane"]])
    L = DIMS["car"][0]
    line_s = spec["road"]["stop_line_x_m"] + road.length / 2
    stop_s = line_s - bs["stop_gap_m"] - L / 2
    out: list[Vehicle] = []
    leads: dict[int, Vehicle | None] = {k: None for k in lanes}
    t_min = bs["start_s"]
    horizon = 60.0
    order = {"standstill": 0, "braking": 1}
    pending = sorted(enumerate(bs["anchors"]), key=lambda x: (x[1]["t_s"], order[x[1]["phase"]]))
    for i in range(bs["n"]):
        v0 = rng.uniform(*bs["v0_kmh"]) * KMH
        D = float(rng.normal(bs["decel_mean_ms2"], bs["decel_sd_ms2"]))
        D = max(D, 0.3)
        wait = rng.uniform(*bs["wait_s"])
        A = rng.uniform(*bs["accel_ms2"])
        col = _color(rng)
        # optional braking-law and lane draws (only when asked for: scenes without them keep
        # their random stream and so their vehicles)
        J = float(rng.uniform(*bs["jerk_ms3"])) if bs["jerk_ms3"] is not None else None
        ease_s, ease_r = 0.0, 1.0
        if bs["ease_s"] is not None and rng.uniform() < bs["ease_share"]:
            ease_s = float(rng.uniform(*bs["ease_s"]))
            ease_r = float(rng.uniform(*bs["ease_ratio"]))
        k_lane = int(lanes[rng.integers(len(lanes))]) if bs["lanes"] else lanes[0]
        lane = road.lane("main", k_lane)
        law = (J, ease_s, ease_r)
        db = kin.braking_distance(v0, D, *law)
        s_on = stop_s - db
        if s_on < v0 * bs["cruise_before_s"]:
            raise SpecError(f"{source}: {pre}braking_study.v0_kmh: a stop from "
                            f"{v0 / KMH:.0f} km/h at {D:.2f} m/s^2 needs {db:.1f} m, more than "
                            "the lane offers before the stop line")

        def make(T, v0=v0, D=D, wait=wait, A=A, s_on=s_on, law=law):
            return kin.stop_go(T, 0.0, v0, T + s_on / v0, D, wait, A, law[0], ease_s=law[1],
                               ease_ratio=law[2])

        m, T = _schedule(make, leads[k_lane], lane, L, t_min, bs["min_gap_m"], horizon)
        t_brake = s_on / v0
        t_hold = t_brake + kin.braking_duration(v0, D, *law)
        m, T, held = _anchor(pending, make, leads[k_lane], lane, L, m, T, bs["min_gap_m"],
                             horizon, (t_brake, t_hold, t_hold + wait), i, source, pre)
        t_on = T + t_brake
        t_stop = T + t_hold
        if t_stop + 0.5 > dur:
            raise StudyOverflow(f"{source}: {pre}braking_study.n: only {i} of {bs['n']} stops "
                                f"fit in duration_s = {dur} s (stop {i + 1} would end at "
                                f"{t_stop:.1f} s)", fitted=i)
        meta = {"decel_ms2": D, "v0_ms": v0, "t_on": t_on, "t_stop": t_stop,
                "s_stop": stop_s, "wait_s": wait, "accel_ms2": A, "study_index": i}
        for k_an, an in held:
            meta[f"anchor_{an['phase']}_s"] = float(an["t_s"])
        if J is not None or ease_s > 0:
            meta.update({"jerk_ms3": J, "ease_s": ease_s, "ease_ratio": ease_r,
                         "mean_decel_ms2": v0 / (t_stop - t_on)})
        veh = Vehicle("", "car", DIMS["car"], col, lane, m, False, (-0.4, 0.0), "braking_study",
                      meta)
        out.append(veh)
        leads[k_lane] = veh
        t_min = T + 0.5
    if pending:
        k_an, an = pending[0]
        raise SpecError(f"{source}: {pre}braking_study.anchors[{k_an}].t_s: no stop left for "
                        f"t = {an['t_s']} s ({an['phase']}): all {bs['n']} stops end before it")
    # other traffic -----------------------------------------------------------------------
    n = road.n
    traffic: list[Vehicle] = []

    def cls_draw():
        r = rng.uniform()
        return "bus" if r < bs["bus_share"] else ("van" if r < bs["bus_share"] + bs["van_share"]
                                                   else "car")

    def poisson_times(rate_per_min):
        ts, t = [], -20.0
        if rate_per_min <= 0:
            return ts
        while True:
            t += rng.exponential(60.0 / rate_per_min)
            if t > dur:
                return ts
            ts.append(t)

    last_in_lane: dict = {}
    streams = [("main", list(range(n, 2 * n)), bs["opposite_per_min"]),
               ("main", [k for k in range(n) if k not in lanes], bs["other_lane_per_min"]),
               ("cross", list(range(2 * road.m)) if road.cross_x is not None else [],
                bs["cross_per_min"])]
    main_occ = []
    box = road.junction_box()
    for rd, lanes, rate in streams:
        if not lanes:
            continue
        for t_arr in poisson_times(rate):
            k = int(lanes[rng.integers(len(lanes))])
            ln = road.lane(rd, k)
            c = cls_draw()
            dims = DIMS[c]
            vv = rng.uniform(*bs["traffic_v_kmh"]) * KMH
            col = _color(rng)
            # enter so that the vehicle reaches the scene centre at t_arr
            s_c = float(np.dot(-ln.p0, ln.d))
            T0 = t_arr - s_c / vv
            lead = last_in_lane.get((rd, k))
            m, T = _schedule(lambda T, vv=vv: kin.constant(T, 0.0, vv), lead, ln, dims[0], T0,
                             4.0, ln.length / vv + 5)
            veh = Vehicle("", c, dims, col, ln, m, False, (-0.4, 0.0), "traffic", {})
            traffic.append(veh)
            last_in_lane[(rd, k)] = veh
    if box is not None:
        for veh in out + [v for v in traffic if v.lane.road == "main"]:
            occ = _occupancy(veh, box, dur + 30)
            if occ:
                main_occ.append(occ)
        keep = []
        for veh in traffic:
            if veh.lane.road == "cross":
                occ = _occupancy(veh, box, dur + 30)
                if occ and any(occ[0] < b and a < occ[1] for a, b in main_occ):
                    continue
                if occ:
                    main_occ.append(occ)
            keep.append(veh)
        traffic = keep
    return out + traffic


# -- calibration markers ------------------------------------------------------------------

def marker_candidates(road: Road) -> np.ndarray:
    """Candidate marker centres (N, 2) on lane centres and sidewalk middles, every 3 m."""
    ys = [-(road.n - k - 0.5) * road.w for k in range(road.n)]
    ys += [-y for y in ys]
    if road.sidewalk > 0:
        ys += [-(road.half + road.sidewalk / 2), road.half + road.sidewalk / 2]
    xs = np.arange(-road.length / 2 + 2, road.length / 2 - 2 + 1e-9, 3.0)
    pts = np.array([(x, y) for x in xs for y in ys])
    box = road.junction_box(0.5)
    if box is not None:
        inside = (pts[:, 0] > box[0]) & (pts[:, 0] < box[1])
        pts = pts[~inside]
    return pts


def choose_markers(road: Road, camera, n: int, blocked=None, avoid_x=()) -> np.ndarray:
    """Pick ``n`` well-spread markers visible in the image (farthest-point sampling in the
    image); ``blocked(uv) -> bool array`` rejects points under static occluders."""
    pts = marker_candidates(road)
    for x0, x1 in avoid_x:
        pts = pts[~((pts[:, 0] > x0) & (pts[:, 0] < x1))]
    uv = camera.project(pts)
    w, h = camera.image_size
    ok = np.isfinite(uv).all(1)
    mx, my = 0.05 * w, 0.05 * h
    ok &= (uv[:, 0] > mx) & (uv[:, 0] < w - mx) & (uv[:, 1] > my) & (uv[:, 1] < h - my)
    depth = camera.depth(np.column_stack([pts, np.zeros(len(pts))]))
    ok &= depth < camera.K[0, 0] * 0.6 / 4.0  # marker at least ~4 px wide
    if blocked is not None and ok.any():
        ok[ok] &= ~blocked(uv[ok])
    pts, uv = pts[ok], uv[ok]
    if len(pts) < n:
        if len(pts) < 6:
            raise SpecError("camera: fewer than 6 calibration markers would be visible in the "
                            "image (check camera.yaw_deg/pitch_deg/focal_px)")
        n = len(pts)
    c = np.array([w / 2, h / 2])
    sel = [int(np.argmax(np.linalg.norm(uv - c, axis=1)))]
    dmin = np.linalg.norm(uv - uv[sel[0]], axis=1)
    while len(sel) < n:
        k = int(np.argmax(dmin))
        sel.append(k)
        dmin = np.minimum(dmin, np.linalg.norm(uv - uv[k], axis=1))
    return pts[sel]
