"""Build notebooks 40, 45 and 60 (issue 5) as nbformat-4 JSON without outputs.

    .venv/bin/python notebooks/_build_issue5.py
"""
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent


def nb(cells):
    out = new_notebook()
    out.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    out.metadata["language_info"] = {"name": "python"}
    for c in cells:
        out.cells.append(c)
    return out


def params_cell(src):
    c = new_code_cell(src)
    c.metadata["tags"] = ["parameters"]
    return c


NB40 = nb([
    new_markdown_cell("""# 40 · Trajectories: boxes -> metric distance, speed and acceleration

Turns each track of a clip into kinematics on the road plane, in the order the reference
study found best: **reference point of the box -> projection to the road plane -> smoothing of
positions per gap-free segment -> differentiation -> second smoothing round on speed**
(`lib.trajectory`, `lib.smoothing`). The default smoother is a robust Kalman + RTS smoother
(constant-acceleration model with a heavy-tailed jerk prior, so braking onsets and stops stay
sharp steps); its coarse-to-fine jerk test (`trajectory.rts.robust_window_s`) also frees a step
that the first pass smeared into a ramp far from the camera, where a pixel is decimetres.

**Inputs:** `data/interim/<c>/calibration.json`, `data/interim/<c>/<clip>.tracks.parquet`, the
`trajectory` section of `params/<c>.yaml`.
**Output:** `data/processed/<c>/<clip>.kinematics.parquet` (`track_id, t, frame, segment,
x_raw, y_raw, x, y, s, v, a, heading, matched, split, smoother, smoother_params, ref_point`; SI
units, `a` signed along the direction of travel (held through stops), `split` = position from a
box the tracker split out of a merged blob (measured with `trajectory.split_sigma_px` noise), provenance in the Parquet metadata) and figures in
`data/processed/<c>/figures/`.

**What a reviewer should look at:** the warnings (skipped tracks and segments name the track),
the per-track table (durations, segments, speeds), the bird's-eye plot (raw projected points
vs smoothed path: the smoothed path must follow the points without cutting corners), the
s/v/a curves of the longest tracks, and the reference-point comparison (how far the box
centre and bottom centre project from the estimated footprint centre)."""),
    params_cell('''params_file: str = "params/demo.yaml"   # crossing params file (papermill -f passes its keys too)
crossing: str = "demo"                  # crossing name (taken from the params file)
clip: str = "cam1"                      # clip stem
trajectory: dict = {}                   # overrides of the `trajectory` section (papermill -f injects the file's section)'''),
    new_code_cell('''%matplotlib inline
import json
import warnings
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import Markdown, display

from lib import params as lp, paths, trajectory as T
from lib.provenance import atomic_path

P = lp.for_notebook(params_file, trajectory=trajectory)
crossing = P["crossing"]
TP = T.section(P)
display(Markdown(f"Crossing **{crossing}**, clip **{clip}**; reference point **{TP['ref_point']}**, "
                 f"smoother **{TP['smoother']}** `{json.dumps(T.smoother_params(TP))}`, "
                 f"second pass **{TP['second_pass']}**, gap factor {TP['gap_alpha']}"))'''),
    new_markdown_cell("## Build the kinematics"),
    new_code_cell('''kin, msgs = T.run_clip(crossing, clip, P, params_file=params_file)
print(f"{len(kin)} rows, {kin['track_id'].nunique()} tracks -> {paths.kinematics_file(crossing, clip)}")
for m in msgs[:50]:
    print("warning:", m)
if len(msgs) > 50:
    print(f"... {len(msgs) - 50} more warnings")
summary = T.track_summary(kin)
display(summary.sort_values("duration_s", ascending=False).head(30).round(2))'''),
    new_markdown_cell("## Bird's-eye view: raw projected points and smoothed paths"),
    new_code_cell('''figdir = paths.figures_dir(crossing)
fig, ax = plt.subplots(figsize=(10, 7))
for tid, g in kin.groupby("track_id"):
    ax.plot(g.x_raw, g.y_raw, ".", ms=2, alpha=0.3)
    ax.plot(g.x, g.y, "-", lw=1)
ax.set_aspect("equal"); ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]")
ax.set_title(f"{crossing}/{clip}: raw (dots) and smoothed (lines) reference points")
with atomic_path(figdir / f"trajectories.{clip}.png") as tmp:
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
plt.show()'''),
    new_markdown_cell("## Distance, speed and acceleration of the longest tracks"),
    new_code_cell('''top = summary.sort_values("duration_s", ascending=False).track_id.head(6).tolist()
fig, axs = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
for tid in top:
    g = kin[kin.track_id == tid]
    for s_id, gs in g.groupby("segment"):
        axs[0].plot(gs.t, gs.s, label=f"track {tid}" if s_id == 0 else None)
        axs[1].plot(gs.t, gs.v * 3.6)
        axs[2].plot(gs.t, gs.a)
axs[0].set_ylabel("s [m]"); axs[1].set_ylabel("v [km/h]"); axs[2].set_ylabel("a [m/s²]")
axs[2].set_xlabel("video time t [s]"); axs[0].legend(fontsize=8)
with atomic_path(figdir / f"kinematics.{clip}.png") as tmp:
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
plt.show()'''),
    new_markdown_cell("""## Reference points compared

The same tracks projected with each reference point. `center` (the study's choice) projects a
point above the road, so it lands behind the vehicle as seen from the camera, by an amount that
grows with distance; `bottom_center` sits on the near edge; `footprint` is the fitted ground
footprint centre. Errors against truth are in notebook 60 (this stage never reads truth)."""),
    new_code_cell('''tracks = T.load_tracks(crossing, clip)
cal = T.load_calibration(crossing)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    pos = {ref: T.project_tracks(tracks, cal, TP, ref_point=ref) for ref in T.REF_POINTS}
base = pos["footprint"].set_index(["track_id", "frame"])[["x_raw", "y_raw"]]
rows = []
for ref in ("center", "bottom_center"):
    d = pos[ref].set_index(["track_id", "frame"])[["x_raw", "y_raw"]].join(base, rsuffix="_fp", how="inner")
    dist = np.hypot(d.x_raw - d.x_raw_fp, d.y_raw - d.y_raw_fp)
    rows.append({"ref_point": ref, "median offset from footprint [m]": dist.median(),
                 "p95 [m]": dist.quantile(0.95), "max [m]": dist.max()})
display(pd.DataFrame(rows).round(3))'''),
])

