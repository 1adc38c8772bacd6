"""Clicking control points on a video frame in JupyterLab (``notebooks/01-pick-control-points``).

A :class:`PointPicker` shows the frame in an interactive Matplotlib figure (``ipympl``): a left
click adds a point at the clicked pixel (u, v), a right click removes the nearest one; a table
of text boxes takes each point's id and world coordinates (``xy`` metres, ``latlon`` degrees
with ``h`` metres, or ``en`` metres in the calibration CRS). *Validate* checks the table as the
calibration stage would (:func:`lib.calibration.validate_points`); *Save* writes a
``points.csv`` (:func:`lib.calibration.save_points`, which refuses ``data/raw`` unless
``allow_raw``). Nothing is written before *Save*.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd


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
        from . import calibration as C

        self.frame, self.world, self.params = frame, world, params
        self.target, self.allow_raw, self.overwrite = Path(target), allow_raw, overwrite
        self.world_cols = C.POINT_COLUMNS[world][3:]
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
        from . import calibration as C

        return C.points_frame(self.rows, self.world)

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
        from . import calibration as C

        try:
            pts = C.validate_points(self.table(), self.params, source="picked points")
            return f"OK: {len(pts)} points; world frame {pts.attrs['world_frame']}"
        except C.CalibrationError as exc:
            return f"NOT VALID: {exc}"

    def save(self, overwrite: bool) -> str:
        """Write the table to ``target``; one line ``saved <path>`` or ``NOT SAVED: <reason>``."""
        from . import calibration as C

        try:
            out = C.save_points(self.table(), self.target, params=self.params,
                                overwrite=overwrite, allow_raw=self.allow_raw)
            return f"saved {out}"
        except C.CalibrationError as exc:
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
            if event.inaxes is not ax or event.xdata is None:
                return
            if getattr(fig.canvas.toolbar, "mode", ""):
                return  # zoom/pan active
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
