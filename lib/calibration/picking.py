"""Picking control points by hand (notebook 01): where picked points are saved, point tables
from clicked rows, validated saving, CSV templates to fill in, a printable pick sheet, and the
interactive clicking UI (:class:`PointPicker`).

:class:`PointPicker` shows a frame in an interactive Matplotlib figure (``ipympl``): a left
click adds a point at the clicked pixel (u, v), a right click removes the nearest one; a table
of text boxes takes each point's id and world coordinates (``xy`` metres, ``latlon`` degrees
with ``h`` metres, or ``en`` metres in the calibration CRS). *Validate* checks the table as the
calibration stage would (:func:`validate_points`); *Save* writes a ``points.csv``
(:func:`save_points`, which refuses ``data/raw`` unless ``allow_raw``). Nothing is written
before *Save*.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from .. import paths, provenance
from .errors import CalibrationError
from .params import section
from .points import validate_points


POINT_COLUMNS = {"xy": ["point_id", "u", "v", "x", "y"],
                 "latlon": ["point_id", "u", "v", "lat", "lon", "h"],
                 "en": ["point_id", "u", "v", "e", "n"]}


def _guard_target(path: Path, overwrite: bool, allow_raw: bool) -> None:
    """Raise :class:`CalibrationError` for a target under ``data/raw`` (unless ``allow_raw``)
    or an existing file (unless ``overwrite``)."""
    try:
        raw = paths.data_dir().resolve() / "raw"
        inside_raw = raw in path.resolve().parents
    except OSError:
        inside_raw = False
    if inside_raw and not allow_raw:
        raise CalibrationError(f"{path}: refusing to write under data/raw (raw inputs are "
                               "immutable); choose another target (calibration.pick_output) or "
                               "pass allow_raw=True explicitly")
    if path.exists() and not overwrite:
        raise CalibrationError(f"{path}: exists; pass overwrite=True to replace it")


def picked_points_path(crossing: str, params: Mapping | None = None) -> Path:
    """Where notebook 01 saves its points (``calibration.pick_output`` or
    ``data/interim/<crossing>/points.picked.csv``)."""
    p = section(params)["pick_output"]
    return paths.resolve(p) if p else paths.interim_dir(crossing) / "points.picked.csv"


def points_frame(rows: Iterable[Mapping], world: str = "xy") -> pd.DataFrame:
    """Control-point table from rows of dicts (clicked ``u,v`` plus typed world values);
    missing values become empty cells."""
    cols = POINT_COLUMNS.get(world, POINT_COLUMNS["xy"])
    df = pd.DataFrame(list(rows))
    for c in cols:
        if c not in df:
            df[c] = np.nan
    extra = [c for c in df.columns if c not in cols]
    return df[cols + extra]


def save_points(df: pd.DataFrame, path: str | os.PathLike, params: Mapping | None = None,
                overwrite: bool = False, allow_raw: bool = False, validate: bool = True
                ) -> Path:
    """Validate and write a control-point table (CSV, atomically).

    Refuses to write under ``data/raw`` unless ``allow_raw`` and to replace an existing file
    unless ``overwrite``; with ``validate`` (default) the table must pass
    :func:`validate_points` (so a saved file is always loadable), and nothing is written
    otherwise. Returns the path.
    """
    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    df = df.copy()
    df.columns = [str(c).strip().lower() for c in df.columns]
    if validate:
        validate_points(df, params, source=p)
    keep = [c for c in ("point_id", "u", "v", "x", "y", "lat", "lon", "h", "e", "n")
            if c in df.columns]
    df = df[keep].copy()
    for c in keep[1:]:
        df[c] = pd.to_numeric(df[c], errors="coerce")
    # 12 significant digits: 1e-7 deg of latitude and 0.1 mm of S-JTSK coordinates survive
    return provenance.write_csv(p, df, float_format="%.12g")


def write_points_template(path: str | os.PathLike, uv: np.ndarray | None = None,
                          world: str = "xy", n: int = 8, overwrite: bool = False,
                          allow_raw: bool = False, ids: Sequence[str] | None = None) -> Path:
    """Write a CSV template to fill in: ``point_id,u,v`` (given or empty) plus empty world
    columns of ``world`` (xy, latlon or en). Loading it before it is filled gives an error
    listing the empty cells."""
    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    if uv is not None:
        uv = np.asarray(uv, float).reshape(-1, 2)
        n = len(uv)
    ids = list(ids) if ids is not None else [f"P{i + 1}" for i in range(n)]
    rows = [{"point_id": ids[i], "u": None if uv is None else round(float(uv[i, 0]), 2),
             "v": None if uv is None else round(float(uv[i, 1]), 2)} for i in range(n)]
    return provenance.write_csv(p, points_frame(rows, world))


def export_pick_sheet(frame: np.ndarray, path: str | os.PathLike, grid_px: int = 50,
                      points: pd.DataFrame | None = None, dpi: int = 100) -> Path:
    """Headless fallback of point picking: save the frame as PNG at native resolution with a
    labelled pixel grid every ``grid_px`` px (and existing points, if given), so a user can
    read ``u,v`` off an image viewer and fill in the CSV template."""
    from matplotlib.figure import Figure   # no pyplot: leaves the session's backend alone

    h, w = frame.shape[:2]
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(frame, extent=(0, w, h, 0), interpolation="nearest")
    for u in range(0, w + 1, grid_px):
        ax.axvline(u, color="yellow", lw=0.4, alpha=0.6)
        ax.text(u + 2, 10, str(u), color="yellow", fontsize=6)
    for v in range(0, h + 1, grid_px):
        ax.axhline(v, color="yellow", lw=0.4, alpha=0.6)
        ax.text(2, v - 2, str(v), color="yellow", fontsize=6)
    if points is not None and len(points):
        ax.plot(points["u"], points["v"], "r+", ms=10)
        for _, r in points.iterrows():
            ax.text(r["u"] + 4, r["v"] - 4, str(r["point_id"]), color="red", fontsize=7)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    return provenance.save_figure(fig, path, dpi=dpi, tight=False)


def _on_image(event, ax, fig) -> bool:
    """Whether a Matplotlib mouse event is a click on the image ``ax`` (not outside it, and
    not while the toolbar's zoom or pan mode is active)."""
    if event.inaxes is not ax or event.xdata is None:
        return False
    return not getattr(fig.canvas.toolbar, "mode", "")


class PointPicker:
    """Interactive control-point table over one frame.

    Parameters
    ----------
    frame : ndarray (H, W, 3) uint8
        RGB frame to click on.
    world : {"xy", "latlon", "en"}
        Which world columns the table asks for.
    params : mapping
        The crossing's params (the ``calibration`` section is used to validate).
    target : path
        Where *Save* writes.
    existing : DataFrame, optional
        Points to start from (e.g. the crossing's current ``points.csv``, read only).
    overwrite, allow_raw : bool
        Initial state of the overwrite box; permission to write under ``data/raw``.
    """

    def __init__(self, frame: np.ndarray, world: str, params: Mapping[str, Any], target: Path,
                 existing: pd.DataFrame | None = None, overwrite: bool = False,
                 allow_raw: bool = False):
        self.frame, self.world, self.params = frame, world, params
        self.target, self.allow_raw, self.overwrite = Path(target), allow_raw, overwrite
        self.world_cols = POINT_COLUMNS[world][3:]
        self.rows: list[dict[str, Any]] = []  # point_id, u, v, world columns (as typed)
        if existing is not None:
            for _, r in existing.iterrows():
                self.rows.append({"point_id": str(r["point_id"]), "u": float(r["u"]),
                                  "v": float(r["v"]),
                                  **{c: ("" if c not in r or pd.isna(r[c]) else str(r[c]))
                                     for c in self.world_cols}})

    # -- table ---------------------------------------------------------------------------
    def table(self) -> pd.DataFrame:
        """The points as a ``points.csv`` table (:func:`lib.calibration.points_frame`)."""
        return points_frame(self.rows, self.world)

    def next_id(self) -> str:
        """The first free id ``P<k>``, k counting from the number of points + 1."""
        used = {r["point_id"] for r in self.rows}
        k = len(self.rows) + 1
        while f"P{k}" in used:
            k += 1
        return f"P{k}"

    def add(self, u: float, v: float) -> None:
        """A new point at pixel (u, v) with empty world coordinates."""
        self.rows.append({"point_id": self.next_id(), "u": float(u), "v": float(v),
                          **{c: "" for c in self.world_cols}})

    def remove_nearest(self, u: float, v: float) -> None:
        """Remove the point nearest to pixel (u, v) (no-op without points)."""
        if self.rows:
            d = [np.hypot(r["u"] - u, r["v"] - v) for r in self.rows]
            self.rows.pop(int(np.argmin(d)))

    def validate(self) -> str:
        """One line: ``OK: n points; world frame ...`` or ``NOT VALID: <reason>``."""
        try:
            pts = validate_points(self.table(), self.params, source="picked points")
            return f"OK: {len(pts)} points; world frame {pts.attrs['world_frame']}"
        except CalibrationError as exc:
            return f"NOT VALID: {exc}"

    def save(self, overwrite: bool) -> str:
        """Write the table to ``target``; one line ``saved <path>`` or ``NOT SAVED: <reason>``."""
        try:
            out = save_points(self.table(), self.target, params=self.params,
                                overwrite=overwrite, allow_raw=self.allow_raw)
            return f"saved {out}"
        except CalibrationError as exc:
            return f"NOT SAVED: {exc}"

    # -- widgets -------------------------------------------------------------------------
    def widget(self):
        """The clicking figure plus the table, Validate / Save buttons and a message area
        (an ``ipywidgets.VBox``; needs ``%matplotlib widget``)."""
        import ipywidgets as W
        import matplotlib.pyplot as plt

        H_img, W_img = self.frame.shape[:2]
        fig, ax = plt.subplots(figsize=(9, 9 * H_img / W_img))
        ax.imshow(self.frame)
        ax.set_xlim(0, W_img)
        ax.set_ylim(H_img, 0)
        ax.set_title("left-click: add point, right-click: remove nearest (toolbar: zoom/pan)")
        marks = ax.plot([], [], "+", color="yellow", ms=14, mew=2)[0]
        labels: list = []
        table_box, msg = W.VBox(), W.Output()
        cell = W.Layout(width="90px")

        def redraw_labels():
            for a, r in zip(labels, self.rows):
                a.set_text(r["point_id"])
            fig.canvas.draw_idle()

        def redraw():
            marks.set_data([r["u"] for r in self.rows], [r["v"] for r in self.rows])
            for a in labels:
                a.remove()
            labels.clear()
            for r in self.rows:
                labels.append(ax.annotate(r["point_id"], (r["u"], r["v"]), xytext=(6, -6),
                                          textcoords="offset points", color="yellow"))
            fig.canvas.draw_idle()
            widgets = [W.HBox([W.Label(c, layout=cell)
                               for c in ["point_id", "u", "v"] + self.world_cols])]
            for r in self.rows:
                pid = W.Text(r["point_id"], layout=cell)
                pid.observe(lambda ch, r=r: r.update(point_id=ch["new"]) or redraw_labels(),
                            "value")
                cells = [pid, W.Label(f"{r['u']:.1f}", layout=cell),
                         W.Label(f"{r['v']:.1f}", layout=cell)]
                for c in self.world_cols:
                    box = W.Text(r.get(c, ""), placeholder=c, layout=cell)
                    box.observe(lambda ch, r=r, c=c: r.update({c: ch["new"]}), "value")
                    cells.append(box)
                widgets.append(W.HBox(cells))
            table_box.children = widgets

        def on_click(event):
            if not _on_image(event, ax, fig):
                return
            if event.button == 1:
                self.add(event.xdata, event.ydata)
            elif event.button == 3:
                self.remove_nearest(event.xdata, event.ydata)
            redraw()

        overwrite_box = W.Checkbox(value=self.overwrite, description="overwrite")

        def say(text):
            with msg:
                msg.clear_output()
                print(text)

        validate_btn = W.Button(description="Validate")
        save_btn = W.Button(description="Save", button_style="primary")
        validate_btn.on_click(lambda _: say(self.validate()))
        save_btn.on_click(lambda _: say(self.save(overwrite_box.value)))
        fig.canvas.mpl_connect("button_press_event", on_click)
        redraw()
        return W.VBox([table_box, W.HBox([validate_btn, save_btn, overwrite_box]),
                       W.Label(f"target: {self.target}"), msg])


# ------------------------------------------------------------------------------------------
# road markings for calibration.source: lines
# ------------------------------------------------------------------------------------------
#: Kinds a click pair can make, and the id prefix of each (``A1``, ``X1``, ``L1``).
SEGMENT_KINDS = {"along": "A", "across": "X", "length": "L"}


def picked_segments_path(crossing: str) -> Path:
    """Where notebook 01 saves clicked road markings: ``data/interim/<crossing>/
    segments.picked.csv`` (copy it to ``data/raw/<crossing>/calibration/segments.csv``, or
    give it to ``python -m lib.crossing new --segments``)."""
    return paths.interim_dir(crossing) / "segments.picked.csv"


def save_segments(df: pd.DataFrame, path: str | os.PathLike, image_size: Sequence[int],
                  overwrite: bool = False, allow_raw: bool = False) -> Path:
    """Validate a segments table (:func:`lib.calibration.lines.validate_segments` against the
    frame size) and write it atomically as CSV; refuses ``data/raw`` unless ``allow_raw`` and
    an existing file unless ``overwrite`` (:class:`CalibrationError`, nothing written)."""
    from .lines import SEGMENT_COLUMNS, validate_segments

    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    validate_segments(df, source=str(p), image_size=image_size)
    cols = list(SEGMENT_COLUMNS) + [c for c in ("sigma_px", "points") if c in df.columns]
    return provenance.write_csv(p, df[cols])


class SegmentPicker:
    """Interactive road-marking table over one frame (``calibration.source: lines``).

    Two clicks make a segment of the kind chosen in the widget: ``along`` / ``across`` (a
    lane line, kerb or stop line: its direction on the road) or ``length`` (two points a
    known distance apart, e.g. the ends of a lane-line dash, with ``length_m`` and its
    ``sigma_m`` and whether it runs ``along`` or ``across`` the road). *Fit* fits the camera
    as the calibration stage would (:func:`lib.calibration.fit_segments`) and draws the 5 m
    road grid over the frame, so a wrong click or a wrong assumed length shows at once (and
    is named with its residual); *Save* writes the table (:func:`save_segments`).

    Parameters
    ----------
    frame : ndarray (H, W, 3) uint8
        RGB frame to click on.
    params : mapping
        The crossing's params (the ``calibration`` section: ``click_sigma_px``, ``lines``).
    target : path
        Where *Save* writes.
    existing : DataFrame, optional
        Segments to start from (a ``segments.csv`` read with
        :func:`lib.calibration.read_segments`; never written back).
    overwrite, allow_raw : bool
        Initial state of the overwrite box; permission to write under ``data/raw``.
    """

    def __init__(self, frame: np.ndarray, params: Mapping[str, Any], target: Path,
                 existing: pd.DataFrame | None = None, overwrite: bool = False,
                 allow_raw: bool = False):
        self.frame, self.params = frame, params
        self.target, self.overwrite, self.allow_raw = Path(target), overwrite, allow_raw
        self.image_size = [int(frame.shape[1]), int(frame.shape[0])]
        self.rows: list[dict[str, Any]] = []
        self.pending: tuple[float, float] | None = None     # first click of a segment
        if existing is not None:
            for r in existing.to_dict("records"):
                row = {k: r.get(k) for k in ("id", "kind", "u1", "v1", "u2", "v2", "length_m",
                                             "sigma_m", "direction")}
                pts = r.get("points")
                if pts:       # a polyline (read_segments gives its clicks as a list)
                    row["points"] = "; ".join(f"{u:g} {v:g}" for u, v in pts)
                if r.get("sigma_px") is not None and np.isfinite(r.get("sigma_px")):
                    row["sigma_px"] = float(r["sigma_px"])
                self.rows.append(row)

    def next_id(self, kind: str) -> str:
        """The first free id of ``kind``: its prefix (:data:`SEGMENT_KINDS`) and a number."""
        pre = SEGMENT_KINDS[kind]
        used = {str(r["id"]) for r in self.rows}
        k = 1 + sum(str(r["kind"]) == kind for r in self.rows)
        while f"{pre}{k}" in used:
            k += 1
        return f"{pre}{k}"

    def click(self, u: float, v: float, kind: str = "along", length_m: float | None = None,
              sigma_m: float | None = None, direction: str = "along") -> dict | None:
        """A click at pixel (u, v): the first of a pair is held, the second makes the segment
        (returned; None after a first click). ``length_m``, ``sigma_m`` (m) and ``direction``
        (``along`` | ``across`` | ``none``) are used by ``kind="length"`` only."""
        if kind not in SEGMENT_KINDS:
            raise ValueError(f"kind must be one of {sorted(SEGMENT_KINDS)}, got {kind!r}")
        if self.pending is None:
            self.pending = (float(u), float(v))
            return None
        (u1, v1), self.pending = self.pending, None
        row = {"id": self.next_id(kind), "kind": kind, "u1": u1, "v1": v1, "u2": float(u),
               "v2": float(v), "length_m": None, "sigma_m": None, "direction": None}
        if kind == "length":
            row.update(length_m=None if length_m is None else float(length_m),
                       sigma_m=None if sigma_m is None else float(sigma_m),
                       direction=direction)
        self.rows.append(row)
        return row

    def remove_nearest(self, u: float, v: float) -> None:
        """Drop a pending first click, else the segment whose midpoint is nearest (u, v)."""
        if self.pending is not None:
            self.pending = None
        elif self.rows:
            d = [np.hypot((r["u1"] + r["u2"]) / 2 - u, (r["v1"] + r["v2"]) / 2 - v)
                 for r in self.rows]
            self.rows.pop(int(np.argmin(d)))

    def table(self) -> pd.DataFrame:
        """The segments as a ``segments.csv`` table (columns of
        :data:`lib.calibration.lines.SEGMENT_COLUMNS`, plus ``sigma_px`` / ``points`` where
        a row has them)."""
        from .lines import SEGMENT_COLUMNS

        cols = list(SEGMENT_COLUMNS) + [c for c in ("sigma_px", "points")
                                        if any(c in r for r in self.rows)]
        return pd.DataFrame([{c: r.get(c) for c in cols} for r in self.rows], columns=cols)

    def fit(self):
        """The camera fitted to the table (:func:`lib.calibration.fit_segments` with the
        crossing's calibration section and this frame's size): a
        :class:`lib.calibration.Calibration`. Raises :class:`CalibrationError` naming the
        row and what is missing."""
        import tempfile

        from .stage import fit_segments

        sec = dict(section(self.params), image_size=self.image_size, n_monte_carlo=0)
        with tempfile.TemporaryDirectory() as tmp:
            f = Path(tmp) / "segments.csv"
            self.table().to_csv(f, index=False)
            try:
                return fit_segments(f, sec)
            except CalibrationError as exc:      # name the table, not the scratch file
                raise CalibrationError(str(exc).replace(str(f), "picked segments")) from None

    def check(self):
        """Fit the table once: ``(message, calibration)``, the message one line ``OK: n
        constraints; f ..., tilt ..., height ...; chi2 / dof`` (with any contradiction
        warning) and the :class:`lib.calibration.Calibration`, or ``NOT VALID: <reason>``
        and None."""
        import warnings

        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                cal = self.fit()
        except (CalibrationError, ValueError) as exc:
            return f"NOT VALID: {exc}", None
        p, ln = cal.lines["params"], cal.lines
        extra = "".join(f"; warning: {w.message}" for w in caught)
        return (f"OK: {len(self.rows)} constraints; f {p['focal_px']:.0f} px, tilt "
                f"{p['tilt_deg']:.1f} deg, height {p['height_m']:.2f} m; chi2 {ln['chi2']:.1f} "
                f"on {ln['dof']} dof{extra}"), cal

    def validate(self) -> str:
        """The message of :meth:`check`."""
        return self.check()[0]

    def save(self, overwrite: bool) -> str:
        """Write the table to ``target``; one line ``saved <path>`` or ``NOT SAVED: <reason>``."""
        try:
            return f"saved {save_segments(self.table(), self.target, self.image_size, overwrite, self.allow_raw)}"
        except (CalibrationError, ValueError) as exc:
            return f"NOT SAVED: {exc}"

    def figure(self, ax, cal=None) -> None:
        """The segments (coloured by kind) on the frame and, with ``cal``, the fitted 5 m
        road grid (:func:`lib.calibration.plots.plot_segments`, :func:`plot_grid`)."""
        from . import plots

        ax.clear()
        if cal is None:
            ax.imshow(self.frame)
            for r in self.rows:
                c = plots.KIND_COLOURS.get(r["kind"], "white")
                ax.plot([r["u1"], r["u2"]], [r["v1"], r["v2"]], "-", color=c, lw=2)
                ax.annotate(str(r["id"]), (r["u1"], r["v1"]), xytext=(5, -5),
                            textcoords="offset points", color=c, fontsize=8)
            ax.set_xlim(0, self.image_size[0])
            ax.set_ylim(self.image_size[1], 0)
        else:
            seg = self.table()
            plots.plot_grid(ax, self.frame, cal, plots.segment_points(cal, seg))
            plots.plot_segments(ax, self.frame, cal, _read_table(seg, self.image_size),
                                note="clicked")
        if self.pending is not None:
            ax.plot([self.pending[0]], [self.pending[1]], "x", color="red", ms=10, mew=2)

    def widget(self):
        """The clicking figure, the kind / length / sigma / direction controls, Fit and Save
        buttons and a message area (an ``ipywidgets.VBox``; needs ``%matplotlib widget``)."""
        import ipywidgets as W
        import matplotlib.pyplot as plt

        H_img, W_img = self.frame.shape[:2]
        fig, ax = plt.subplots(figsize=(9, 9 * H_img / W_img))
        kind = W.Dropdown(options=list(SEGMENT_KINDS), value="along", description="kind")
        length = W.FloatText(value=3.0, description="length m")
        sigma = W.FloatText(value=0.1, description="sigma m")
        direction = W.Dropdown(options=["along", "across", "none"], value="along",
                               description="direction")
        overwrite_box = W.Checkbox(value=self.overwrite, description="overwrite")
        msg = W.Output()

        def say(text):
            with msg:
                msg.clear_output()
                print(text)

        def redraw(cal=None):
            self.figure(ax, cal)
            ax.set_title("two left-clicks: a segment of the chosen kind; right-click: remove "
                         "the nearest (toolbar: zoom/pan)", fontsize=9)
            fig.canvas.draw_idle()

        def on_click(event):
            if not _on_image(event, ax, fig):
                return
            if event.button == 1:
                row = self.click(event.xdata, event.ydata, kind.value, length.value,
                                 sigma.value, direction.value)
                if row is not None:
                    say(f"{row['id']}: {row['kind']} ({row['u1']:.1f}, {row['v1']:.1f}) -> "
                        f"({row['u2']:.1f}, {row['v2']:.1f})")
            elif event.button == 3:
                self.remove_nearest(event.xdata, event.ydata)
            redraw()

        def on_fit(_):
            text, cal = self.check()
            say(text)
            if cal is not None:
                redraw(cal)

        fit_btn = W.Button(description="Fit")
        save_btn = W.Button(description="Save", button_style="primary")
        fit_btn.on_click(on_fit)
        save_btn.on_click(lambda _: say(self.save(overwrite_box.value)))
        fig.canvas.mpl_connect("button_press_event", on_click)
        redraw()
        return W.VBox([W.HBox([kind, direction]), W.HBox([length, sigma]),
                       W.HBox([fit_btn, save_btn, overwrite_box]),
                       W.Label(f"target: {self.target}"), msg])


def _read_table(seg: pd.DataFrame, image_size: Sequence[int]) -> pd.DataFrame:
    """A picker table as :func:`lib.calibration.read_segments` gives it (polylines parsed)."""
    from .lines import validate_segments

    return validate_segments(seg, source="picked segments", image_size=image_size)