NB45 = nb([
    new_markdown_cell("""# 45 · Smoothing sweep against truth

For a crossing with ground truth (a synthetic scene), every smoother is run over a grid of its
parameters (physical units: Butterworth cut-off 0.05-2 Hz and order; Savitzky-Golay window in
seconds and polynomial order; smoothing-spline lambda in s^4 and GCV; RTS jerk noise in m/s^3
and the robust jerk scale), re-smoothing the raw projected positions kept in the kinematics
table. Each grid point is scored by RMSE and NRMSE = RMSE / (max - min) of distance, speed and
acceleration against truth (evaluated from 1 s after first detection and after each profile
change), by the braking-onset lag (cross-correlation of estimated and true acceleration) and
the mean-deceleration error (`lib.validation.sweep`).

**Inputs:** `data/processed/<c>/<clip>.kinematics.parquet`, `data/raw/<c>/truth/<clip>.csv`,
`data/interim/<c>/calibration.json` (RTS noise model; optional), optional tracks (IoU
association), the `sweep`, `trajectory` and `validation` sections.
**Outputs:** `data/processed/<c>/smoothing_sweep.csv` (one row per smoother x grid point) and
`data/processed/<c>/smoothing.recommended.yaml` (best grid point per smoother and overall, as a
`trajectory` params fragment; params files are inputs and are never overwritten).

**What a reviewer should look at:** the heat maps (a broad valley means the choice is not
critical), where the study's Butterworth 0.15 Hz lands, and the recommended settings."""),
    params_cell('''params_file: str = "params/sim-brake4-60.yaml"   # crossing params file (papermill -f passes its keys too)
crossing: str = "sim-brake4-60"                 # crossing name (taken from the params file)
sweep: dict = {}                                # overrides of the `sweep` section
trajectory: dict = {}                           # overrides of the `trajectory` section
validation: dict = {}                           # overrides of the `validation` section'''),
    new_code_cell('''%matplotlib inline
import json
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import Markdown, display

from lib import params as lp, paths, validation as V
from lib.provenance import atomic_path

P = lp.for_notebook(params_file, sweep=sweep, trajectory=trajectory, validation=validation)
crossing = P["crossing"]
display(Markdown(f"Crossing **{crossing}**, clips {P['clips']}; sweep params `{json.dumps(P['sweep'])}`"))'''),
    new_markdown_cell("## Run the sweep"),
    new_code_cell('''sw, rec = V.sweep_crossing(crossing, P, params_file=params_file)
print(f"{len(sw)} grid points -> {paths.processed_file(crossing, 'smoothing_sweep.csv')}")
errs = sw[sw["error"].notna()]
if len(errs):
    display(errs[["smoother", "params", "error"]])
cols = ["smoother", "params", "s_rmse", "s_nrmse", "v_rmse", "v_nrmse", "a_rmse", "a_nrmse",
        "onset_lag_s", "decel_err_ms2", "score"]
display(Markdown("**Best five per smoother**"))
display(sw[sw.error.isna()].sort_values("score").groupby("smoother").head(5)[cols].round(3))'''),
    new_markdown_cell("## Heat maps (speed and acceleration NRMSE per grid point)"),
    new_code_cell('''figdir = paths.figures_dir(crossing)
for method, g in sw[sw.error.isna()].groupby("smoother"):
    keys = [k for k in json.loads(g.params.iloc[0]) if g[k].nunique() > 1] if len(g) else []
    fig, axs = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, q in zip(axs, ("v_nrmse", "a_nrmse")):
        if len(keys) >= 2:
            piv = g.pivot_table(index=keys[0], columns=keys[1], values=q, aggfunc="min", dropna=False)
            im = ax.imshow(piv.to_numpy(float), aspect="auto", origin="lower", cmap="viridis")
            ax.set_yticks(range(len(piv.index)), [str(v) for v in piv.index])
            ax.set_xticks(range(len(piv.columns)), [str(v) for v in piv.columns])
            ax.set_ylabel(keys[0]); ax.set_xlabel(keys[1]); fig.colorbar(im, ax=ax)
        elif len(keys) == 1:
            x = g[keys[0]].astype(str)
            ax.plot(x, g[q], "o-"); ax.set_xlabel(keys[0]); ax.tick_params(axis="x", rotation=45)
        ax.set_title(f"{method}: {q}")
    fig.tight_layout()
    with atomic_path(figdir / f"sweep_{method}.png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.show()'''),
    new_markdown_cell("## The study's setting and the recommendation"),
    new_code_cell('''st = sw[(sw.smoother == "butterworth") & (sw.get("cutoff_hz") == 0.15)] if "cutoff_hz" in sw else sw.iloc[:0]
if len(st):
    display(Markdown("**Butterworth 0.15 Hz (the study's choice)**"))
    display(st[cols].round(3))
display(Markdown("**Recommended** (`smoothing.recommended.yaml`)"))
print(paths.processed_file(crossing, "smoothing.recommended.yaml").read_text())'''),
])

