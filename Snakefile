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
from pathlib import Path

from snakemake.utils import validate

from lib import params as P
from lib import paths

validate(config, "workflow/config.schema.json")
_cr = config.get("crossings", ["demo"])
CROSSINGS = [c.strip() for c in (_cr.split(",") if isinstance(_cr, str) else _cr) if c.strip()]
PARAMS = {c: P.load(paths.params_file(c)) for c in CROSSINGS}
PY = sys.executable


def rel(p):
    return str(Path(p).relative_to(paths.ROOT)) if Path(p).is_absolute() else str(p)


def section(name):
    """Snakemake params value: the JSON of one params section of the crossing."""
    return lambda w: json.dumps(PARAMS[w.c].get(name), sort_keys=True)


def clips(c):
    return PARAMS[c]["clips"]


def nb(c, stage, clip=None):
    return rel(paths.notebooks_out_dir(c) / (f"{stage}.{clip}.ipynb" if clip else f"{stage}.ipynb"))


def stage_cmd(stage, clip=False, extra=""):
    c = "--clip {wildcards.clip}" if clip else ""
    return (f"{PY} -m lib.pipeline {stage} {{wildcards.c}} {c} {extra} > {{log}} 2>&1")


wildcard_constraints:
    c=r"[A-Za-z0-9_.-]+",
    clip=r"[A-Za-z0-9_-]+",


def final_targets(c):
    out = [rel(paths.calibration_file(c)), nb(c, "10-calibrate-camera")]
    return out


rule all:
    input:
        [final_targets(c) for c in CROSSINGS],


# ---- 05 simulate: only for synthetic crossings whose raw folder does not exist yet -------
# data/raw/<c> is never written again once it exists (the rule is not even defined then).
for _c in CROSSINGS:
    if PARAMS[_c].get("scene") and not paths.raw_dir(_c).exists():

        rule:
            name:
                f"simulate_{_c.replace('-', '_').replace('.', '_')}"
            output:
                directory(rel(paths.raw_dir(_c))),
            log:
                f"logs/{_c}/05-simulate-scene.log",
            params:
                spec=rel(paths.params_file(_c)),
            shell:
                f"{PY} -m lib.simulate {{params.spec}} --out {{output}} > {{log}} 2>&1"


def raw(c, p):
    """A raw input path; depends on the simulate rule's folder when it has to be made."""
    if PARAMS[c].get("scene") and not paths.raw_dir(c).exists():
        return rel(paths.raw_dir(c))
    return rel(p)


# ---- 10 calibrate-camera -------------------------------------------------------------------
rule calibrate_camera:
    input:
        points=lambda w: raw(w.c, paths.raw_dir(w.c) / PARAMS[w.c]["calibration"]["points_file"]),
    output:
        calibration="data/interim/{c}/calibration.json",
        notebook="data/processed/{c}/notebooks/10-calibrate-camera.ipynb",
        html="data/processed/{c}/notebooks/10-calibrate-camera.html",
    log:
        "logs/{c}/10-calibrate-camera.log",
    params:
        section=section("calibration"),
    shell:
        stage_cmd("10-calibrate-camera")
