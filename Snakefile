# The per-crossing DAG of stages. One rule per stage; each rule runs its notebook through
# papermill (lib.pipeline) into data/processed/<c>/notebooks/<NN-stage>[.<clip>].ipynb and
# renders the .html beside it; logs mirror outputs under logs/<c>/.
#
#   snakemake --cores 2 --config crossings=demo               # one crossing
#   snakemake --cores 4 --config crossings=demo,sim-brake4-60 # several, in parallel
#
# Rules do not take params/<c>.yaml as a file input: they take the params *section* they
# read as a Snakemake `params:` value, so that editing, say, trajectory.smoother reruns only
# the trajectory stage and what depends on it (rerun trigger "params").
import json
import shlex
from types import SimpleNamespace
from pathlib import Path

from snakemake.utils import validate

from lib import params as P
from lib import paths

validate(config, "workflow/config.schema.json")
_cr = config.get("crossings", ["demo"])
CROSSINGS = [paths.check_name(c.strip()) for c in (_cr.split(",") if isinstance(_cr, str) else _cr)
             if c.strip()]
PARAMS = {c: P.load(paths.params_file(c)) for c in CROSSINGS}
PY = shlex.quote(sys.executable)


def rel(p):
    """A path for Snakemake: relative to the project root when inside it, else absolute (a
    ``WORKBENCH_DATA`` elsewhere)."""
    p = Path(p)
    if not p.is_absolute():
        return str(p)
    try:
        return str(p.relative_to(paths.ROOT))
    except ValueError:
        return str(p)


# Path patterns of the DAG: every one comes from lib.paths (so WORKBENCH_DATA moves them all).
C, CLIP = "{c}", "{clip}"


def processed(name, c=C):
    return rel(paths.processed_file(c, name))


def interim_clip(kind, c=C, clip=CLIP):
    return rel({"detections": paths.detections_file, "tracks": paths.tracks_file,
                "kinematics": paths.kinematics_file}[kind](c, clip))


def calibration(c=C):
    return rel(paths.calibration_file(c))


def nbout(stage, ext, clip=None, c=C):
    return rel(paths.stage_notebook(c, stage, clip).with_suffix(ext))


def logf(stage, clip=None, c=C):
    return rel(paths.log_file(c, stage, clip))


def section(name):
    """Snakemake params value: the JSON of one params section of the crossing."""
    return lambda w: json.dumps(PARAMS[w.c].get(name), sort_keys=True)


def clips(c):
    return PARAMS[c]["clips"]


def stage_cmd(stage, clip=False, extra=""):
    c = "--clip {wildcards.clip:q}" if clip else ""
    return f"{PY} -m lib.pipeline {stage} {{wildcards.c:q}} {c} {extra} > {{log:q}} 2>&1" + ON_FAILURE


# a failed job: the console gets the one-line cause (the log's last line) and the log's path
ON_FAILURE = " || {{ tail -n 1 {log:q} >&2; echo 'full log: '{log:q} >&2; exit 1; }}"


wildcard_constraints:
    c=paths.NAME_PATTERN.strip("^$"),
    clip=paths.CLIP_PATTERN.strip("^$"),


def has_truth(c):
    """Synthetic crossings (and any crossing whose raw folder has truth/) get the sweep and
    the simulation validation."""
    return bool(PARAMS[c].get("scene")) or (paths.raw_dir(c) / "truth").is_dir()


def has_gnss(c):
    """A crossing with GNSS logs (simulated GNSS vehicles, or files in raw/<c>/gnss)."""
    scene = PARAMS[c].get("scene") or {}
    if any(v.get("gnss") for v in scene.get("vehicles", []) or []):
        return True
    g = paths.gnss_dir(c)  # dotfiles (Snakemake's .snakemake_timestamp) are not logs
    return g.is_dir() and any(f.is_file() and not f.name.startswith(".") for f in g.iterdir())


def final_targets(c):
    """The report and every artefact it shows, all requested: Snakemake does not rebuild a
    missing intermediate file when what is built from it is up to date, so a deleted
    ``summary.json`` is rebuilt (and the report after it) only because it is a target."""
    shown = []
    for v in report_inputs(SimpleNamespace(c=c)).values():
        shown += v if isinstance(v, list) else [v]
    return [processed("report.html", c)] + [f for f in shown if not f.startswith("notebooks/")]


rule all:
    input:
        lambda w: [f for c in CROSSINGS for f in final_targets(c)],