NB60 = nb([
    new_markdown_cell("""# 60 · Validate against the simulation: the study's table, ours beside it

Runs the evaluation of the pipeline's kinematics (calibration from the scene's noisy clicked
points, detection, tracking, trajectories) against the simulator's truth, and builds the
reference study's table: RMSE and NRMSE = RMSE / (max - min) of distance [m], speed [m/s] and
acceleration [m/s^2], evaluated from 1 s after first detection and after each profile change,
with the study's values beside ours (`lib.validation`). Per braking vehicle: mean deceleration
over the braking phase (estimated vs true) and the braking-onset lag (cross-correlation of
acceleration; and the 50 % crossing). The reference points (`center` = the study's choice,
`bottom_center`, `footprint`) are compared on distance and position error.

Tracks are associated with truth vehicles by mean box IoU. For a validation-matrix scene the
table is computed for the study's measured vehicle (`v01`; params `validation.measured_vehicles`),
and the same figures for all associated vehicles are given as `metrics_all`.

**Inputs:** `data/processed/<c>/<clip>.kinematics.parquet`, `data/interim/<c>/<clip>.tracks.parquet`,
`data/interim/<c>/calibration.json`, `data/raw/<c>/truth/<clip>.csv`, the `validation` and
`trajectory` sections.
**Output:** `data/processed/<c>/validation.json` and figures.

**What a reviewer should look at:** the table row (ours vs study), the reference-point table,
the speed and acceleration curves against truth around the braking onset, and the onset lag."""),
    params_cell('''params_file: str = "params/sim-brake4-60.yaml"   # crossing params file (papermill -f passes its keys too)
crossing: str = "sim-brake4-60"                 # crossing name (taken from the params file)
validation: dict = {}                           # overrides of the `validation` section
trajectory: dict = {}                           # overrides of the `trajectory` section'''),
    new_code_cell('''%matplotlib inline
import json
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import Markdown, display

from lib import params as lp, paths, validation as V
from lib.provenance import atomic_path

P = lp.for_notebook(params_file, validation=validation, trajectory=trajectory)
crossing = P["crossing"]
case = V.study_case(P)
display(Markdown(f"Crossing **{crossing}**; study case: **{case}**; reference point "
                 f"**{P['trajectory']['ref_point']}**, smoother **{P['trajectory']['smoother']}**"))'''),
    new_markdown_cell("## Evaluate"),
    new_code_cell('''doc, joined = V.validate_crossing(crossing, P, params_file=params_file)
print(f"-> {paths.processed_file(crossing, 'validation.json')}")
rows = []
for clip, ev in doc["clips"].items():
    r = ev["table_row"]
    for q, name, unit in (("s", "distance", "m"), ("v", "speed", "m/s"), ("a", "acceleration", "m/s²")):
        rows.append({"clip": clip, "quantity": f"{name} [{unit}]", "RMSE ours": r[f"{q}_rmse"],
                     "NRMSE ours": r[f"{q}_nrmse"], "RMSE study": r.get(f"{q}_rmse_study"),
                     "NRMSE study": r.get(f"{q}_nrmse_study"), "ours lower": r.get(f"{q}_better")})
display(Markdown("**The study's table, ours beside it** (measured vehicle)"))
display(pd.DataFrame(rows).round(3))'''),
    new_markdown_cell("## Reference points"),
    new_code_cell('''rows = []
for clip, ev in doc["clips"].items():
    for ref, m in ev["ref_points"].items():
        rows.append({"clip": clip, "ref_point": ref, "distance RMSE [m]": m["metrics"]["s"]["rmse"],
                     "position RMSE [m]": m["metrics"]["pos"]["rmse"],
                     "speed RMSE [m/s]": m["metrics"]["v"]["rmse"],
                     "acc RMSE [m/s²]": m["metrics"]["a"]["rmse"],
                     "position RMSE, all vehicles [m]": m["metrics_all"]["pos"]["rmse"]})
display(pd.DataFrame(rows).round(3))'''),
    new_markdown_cell("## Braking vehicles: mean deceleration and onset lag"),
    new_code_cell('''rows = [dict(clip=clip, **b) for clip, ev in doc["clips"].items() for b in ev["braking"]]
display(pd.DataFrame(rows).round(3) if rows else Markdown("No braking vehicle in this scene."))'''),
    new_markdown_cell("## Curves against truth (measured vehicle)"),
    new_code_cell('''figdir = paths.figures_dir(crossing)
for clip, j in joined.items():
    veh = doc["clips"][clip]["vehicles"]
    jj = j[j.vehicle_id.astype(str).isin([str(v) for v in veh])] if veh else j
    if not len(jj):
        continue
    fig, axs = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for tid, g in jj.groupby("track_id"):
        axs[0].plot(g.t, g.s_rel, label=f"track {tid}"); axs[0].plot(g.t, g.s_true_rel, "k--", lw=1)
        axs[1].plot(g.t, g.v * 3.6); axs[1].plot(g.t, g.v_true * 3.6, "k--", lw=1)
        axs[2].plot(g.t, g.a); axs[2].plot(g.t, g.a_true, "k--", lw=1)
        ev_ = g[~g["eval"]]
        axs[2].plot(ev_.t, ev_.a, "x", ms=3, color="grey")
    axs[0].set_ylabel("s - s(first evaluated) [m]"); axs[1].set_ylabel("v [km/h]")
    axs[2].set_ylabel("a [m/s²]"); axs[2].set_xlabel("t [s]"); axs[0].legend(fontsize=8)
    axs[0].set_title(f"{crossing}/{clip}: estimate (colour) vs truth (dashed); grey x = not evaluated")
    with atomic_path(figdir / f"validation.{clip}.png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.show()'''),
])

for name, book in (("40-trajectories", NB40), ("45-smoothing-sweep", NB45),
                   ("60-validate-simulation", NB60)):
    nbformat.validate(book)
    nbformat.write(book, HERE / f"{name}.ipynb")
    print("wrote", HERE / f"{name}.ipynb")
