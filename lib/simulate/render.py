"""Frame rendering with NumPy/OpenCV: static background once, then per frame the vehicles
(shaded convex solids drawn by the painter's algorithm), trees re-pasted in front of farther
vehicles, sensor noise, blur and radial distortion.

Per-frame truth from the renderer: the tight image box of each vehicle's projected 3-D
vertices (clipped to the image) and its visibility = (share of its in-image silhouette
pixels not covered by nearer vehicles or trees) x (share of its silhouette area inside the
image).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..camera import PinholeCamera
from .scene import Road, Vehicle

SHIFT = 4
SCALE = 1 << SHIFT
NEAR = 0.3  # near clipping plane, m

#: Direction *towards* the sun (world), elevation ~58 deg.
SUN = np.array([0.35, -0.45, 0.82])
SUN = SUN / np.linalg.norm(SUN)

#: Brightness factor of cast shadows (MOG2 labels a pixel darkened by >= 0.5 as shadow).
SHADOW = 0.6
ASPHALT = (78, 80, 82)
SIDEWALK = (150, 155, 158)
GRASS = (60, 115, 85)
PAINT = (225, 228, 230)
GLASS = (70, 55, 45)
TYRE = (28, 28, 30)


# -- polygon helpers ----------------------------------------------------------------------

def clip_near(P: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (N, 3) in camera coordinates to z >= near."""
    out = []
    n = len(P)
    for i in range(n):
        a, b = P[i], P[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _to_draw(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates (corner convention) -> OpenCV fixed-point centre convention."""
    return np.round((uv - 0.5) * SCALE).astype(np.int32)


def world_poly_to_image(cam: PinholeCamera, P: np.ndarray) -> np.ndarray | None:
    """World polygon (N, 3) -> undistorted pixel polygon (M, 2), near-clipped (None if gone)."""
    Xc = cam.to_camera(P)
    if (Xc[:, 2] < NEAR).any():
        Xc = clip_near(Xc)
        if len(Xc) < 3:
            return None
    return cam.camera_to_pixels(Xc)


def fill_world(img, cam, P, color) -> None:
    uv = world_poly_to_image(cam, np.asarray(P, float))
    if uv is not None:
        cv2.fillPoly(img, [_to_draw(uv)], color, cv2.LINE_AA, SHIFT)


def rect(x0, x1, y0, y1, z=0.0) -> np.ndarray:
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)


# -- vehicle solids ------------------------------------------------------------------------

_FACES = [(4, 5, 6, 7), (1, 2, 6, 5), (0, 3, 7, 4), (0, 1, 5, 4), (3, 2, 6, 7)]
_FACE_NAMES = ["top", "front", "back", "right", "left"]

#: Colours (BGR) of the vehicle parts that do not take the body colour.
MATERIALS = {"glass": GLASS, "trim": (34, 34, 36), "tyre": TYRE, "rim": (150, 150, 155),
             "plate": (225, 228, 230), "lamp_front": (215, 235, 245), "lamp_rear": (30, 30, 190)}
#: Sky colour mixed into glass facing up (reflection), BGR.
SKY_REFLECTION = (235, 215, 185)


def _solid(xb, yb, z0, xt, yt, z1):
    (x0, x1), (x2, x3) = xb, xt
    return np.array([[x0, -yb, z0], [x1, -yb, z0], [x1, yb, z0], [x0, yb, z0],
                     [x2, -yt, z1], [x3, -yt, z1], [x3, yt, z1], [x2, yt, z1]], float)


def _bilinear(Q: np.ndarray, s: float, t: float) -> np.ndarray:
    """Point ``(s, t)`` in [0, 1]^2 of the quadrilateral ``Q = (P00, P10, P11, P01)``."""
    return (1 - t) * ((1 - s) * Q[0] + s * Q[1]) + t * ((1 - s) * Q[3] + s * Q[2])


def _quad_decal(Q, n, s0, s1, t0, t1, kind, off=0.012):
    """Sub-rectangle ``[s0, s1] x [t0, t1]`` of the face quad ``Q``, lifted ``off`` m along
    its normal ``n``: a window, lamp or plate painted on the face."""
    P = np.array([_bilinear(Q, s, t) for s, t in ((s0, t0), (s1, t0), (s1, t1), (s0, t1))])
    return P + off * n, kind


def _disc(cx, y, cz, r, n=12):
    """Disc of radius ``r`` m in the vertical plane ``y`` centred at ``(cx, cz)``."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), np.full(n, y), cz + r * np.sin(a)])


def _outward(P, centre):
    nrm = np.cross(P[1] - P[0], P[2] - P[0])
    if np.linalg.norm(nrm) < 1e-12:
        nrm = np.cross(P[2] - P[0], P[3] - P[0])
    nrm = nrm / np.linalg.norm(nrm)
    return -nrm if np.dot(nrm, P.mean(0) - centre) < 0 else nrm


def _prism(profile, w):
    """Faces of the side profile ``profile`` (K, 2) (x, z; convex, counter-clockwise seen
    from +y) extruded between ``y = -w`` and ``y = w``: the two sides, then one quad per
    profile edge ``i -> i+1``, as ``(name, P (N, 3), quad (4, 3) or None)``."""
    pr = np.asarray(profile, float)
    k = len(pr)
    left = np.column_stack([pr[:, 0], np.full(k, w), pr[:, 1]])
    right = np.column_stack([pr[:, 0], np.full(k, -w), pr[:, 1]])
    out = [("right", right, None), ("left", left, None)]
    for i in range(k):
        j = (i + 1) % k
        # quad (s across from right to left, t along the edge from i to j)
        Q = np.array([right[i], left[i], left[j], right[j]])
        out.append((i, Q, Q))
    return out


def _car_like(L, W, H, zf, front_top, belt, hood_x, trunk_x, gh_bottom, gh_top, gh_w,
              windows, wheel_x, r, rear_windows=None):
    """Solids of a car or van: a lower body extruded from its side profile (front face, hood,
    belt, trunk, rear face) and a glasshouse frustum on the belt."""
    h2, w2 = L / 2, W / 2
    # lower body profile, counter-clockwise seen from +y (x forward, z up)
    prof = [(h2, zf), (h2 - 0.02 * L, front_top), (hood_x, belt), (trunk_x, belt),
            (-h2 + 0.01 * L, max(front_top, belt - 0.05 * H)), (-h2, zf)]
    # drop repeated points (a van's belt runs to its rear)
    prof = [p for i, p in enumerate(prof) if i == 0 or np.hypot(p[0] - prof[i - 1][0],
                                                                  p[1] - prof[i - 1][1]) > 1e-6]
    low_c = np.array([0.0, 0.0, (zf + belt) / 2])
    faces = []
    edge_names = {0: "front"}
    edge_names[len(prof) - 2] = "back"
    for name, P, Q in _prism(prof, w2):
        n = _outward(P, low_c)
        decals = []
        if name in ("right", "left"):
            ys = w2 + 0.012 if name == "left" else -w2 - 0.012
            decals.append((np.array([[-h2 + 0.15, ys, zf], [h2 - 0.15, ys, zf],
                                     [h2 - 0.15, ys, zf + 0.09], [-h2 + 0.15, ys, zf + 0.09]]),
                           "trim"))
            for cx in wheel_x:
                decals.append((_disc(cx, ys, r + 0.04, r + 0.04), "trim"))
                decals.append((_disc(cx, ys * 1.002, r, r), "tyre"))
                decals.append((_disc(cx, ys * 1.004, r, 0.58 * r), "rim"))
            kind = "body"
        elif edge_names.get(name) == "front":
            decals += [_quad_decal(Q, n, 0.0, 1.0, 0.0, 0.2, "trim"),
                       _quad_decal(Q, n, 0.04, 0.25, 0.6, 0.9, "lamp_front"),
                       _quad_decal(Q, n, 0.75, 0.96, 0.6, 0.9, "lamp_front"),
                       _quad_decal(Q, n, 0.31, 0.69, 0.5, 0.88, "trim"),
                       _quad_decal(Q, n, 0.39, 0.61, 0.24, 0.42, "plate")]
            kind = "body"
        elif edge_names.get(name) == "back":
            # edge from the rear top to the rear bottom: t runs downwards
            decals += [_quad_decal(Q, n, 0.0, 1.0, 0.8, 1.0, "trim"),
                       _quad_decal(Q, n, 0.03, 0.25, 0.1, 0.4, "lamp_rear"),
                       _quad_decal(Q, n, 0.75, 0.97, 0.1, 0.4, "lamp_rear"),
                       _quad_decal(Q, n, 0.39, 0.61, 0.42, 0.66, "plate")]
            kind = "body"
        elif name == len(prof) - 1:
            kind = "under"
        else:
            kind = "body"
        faces.append({"P": P, "n": n, "c": P.mean(0), "kind": kind, "decals": decals})
    n_low = len(faces)
    # glasshouse: a frustum on the belt
    gh = _solid(gh_bottom, gh_w[0], belt, gh_top, gh_w[1], H)
    gc = gh.mean(0)
    for fi, name in zip(_FACES, _FACE_NAMES):
        P = gh[list(fi)]
        n = _outward(P, gc)
        decals = []
        if name == "front":        # P = (1, 2, 6, 5): bottom right, bottom left, top left, top right
            Q = np.array([P[0], P[1], P[2], P[3]])
            decals.append(_quad_decal(Q, n, 0.05, 0.95, 0.06, 0.92, "glass"))
        elif name == "back" and rear_windows:       # P = (0, 3, 7, 4)
            Q = np.array([P[0], P[1], P[2], P[3]])
            for s0, s1, t0, t1 in rear_windows:
                decals.append(_quad_decal(Q, n, s0, s1, t0, t1, "glass"))
        elif name in ("right", "left"):
            # right (0, 1, 5, 4) and left (3, 2, 6, 7): bottom back, bottom front, top front,
            # top back -> s from the back to the front, t up
            Q = np.array([P[0], P[1], P[2], P[3]])
            for s0, s1 in windows:
                decals.append(_quad_decal(Q, n, s0, s1, 0.08, 0.9, "glass"))
        faces.append({"P": P, "n": n, "c": P.mean(0), "kind": "roof" if name == "top" else
                      "body", "decals": decals})
    verts = [f["P"] for f in faces] + [d[0] for f in faces for d in f["decals"]]
    return faces, n_low, np.vstack(verts), np.vstack([f["P"] for f in faces])


def detailed_model(cls: str, dims) -> dict:
    """Local-frame model (x forward, y left, z up, m) of a vehicle (``scene``
    ``vehicle_model: detailed``).

    A lower body extruded from a side profile (front face with lamps, grille and plate; hood;
    belt; trunk; rear face with lamps and plate; sides with wheel arches, tyres, rims and a
    dark sill) under a glasshouse frustum (windscreen, side windows between pillars, rear
    window, roof): the parts a detector trained on photographs keys on. Faces are convex
    polygons with an outward normal and a material ``kind``; ``decals`` are polygons painted
    on a face, 12 mm proud of it, drawn right after it.

    Returns
    -------
    dict
        ``faces`` (list of ``{P (N, 3), n, c, kind, decals: [(P, kind)]}``; the first
        ``n_low`` are the lower body), ``verts`` (every vertex, for the truth box),
        ``hull_pts`` (the solids' vertices, for the cast shadow), ``dims``.
    """
    L, W, H = dims
    h2 = L / 2
    if cls == "car":
        faces, n_low, verts, hull = _car_like(
            L, W, H, zf=0.30, front_top=0.50 * H, belt=0.65 * H, hood_x=0.22 * L,
            trunk_x=-0.35 * L, gh_bottom=(-0.34 * L, 0.21 * L), gh_top=(-0.24 * L, 0.0),
            gh_w=(0.46 * W, 0.38 * W), windows=[(0.06, 0.47), (0.52, 0.93)],
            wheel_x=(-0.31 * L, 0.31 * L), r=0.32,
            rear_windows=[(0.05, 0.95, 0.08, 0.92)])
    elif cls == "van":
        faces, n_low, verts, hull = _car_like(
            L, W, H, zf=0.32, front_top=0.42 * H, belt=0.50 * H, hood_x=h2 - 0.14 * L,
            trunk_x=-h2, gh_bottom=(-h2, h2 - 0.15 * L), gh_top=(-h2, h2 - 0.30 * L),
            gh_w=(0.49 * W, 0.47 * W), windows=[(0.80, 0.97)],
            wheel_x=(-0.31 * L, 0.33 * L), r=0.34,
            rear_windows=[(0.07, 0.47, 0.35, 0.85), (0.53, 0.93, 0.35, 0.85)])
    else:
        n_win = max(2, int(round(L / 1.3)))
        edges = np.linspace(0.02, 0.86, n_win + 1)
        wins = [(a + 0.006, b - 0.006) for a, b in zip(edges[:-1], edges[1:])] + [(0.90, 0.985)]
        faces, n_low, verts, hull = _car_like(
            L, W, H, zf=0.35, front_top=0.40 * H, belt=0.40 * H, hood_x=h2 - 0.01 * L,
            trunk_x=-h2 + 0.01 * L, gh_bottom=(-h2, h2), gh_top=(-h2 + 0.02, h2 - 0.04),
            gh_w=(0.5 * W, 0.49 * W), windows=wins,
            wheel_x=(-h2 + 3.0, h2 - 2.6), r=0.5,
            rear_windows=[(0.1, 0.9, 0.45, 0.9)])
    return {"faces": faces, "n_low": n_low, "verts": verts, "dims": dims, "hull_pts": hull}


def block_model(cls: str, dims) -> dict:
    """Local-frame model (x forward, y left, z up, m) of a vehicle as two boxes (``scene``
    ``vehicle_model: blocks``): solids with face kinds, wheel and lamp polygons, and all
    vertices."""
    L, W, H = dims
    h2, w2 = L / 2, W / 2
    if cls == "car":
        zb = 0.85
        solids = [(_solid((-h2, h2), w2, 0.28, (-h2 + 0.05, h2 - 0.1), w2 - 0.02, zb),
                   {"top": "body", "front": "body", "back": "body", "right": "body", "left": "body"}),
                  (_solid((-0.36 * L, 0.16 * L), 0.46 * W, zb, (-0.28 * L, 0.02 * L), 0.40 * W, H),
                   {"top": "roof", "front": "glass", "back": "glass", "right": "glass",
                    "left": "glass"})]
        wx, r = 0.31 * L, 0.32
    elif cls == "van":
        zb = 1.05
        solids = [(_solid((-h2, h2), w2, 0.30, (-h2, h2 - 0.05), w2, zb),
                   {k: "body" for k in _FACE_NAMES}),
                  (_solid((-h2, 0.32 * L), 0.49 * W, zb, (-h2, 0.22 * L), 0.47 * W, H),
                   {"top": "roof", "front": "glass", "back": "body", "right": "body",
                    "left": "body"})]
        wx, r = 0.33 * L, 0.34
    else:
        zb = 1.1
        solids = [(_solid((-h2, h2), w2, 0.35, (-h2, h2), w2, zb),
                   {k: "body" for k in _FACE_NAMES}),
                  (_solid((-h2, h2), w2, zb, (-h2 + 0.05, h2 - 0.05), 0.98 * w2, H),
                   {"top": "roof", "front": "glass", "back": "glass", "right": "glass",
                    "left": "glass"})]
        wx, r = 0.36 * L, 0.5
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    wheels = []
    for side in (-1, 1):
        for cx in (-wx, wx):
            wheels.append((side, np.column_stack([cx + r * np.cos(ang),
                                                  np.full(8, side * (w2 + 0.01)),
                                                  r + r * np.sin(ang)])))
    faces = []
    for verts, kinds in solids:
        c = verts.mean(0)
        for fi, name in zip(_FACES, _FACE_NAMES):
            P = verts[list(fi)]
            nrm = np.cross(P[1] - P[0], P[2] - P[0])
            if np.linalg.norm(nrm) < 1e-12:
                nrm = np.cross(P[2] - P[0], P[3] - P[0])
            nrm /= np.linalg.norm(nrm)
            if np.dot(nrm, P.mean(0) - c) < 0:
                nrm = -nrm
            faces.append({"P": P, "n": nrm, "c": P.mean(0), "kind": kinds[name]})
    # lamps on the front (+x) and back (-x) faces of the lower body
    z0, z1 = solids[0][0][0, 2], solids[0][0][4, 2]
    zl0, zl1 = z0 + 0.55 * (z1 - z0), z0 + 0.85 * (z1 - z0)
    lamps = []
    for sx, col in ((1, (215, 235, 245)), (-1, (30, 30, 190))):
        xf = sx * (h2 + 0.01)
        for sy in (-1, 1):
            ya, yb = sy * 0.62 * w2, sy * 0.9 * w2
            lamps.append((sx, col, np.array([[xf, ya, zl0], [xf, yb, zl0], [xf, yb, zl1],
                                             [xf, ya, zl1]])))
    allv = np.vstack([s[0] for s in solids] + [w[1] for w in wheels])
    return {"faces": faces, "wheels": wheels, "lamps": lamps, "verts": allv, "dims": dims,
            "hull_pts": np.vstack([s[0] for s in solids])}


def vehicle_model(cls: str, dims, style: str) -> dict:
    """Local-frame model of a vehicle in the scene's ``vehicle_model`` style: ``blocks``
    (:func:`block_model`) or ``detailed`` (:func:`detailed_model`)."""
    return detailed_model(cls, dims) if style == "detailed" else block_model(cls, dims)


def _shade_block(color, n_world, kind) -> tuple:
    lam = max(0.0, float(np.dot(n_world, SUN)))
    if kind == "glass":
        base = np.array(GLASS, float)
        k = 0.55 + 0.45 * lam
    elif kind == "roof":
        base = np.array(color, float)
        k = 0.5 + 0.55 * lam
    else:
        base = np.array(color, float)
        k = 0.38 + 0.62 * lam
    return tuple(int(c) for c in np.clip(base * k, 0, 255))


def _shade(color, n_world, kind) -> tuple:
    """Colour (BGR) of a face of material ``kind`` with world normal ``n_world``: Lambert
    under the sun plus sky light on faces turned up; glass mirrors the sky."""
    lam = max(0.0, float(np.dot(n_world, SUN)))
    sky = max(0.0, float(n_world[2]))
    if kind == "glass":
        m = 0.45 * sky
        base = (1 - m) * np.array(GLASS, float) + m * np.array(SKY_REFLECTION, float)
        k = 0.7 + 0.3 * lam
    elif kind in ("body", "roof"):
        base = np.array(color, float)
        k = 0.34 + 0.2 * sky + 0.5 * lam
    elif kind.startswith("lamp"):
        base = np.array(MATERIALS[kind], float)
        k = 0.85 + 0.15 * lam
    else:
        base = np.array(MATERIALS.get(kind, MATERIALS["trim"]), float)
        k = 0.45 + 0.55 * lam
    return tuple(int(c) for c in np.clip(base * k, 0, 255))


class Renderer:
    """Static background and per-frame compositing for one scene.

    Parameters
    ----------
    spec : dict
        Validated scene spec.
    camera : lib.camera.PinholeCamera
    road : Road
    markers : (M, 2) ndarray
        Calibration-marker centres, m (drawn as white squares with a black cross).
    """

    def __init__(self, spec: dict, camera: PinholeCamera, road: Road, markers: np.ndarray):
        self.spec = spec
        self.cam = camera
        self.road = road
        self.markers = markers
        self.w, self.h = camera.image_size
        self.C = camera.center
        self._models: dict = {}
        self.style = spec["vehicle_model"]
        seed = spec["seed"]
        self.trees = self._tree_geometry(spec["occluders"])
        self.bg = self._background(np.random.default_rng([seed, 3]))
        self.idbuf = np.zeros((self.h, self.w), np.uint8)
        sig = spec["noise"]["sensor_sigma"]
        self.pad = 48
        if sig > 0:
            rng = np.random.default_rng([seed, 4])
            nz = rng.normal(0.0, sig, (self.h + self.pad, self.w + self.pad, 3)).astype(np.float32)
            self.npos = np.clip(np.rint(nz), 0, 255).astype(np.uint8)
            self.nneg = np.clip(np.rint(-nz), 0, 255).astype(np.uint8)
        else:
            self.npos = None
        self.noise_rng = np.random.default_rng([seed, 5])
        self.maps = camera.undistort_maps() if camera.k1 else None
        self.blur = spec["noise"]["blur_px"]

    # -- static scene ----------------------------------------------------------------------
    def _tree_geometry(self, occluders):
        trees = []
        for o in occluders:
            R, Ht = o["radius_m"], o["height_m"]
            zc = max(Ht - R, R * 0.6)
            trees.append({"x": o["x"], "y": o["y"], "R": R, "zc": zc,
                          "rt": o["trunk_radius_m"],
                          "dist": float(np.linalg.norm(self.C - np.array([o["x"], o["y"], zc])))})
        return trees

    def _sphere_outline(self, c, R, n=32):
        """Image outline of a sphere (centre c, radius R) as a polygon (undistorted px)."""
        v = c - self.C
        dist = np.linalg.norm(v)
        v = v / dist
        a = np.cross(v, [0, 0, 1.0])
        if np.linalg.norm(a) < 1e-6:
            a = np.array([1.0, 0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(v, a)
        # silhouette circle: tangent cone of half-angle asin(R/dist)
        if dist <= R * 1.05:
            return None
        rr = R * math.sqrt(dist ** 2 - R ** 2) / dist
        cc = self.C + v * (dist - R * R / dist)
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        P = cc + rr * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
        return world_poly_to_image(self.cam, P)

    def _draw_tree(self, img, tr, value=None):
        """Draw a tree (trunk + crown); ``value`` draws a flat mask value instead."""
        cam = self.cam
        x, y, R, zc, rt = tr["x"], tr["y"], tr["R"], tr["zc"], tr["rt"]
        # trunk: quad facing the camera
        v = np.array([x, y]) - self.C[:2]
        perp = np.array([-v[1], v[0]]) / (np.linalg.norm(v) + 1e-9) * rt
        P = np.array([[x - perp[0], y - perp[1], 0], [x + perp[0], y + perp[1], 0],
                      [x + perp[0], y + perp[1], zc], [x - perp[0], y - perp[1], zc]])
        uv = world_poly_to_image(cam, P)
        if uv is not None:
            cv2.fillPoly(img, [_to_draw(uv)], value if value is not None else (40, 60, 85),
                         cv2.LINE_8 if value is not None else cv2.LINE_AA, SHIFT)
        c = np.array([x, y, zc])
        uv = self._sphere_outline(c, R)
        if uv is not None:
            if value is not None:
                cv2.fillPoly(img, [_to_draw(uv)], value, cv2.LINE_8, SHIFT)
                return
            cv2.fillPoly(img, [_to_draw(uv)], (35, 85, 45), cv2.LINE_AA, SHIFT)
            for k, (dx, col) in enumerate([(0.35, (45, 110, 60)), (0.6, (60, 135, 80))]):
                cs = c + SUN * R * dx
                uv2 = self._sphere_outline(cs, R * (1 - dx * 0.75))
                if uv2 is not None:
                    cv2.fillPoly(img, [_to_draw(uv2)], col, cv2.LINE_AA, SHIFT)

    def _background(self, rng) -> np.ndarray:
        w, h = self.w, self.h
        cam, road = self.cam, self.road
        img = np.empty((h, w, 3), np.uint8)
        grad = np.linspace(0, 1, h)[:, None]
        sky = (np.array([235, 215, 185]) * (1 - grad) + np.array([250, 240, 225]) * grad)
        img[:] = sky[:, None, :].astype(np.uint8)
        FAR = 3000.0
        fill_world(img, cam, rect(-FAR, FAR, -FAR, FAR), GRASS)
        L, half, sw = road.length, road.half, road.sidewalk
        EXT = FAR
        fill_world(img, cam, rect(-EXT, EXT, -half - sw, half + sw), SIDEWALK)
        if road.cross_x is not None:
            cx, ch = road.cross_x, road.cross_half
            fill_world(img, cam, rect(cx - ch - sw, cx + ch + sw, -EXT, EXT), SIDEWALK)
        fill_world(img, cam, rect(-EXT, EXT, -half, half), ASPHALT)
        if road.cross_x is not None:
            fill_world(img, cam, rect(cx - ch, cx + ch, -EXT, EXT), ASPHALT)
        self._markings(img)
        # markers: white square 0.6 m with a black cross through the centre
        for (x, y) in self.markers:
            fill_world(img, cam, rect(x - 0.3, x + 0.3, y - 0.3, y + 0.3), (245, 245, 245))
            fill_world(img, cam, rect(x - 0.3, x + 0.3, y - 0.035, y + 0.035), (20, 20, 20))
            fill_world(img, cam, rect(x - 0.035, x + 0.035, y - 0.3, y + 0.3), (20, 20, 20))
        # low-frequency texture (static)
        tex = rng.normal(0, 1, (max(2, h // 6), max(2, w // 6))).astype(np.float32)
        tex = cv2.GaussianBlur(tex, (0, 0), 1.5)
        tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_LINEAR)
        tex = 1.0 + 0.05 * tex / (tex.std() + 1e-9)
        img = np.clip(img.astype(np.float32) * tex[:, :, None], 0, 255).astype(np.uint8)
        # tree shadows on the ground
        for tr in self.trees:
            c = np.array([tr["x"], tr["y"], tr["zc"]])
            g = c - SUN * (c[2] / SUN[2])
            ang = np.linspace(0, 2 * np.pi, 32, endpoint=False)
            sdir = SUN[:2] / np.linalg.norm(SUN[:2])
            stretch = 1.0 / SUN[2]
            P = [g[:2] + tr["R"] * (math.cos(a) * sdir * stretch
                                    + math.sin(a) * np.array([-sdir[1], sdir[0]])) for a in ang]
            uv = world_poly_to_image(cam, np.column_stack([np.array(P), np.zeros(len(P))]))
            if uv is not None:
                m = np.zeros((h, w), np.uint8)
                cv2.fillPoly(m, [_to_draw(uv)], 255, cv2.LINE_AA, SHIFT)
                f = (1.0 - 0.45 * m.astype(np.float32) / 255.0)[:, :, None]
                img = (img.astype(np.float32) * f).astype(np.uint8)
        # trees, far first; remember sprites for re-pasting over vehicles
        for tr in sorted(self.trees, key=lambda t: -t["dist"]):
            self._draw_tree(img, tr)
        for tr in self.trees:
            m = np.zeros((h, w), np.uint8)
            self._draw_tree(m, tr, value=255)
            ys, xs = np.nonzero(m)
            if len(xs) == 0:
                tr["bbox"] = None
                continue
            x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
            tr["bbox"] = (x0, y0, x1, y1)
            tr["mask"] = m[y0:y1, x0:x1] > 0
            tr["sprite"] = img[y0:y1, x0:x1].copy()
        return img

    def _markings(self, img):
        cam, road = self.cam, self.road
        L, half, n, w = road.length, road.half, road.n, road.w
        EXT = 3000.0
        gaps = []  # x-intervals without longitudinal markings
        zx = road.cfg["zebra_x_m"]
        if zx is not None:
            gaps.append((zx - 2.2, zx + 2.2))
        if road.cross_x is not None:
            gaps.append((road.cross_x - road.cross_half - 0.2, road.cross_x + road.cross_half + 0.2))

        def spans(x0, x1):
            cuts = sorted(g for g in gaps if g[1] > x0 and g[0] < x1)
            out, a = [], x0
            for g0, g1 in cuts:
                if g0 > a:
                    out.append((a, g0))
                a = max(a, g1)
            if a < x1:
                out.append((a, x1))
            return out

        lw = 0.15
        for x0, x1 in spans(-EXT, EXT):
            for ye in (-half + 0.2, half - 0.2):  # edge lines
                fill_world(img, cam, rect(x0, x1, ye - lw / 2, ye + lw / 2), PAINT)
            for yc in (-0.12, 0.12):  # double centre line
                fill_world(img, cam, rect(x0, x1, yc - 0.06, yc + 0.06), PAINT)
        for k in range(1, n):  # dashed lane dividers, 3 m dash / 6 m gap
            for ys in (-k * w, k * w):
                for xd in np.arange(-L / 2 - 300, L / 2 + 300, 9.0):
                    for a, b in spans(xd, xd + 3.0):
                        fill_world(img, cam, rect(a, b, ys - lw / 2, ys + lw / 2), PAINT)
        if zx is not None:
            yk = -half + 0.25
            while yk + 0.5 <= half - 0.2:
                fill_world(img, cam, rect(zx - 2.0, zx + 2.0, yk, yk + 0.5), PAINT)
                yk += 1.0
        sx = road.cfg["stop_line_x_m"]
        if sx is not None:
            fill_world(img, cam, rect(sx - 0.25, sx + 0.25, -half + 0.2, -0.2), PAINT)
        if road.cross_x is not None:
            cx, ch = road.cross_x, road.cross_half
            for y0, y1 in ((-EXT, -half - road.sidewalk), (half + road.sidewalk, EXT)):
                for xe in (cx - ch + 0.2, cx + ch - 0.2):
                    fill_world(img, cam, rect(xe - lw / 2, xe + lw / 2, y0, y1), PAINT)
                fill_world(img, cam, rect(cx - 0.06, cx + 0.06, y0, y1), PAINT)

    def static_mask(self) -> np.ndarray:
        """Boolean (h, w) image of the static occluders (trees)."""
        m = np.zeros((self.h, self.w), np.uint8)
        for tr in self.trees:
            self._draw_tree(m, tr, value=255)
        return m > 0

    # -- vehicles --------------------------------------------------------------------------
    def model(self, veh: Vehicle) -> dict:
        key = (veh.cls, veh.dims)
        if key not in self._models:
            self._models[key] = vehicle_model(veh.cls, veh.dims, self.style)
        return self._models[key]

    def _vehicle_geometry(self, veh: Vehicle, x, y, hd):
        """World transform pieces of one vehicle at one instant."""
        mdl = self.model(veh)
        c, s = math.cos(hd), math.sin(hd)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        T = np.array([x, y, 0.0])
        return mdl, Rz, T

    def vehicle_polys(self, veh: Vehicle, x, y, hd):
        """Image polygons (undistorted px) of one vehicle, in drawing order, with colours;
        plus the projected vertex cloud (undistorted and distorted) and the shadow polygon."""
        mdl, Rz, T = self._vehicle_geometry(veh, x, y, hd)
        cam = self.cam
        Cl = Rz.T @ (self.C - T)  # camera centre in the vehicle frame
        polys = []
        Rc = cam.R @ Rz
        tc = cam.R @ T + cam.t

        def to_img(Pl):
            Xc = Pl @ Rc.T + tc
            if (Xc[:, 2] < NEAR).any():
                Xc = clip_near(Xc)
                if len(Xc) < 3:
                    return None
            return cam.camera_to_pixels(Xc)

        if "decals" not in mdl["faces"][0]:
            faces = mdl["faces"]
            n_body = 5
            for k, f in enumerate(faces):
                if k == n_body:  # wheels and lamps after the lower body, before the cabin
                    for side, Pw in mdl["wheels"]:
                        if side * Cl[1] > veh.dims[1] / 2:
                            uv = to_img(Pw)
                            if uv is not None:
                                polys.append((uv, TYRE))
                    for sx, col, Pl in mdl["lamps"]:
                        if sx * Cl[0] > veh.dims[0] / 2:
                            uv = to_img(Pl)
                            if uv is not None:
                                polys.append((uv, col))
                if np.dot(f["n"], Cl - f["c"]) <= 0:
                    continue
                uv = to_img(f["P"])
                if uv is not None:
                    polys.append((uv, _shade_block(veh.color, Rz @ f["n"], f["kind"])))
        else:
            # lower body, then glasshouse (two convex solids, the second on top of the first, so
            # back-face culling and this order paint a view from above correctly); each visible
            # face is followed by its decals
            for f in mdl["faces"]:
                if np.dot(f["n"], Cl - f["c"]) <= 0:
                    continue
                uv = to_img(f["P"])
                if uv is None:
                    continue
                nw = Rz @ f["n"]
                polys.append((uv, _shade(veh.color, nw, f["kind"])))
                for P, kind in f["decals"]:
                    uv = to_img(P)
                    if uv is not None:
                        polys.append((uv, _shade(veh.color, nw, kind)))
        Xc = mdl["verts"] @ Rc.T + tc
        ok = Xc[:, 2] >= NEAR
        # shadow: hull vertices projected along the sun onto the ground
        Pw = mdl["hull_pts"] @ Rz.T + T
        G = Pw - SUN[None, :] * (Pw[:, 2:3] / SUN[2])
        G = np.vstack([G, Pw[Pw[:, 2] < 0.5] * np.array([1, 1, 0])])
        Gc = cam.to_camera(G)
        sh = None
        if (Gc[:, 2] >= NEAR).all():
            sh = cam.camera_to_pixels(Gc)
        return polys, Xc, ok, sh

    # -- frame -----------------------------------------------------------------------------
    def render(self, states: list[tuple[Vehicle, float, float, float]], want_truth=True):
        """Render one frame.

        Parameters
        ----------
        states : list of (vehicle, x, y, heading)
            Vehicles present at this instant.

        Returns
        -------
        frame : (h, w, 3) uint8 BGR
        truth : list of dict
            Per vehicle: ``vid, x1, y1, x2, y2, visibility`` (pixels, clipped), or None
            entries for vehicles not in the image.
        """
        frame = self.bg.copy()
        items = self._depth_order(states)
        geo = self._draw_shadows(frame, states)
        rois, count0, drawn, pasted = self._paint(frame, items, geo)
        truth = self._visibility(states, rois, count0)
        idb = self.idbuf
        for i in drawn:
            x0, y0, x1, y1 = rois[i]
            idb[y0:y1, x0:x1] = 0
        for bx0, by0, bx1, by1 in pasted:
            idb[by0:by1, bx0:bx1] = 0
        return self.post(frame), self._truth_boxes(states, geo, truth)

    def _depth_order(self, states) -> list[tuple[float, str, int]]:
        """Vehicles (``"v"``, index into ``states``) and trees with a sprite (``"t"``, index
        into ``self.trees``) as ``(distance from the camera m, kind, index)``, farthest first."""
        items = []
        for i, (veh, x, y, hd) in enumerate(states):
            d = float(np.linalg.norm(self.C - np.array([x, y, veh.dims[2] / 2])))
            items.append((d, "v", i))
        for j, tr in enumerate(self.trees):
            if tr.get("bbox") is not None:
                items.append((tr["dist"], "t", j))
        items.sort(key=lambda it: -it[0])
        return items

    def _draw_shadows(self, frame: np.ndarray, states) -> list:
        """Darken the ground under each vehicle's cast shadow (the ground layer, before any
        vehicle); returns each vehicle's :meth:`vehicle_polys`."""
        w, h = self.w, self.h
        geo = [None] * len(states)
        for i, (veh, x, y, hd) in enumerate(states):
            g = self.vehicle_polys(veh, x, y, hd)
            geo[i] = g
            sh = g[3]
            if sh is None:
                continue
            hull = cv2.convexHull(sh.astype(np.float32)).reshape(-1, 2)
            bx0, by0 = np.floor(hull.min(0)).astype(int)
            bx1, by1 = np.ceil(hull.max(0)).astype(int) + 1
            bx0, by0, bx1, by1 = max(bx0, 0), max(by0, 0), min(bx1, w), min(by1, h)
            if bx1 <= bx0 or by1 <= by0:
                continue
            m = np.zeros((by1 - by0, bx1 - bx0), np.uint8)
            cv2.fillPoly(m, [_to_draw(hull - [bx0, by0])], 1, cv2.LINE_8, SHIFT)
            roi = frame[by0:by1, bx0:bx1]
            sel = m.astype(bool)
            roi[sel] = (roi[sel] * SHADOW).astype(np.uint8)
        return geo

    def _paint(self, frame: np.ndarray, items, geo):
        """Painter's algorithm: vehicles and the trees in front of drawn vehicles, farthest
        first, into ``frame`` and the id buffer (vehicle ``i`` as ``i + 1``, trees 255).

        Returns
        -------
        rois, count0, drawn, pasted
            Per vehicle its clipped image box (x0, y0, x1, y1) px or None and its pixel count
            when drawn; the indices of the drawn vehicles; the boxes of the pasted trees.
        """
        w, h = self.w, self.h
        idb = self.idbuf
        n = len(geo)
        rois = [None] * n
        count0 = [0] * n
        drawn: list[int] = []
        pasted = []
        for d, kind, i in items:
            if kind == "v":
                polys = geo[i][0]
                if not polys:
                    continue
                allp = np.vstack([p for p, _ in polys])
                x0, y0 = np.floor(allp.min(0)).astype(int)
                x1, y1 = np.ceil(allp.max(0)).astype(int) + 1
                x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
                if x1 <= x0 or y1 <= y0:
                    continue
                for uv, col in polys:
                    pts = _to_draw(uv)
                    cv2.fillConvexPoly(frame, pts, col, cv2.LINE_8, SHIFT)
                    cv2.fillConvexPoly(idb, pts, i + 1, cv2.LINE_8, SHIFT)
                rois[i] = (x0, y0, x1, y1)
                count0[i] = int(np.count_nonzero(idb[y0:y1, x0:x1] == i + 1))
                drawn.append(i)
            else:
                tr = self.trees[i]
                bx0, by0, bx1, by1 = tr["bbox"]
                if any(rois[k] is not None and rois[k][0] < bx1 and bx0 < rois[k][2]
                       and rois[k][1] < by1 and by0 < rois[k][3] for k in drawn):
                    m = tr["mask"]
                    frame[by0:by1, bx0:bx1][m] = tr["sprite"][m]
                    idb[by0:by1, bx0:bx1][m] = 255
                    pasted.append(tr["bbox"])
        return rois, count0, drawn, pasted

    def _visibility(self, states, rois, count0) -> list:
        """Per vehicle the share of its drawn pixels still its own after the nearer vehicles
        and trees (``{"visibility"}``), ``{"box", "visibility": 0}`` when it was drawn but
        fully covered, or None when it was not drawn."""
        idb = self.idbuf
        truth = []
        for i, (veh, x, y, hd) in enumerate(states):
            if rois[i] is None or count0[i] == 0:
                truth.append(None if rois[i] is None else
                             {"box": rois[i], "visibility": 0.0})
                continue
            x0, y0, x1, y1 = rois[i]
            c1 = int(np.count_nonzero(idb[y0:y1, x0:x1] == i + 1))
            truth.append({"visibility": c1 / count0[i]})
        return truth

    def _truth_boxes(self, states, geo, truth) -> list:
        """Truth boxes from the 3-D vertex cloud (distorted projection), clipped to the image,
        with the visibility times the share of the silhouette inside the image."""
        w, h = self.w, self.h
        out = []
        for i, (veh, x, y, hd) in enumerate(states):
            polys, Xc, ok, _ = geo[i]
            if not polys or truth[i] is None:
                out.append(None)
                continue
            allp = np.vstack([p for p, _ in polys])
            hull = cv2.convexHull(allp.astype(np.float32))
            area = float(cv2.contourArea(hull))
            img_rect = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
            inter, _ = cv2.intersectConvexConvex(hull, img_rect)
            frac_in = float(inter) / area if area > 0 else 0.0
            if self.cam.k1:
                pts = self.cam.camera_to_distorted_pixels(Xc[ok])
                if len(pts) == 0:
                    out.append(None)
                    continue
            else:
                pts = allp
            bx1, by1 = pts.min(0)
            bx2, by2 = pts.max(0)
            bx1, bx2 = float(np.clip(bx1, 0, w)), float(np.clip(bx2, 0, w))
            by1, by2 = float(np.clip(by1, 0, h)), float(np.clip(by2, 0, h))
            if bx2 - bx1 <= 0 or by2 - by1 <= 0:
                out.append(None)
                continue
            frac_in = 1.0 if frac_in > 1 - 1e-6 else frac_in
            vis = truth[i]["visibility"] * frac_in
            out.append({"vid": veh.vid, "x1": bx1, "y1": by1, "x2": bx2, "y2": by2,
                        "visibility": float(np.clip(vis, 0, 1))})
        return out

    def post(self, frame: np.ndarray) -> np.ndarray:
        """Distortion, blur and sensor noise (in place where possible)."""
        if self.maps is not None:
            frame = cv2.remap(frame, self.maps[0], self.maps[1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        if self.blur > 0:
            frame = cv2.GaussianBlur(frame, (0, 0), self.blur)
        if self.npos is not None:
            oy, ox = self.noise_rng.integers(0, self.pad, 2)
            cv2.add(frame, self.npos[oy:oy + self.h, ox:ox + self.w], dst=frame)
            cv2.subtract(frame, self.nneg[oy:oy + self.h, ox:ox + self.w], dst=frame)
        return frame