# ---- 05 simulate: only for synthetic crossings whose raw folder does not exist yet -------
# data/raw/<c> is never written again once it exists (the rule is not even defined then).
def raw_outputs(c):
    """The raw files of a crossing that the stages read, each a declared input (an edited
    ``points.csv`` reruns calibration and what follows): scene.yaml (synthetic), the control
    points, and per clip the video, its timestamps (always for a synthetic crossing, else when
    present) and the truth (synthetic). For a synthetic crossing they are the simulate rule's
    outputs: the same set whether the folder exists yet or not."""
    synthetic = bool(PARAMS[c].get("scene"))
    out = {"points": paths.raw_dir(c) / PARAMS[c]["calibration"]["points_file"]}
    if synthetic:
        out["scene"] = paths.scene_file(c)
    for clip in clips(c):
        out[f"video:{clip}"] = paths.video_file(c, clip)
        ts = paths.timestamps_file(c, clip)
        if synthetic or ts.is_file():
            out[f"timestamps:{clip}"] = ts
        tr = paths.truth_file(c, clip)
        if synthetic or tr.is_file():
            out[f"truth:{clip}"] = tr
    return {k: rel(v) for k, v in out.items()}


for _c in CROSSINGS:
    if PARAMS[_c].get("scene") and not paths.raw_dir(_c).exists():

        rule:
            name:
                f"simulate_{_c.replace('-', '_').replace('.', '_')}"
            output:
                *raw_outputs(_c).values(),
                directory(rel(paths.gnss_dir(_c))),
            log:
                logf("05-simulate-scene", c=_c),
            params:
                spec=rel(paths.params_file(_c)),
                out=rel(paths.raw_dir(_c)),
            shell:
                (f"{PY} -m lib.simulate {{params.spec:q}} --out {{params.out:q}} > {{log:q}} 2>&1"
                 + ON_FAILURE)


def raw(c, key):
    """A raw input of the crossing (a key of :func:`raw_outputs`; ``gnss``: the GNSS folder)."""
    if key == "gnss":
        return rel(paths.gnss_dir(c))
    if key.startswith("truth:") and key not in raw_outputs(c):
        return rel(paths.truth_file(c, key.split(":", 1)[1]))  # missing: Snakemake names it
    return raw_outputs(c)[key]


def clip_raw(w):
    """Input function: the clip's video and, where declared, its timestamps."""
    r = raw_outputs(w.c)
    return [r[k] for k in (f"video:{w.clip}", f"timestamps:{w.clip}") if k in r]


# ---- 05 simulate-scene notebook: a rendered frame, contact sheet and truth plots ----------
rule simulate_scene_notebook:
    input:
        raw=lambda w: raw(w.c, "scene"),
        notebook="notebooks/05-simulate-scene.ipynb",
    output:
        notebook=nbout("05-simulate-scene", ".ipynb"),
        html=nbout("05-simulate-scene", ".html"),
    log:
        logf("05-simulate-scene.notebook"),
    params:
        scene=section("scene"),
    shell:
        stage_cmd("05-simulate-scene")


# ---- 10 calibrate-camera -------------------------------------------------------------------
rule calibrate_camera:
    input:
        points=lambda w: raw(w.c, "points"),
        notebook="notebooks/10-calibrate-camera.ipynb",
    output:
        calibration=calibration(),
        notebook=nbout("10-calibrate-camera", ".ipynb"),
        html=nbout("10-calibrate-camera", ".html"),
    log:
        logf("10-calibrate-camera"),
    params:
        section=section("calibration"),
    shell:
        stage_cmd("10-calibrate-camera")


# ---- 20 detect-vehicles (per clip) -----------------------------------------------------------
rule detect_vehicles:
    input:
        video=clip_raw,
        notebook="notebooks/20-detect-vehicles.ipynb",
    output:
        detections=interim_clip("detections"),
        notebook=nbout("20-detect-vehicles", ".ipynb", CLIP),
        html=nbout("20-detect-vehicles", ".html", CLIP),
    log:
        logf("20-detect-vehicles", CLIP),
    params:
        section=section("detection"),
    threads: 2
    shell:
        stage_cmd("20-detect-vehicles", clip=True)


# ---- 30 track-vehicles (per clip) ------------------------------------------------------------
rule track_vehicles:
    input:
        detections=interim_clip("detections"),
        video=clip_raw,
        notebook="notebooks/30-track-vehicles.ipynb",
    output:
        tracks=interim_clip("tracks"),
        notebook=nbout("30-track-vehicles", ".ipynb", CLIP),
        html=nbout("30-track-vehicles", ".html", CLIP),
    log:
        logf("30-track-vehicles", CLIP),
    params:
        section=section("tracking"),
    threads: 2
    shell:
        stage_cmd("30-track-vehicles", clip=True)


# ---- 40 trajectories (per clip) --------------------------------------------------------------
rule trajectories:
    input:
        calibration=calibration(),
        tracks=interim_clip("tracks"),
        notebook="notebooks/40-trajectories.ipynb",
    output:
        kinematics=interim_clip("kinematics"),
        notebook=nbout("40-trajectories", ".ipynb", CLIP),
        html=nbout("40-trajectories", ".html", CLIP),
    log:
        logf("40-trajectories", CLIP),
    params:
        section=section("trajectory"),
    shell:
        stage_cmd("40-trajectories", clip=True)


def kinematics(w):
    return [interim_clip("kinematics", w.c, clip) for clip in clips(w.c)]


# ---- 45 smoothing-sweep (crossings with truth) -----------------------------------------------
rule smoothing_sweep:
    input:
        kinematics=kinematics,
        calibration=calibration(),
        tracks=lambda w: [interim_clip("tracks", w.c, clip) for clip in clips(w.c)],
        truth=lambda w: [raw(w.c, f"truth:{clip}") for clip in clips(w.c)],
        notebook="notebooks/45-smoothing-sweep.ipynb",
    output:
        sweep=processed("smoothing_sweep.csv"),
        recommended=processed("smoothing.recommended.yaml"),
        notebook=nbout("45-smoothing-sweep", ".ipynb"),
        html=nbout("45-smoothing-sweep", ".html"),
    log:
        logf("45-smoothing-sweep"),
    params:
        section=section("sweep"),
        trajectory=section("trajectory"),
        validation=section("validation"),
    shell:
        stage_cmd("45-smoothing-sweep")


# ---- 50 align-gnss (crossings with GNSS logs) ------------------------------------------------
rule align_gnss:
    input:
        calibration=calibration(),
        kinematics=kinematics,
        gnss=lambda w: raw(w.c, "gnss"),
        notebook="notebooks/50-align-gnss.ipynb",
    output:
        alignment=processed("gnss_alignment.json"),
        notebook=nbout("50-align-gnss", ".ipynb"),
        html=nbout("50-align-gnss", ".html"),
    log:
        logf("50-align-gnss"),
    params:
        section=section("gnss"),
    shell:
        stage_cmd("50-align-gnss")


# ---- 60 validate-simulation (crossings with truth) -------------------------------------------
rule validate_simulation:
    input:
        kinematics=kinematics,
        calibration=calibration(),
        tracks=lambda w: [interim_clip("tracks", w.c, clip) for clip in clips(w.c)],
        truth=lambda w: [raw(w.c, f"truth:{clip}") for clip in clips(w.c)],
        notebook="notebooks/60-validate-simulation.ipynb",
    output:
        validation=processed("validation.json"),
        notebook=nbout("60-validate-simulation", ".ipynb"),
        html=nbout("60-validate-simulation", ".html"),
    log:
        logf("60-validate-simulation"),
    params:
        section=section("validation"),
        trajectory=section("trajectory"),
    shell:
        stage_cmd("60-validate-simulation")


# ---- 70 braking-events -------------------------------------------------------------------------
rule braking_events:
    input:
        kinematics=kinematics,
        calibration=calibration(),
        notebook="notebooks/70-braking-events.ipynb",
    output:
        events=processed("events.csv"),
        xlsx=processed("events.xlsx"),
        rejected=processed("events.rejected.csv"),
        notebook=nbout("70-braking-events", ".ipynb"),
        html=nbout("70-braking-events", ".html"),
    log:
        logf("70-braking-events"),
    params:
        section=section("events"),
    shell:
        stage_cmd("70-braking-events")


# ---- 80 braking-statistics ---------------------------------------------------------------------
rule braking_statistics:
    input:
        events=processed("events.csv"),
        notebook="notebooks/80-braking-statistics.ipynb",
    output:
        summary=processed("summary.json"),
        notebook=nbout("80-braking-statistics", ".ipynb"),
        html=nbout("80-braking-statistics", ".html"),
    log:
        logf("80-braking-statistics"),
    params:
        section=section("stats"),
    shell:
        stage_cmd("80-braking-statistics")


# ---- 90 report ---------------------------------------------------------------------------------
def report_inputs(w):
    c = w.c
    out = {
        "calibration": calibration(c),
        "tracks": [interim_clip("tracks", c, clip) for clip in clips(c)],
        "events": processed("events.csv", c),
        "summary": processed("summary.json", c),
        "notebook": "notebooks/90-report.ipynb",
        "stages": [nbout("10-calibrate-camera", ".ipynb", c=c)],
    }
    if PARAMS[c].get("scene"):
        out["simulate"] = nbout("05-simulate-scene", ".ipynb", c=c)
    if has_truth(c):
        out["validation"] = processed("validation.json", c)
        out["sweep"] = processed("smoothing.recommended.yaml", c)
    if has_gnss(c):
        out["gnss"] = processed("gnss_alignment.json", c)
    return out


rule report:
    input:
        unpack(report_inputs),
    output:
        report=processed("report.html"),
        notebook=nbout("90-report", ".ipynb"),
    log:
        logf("90-report"),
    params:
        section=section("report"),
        description=lambda w: PARAMS[w.c].get("description", ""),
    shell:
        stage_cmd("90-report", extra="--no-input --html {output.report:q}")
