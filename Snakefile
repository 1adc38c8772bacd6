# The per-crossing DAG of stages. One rule per stage; each rule runs its notebook through
# papermill (lib.pipeline) into data/processed/<c>/notebooks/<NN-stage>[.<clip>].ipynb and
# renders the .html beside it; logs mirror outputs under logs/<c>/.
#
#   snakemake --cores 2 --config crossings=demo               # one crossing
#   snakemake --cores 4 --config crossings=demo,sim-brake4-60 # several, in parallel
#
# Each rule's named input and output files come from lib.stages (every path from lib.paths, so
# WORKBENCH_DATA moves the whole DAG); the rule hands its {input} / {output} to lib.pipeline,
# which injects them, with the crossing name and the stage's validated sections, into the
# notebook. Rules do not take params/<c>.yaml as a file input: they take the params *sections*
# their stage reads as a Snakemake `params:` value, so that editing, say,
# trajectory.smoother reruns only the trajectory stage and what depends on it (rerun trigger
# "params").
import json
import shlex
from pathlib import Path

from snakemake.utils import validate

from lib import params as P
from lib import evidence, paths, stages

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


C, CLIP = "{c}", "{clip}"


def rel_any(v):
    return [rel(p) for p in v] if isinstance(v, (list, tuple)) else rel(v)


def stage_in(stage):
    """Input function: the stage's named inputs for the wildcards (lib.stages.inputs)."""
    return lambda w: {k: rel_any(v) for k, v in
                      stages.inputs(stage, w.c, w.get("clip"), PARAMS[w.c]).items()}


def stage_out(stage):
    """The stage's named output patterns (lib.stages.outputs with the wildcards as names)."""
    return {k: rel(v) for k, v in
            stages.outputs(stage, C, CLIP if stages.stage(stage).per_clip else None).items()}


def logf(stage, clip=None, c=C):
    return rel(paths.log_file(c, stage, clip))


def sections(stage):
    """Snakemake params value: the JSON of the params sections (and keys) the stage reads."""
    return lambda w: json.dumps(stages.stage(stage).reads(PARAMS[w.c]), sort_keys=True)


def io_json(w, input, output):
    """Snakemake params value: the rule's named files, handed to the notebook."""
    return json.dumps({"input": dict(input.items()), "output": dict(output.items())})


def stage_cmd(stage, extra=""):
    c = "--clip {wildcards.clip:q}" if stages.stage(stage).per_clip else ""
    return (f"{PY} -m lib.pipeline {stage} {{wildcards.c:q}} {c} --io {{params.io:q}} {extra} "
            "> {log:q} 2>&1" + ON_FAILURE)


# a failed job: the console gets the one-line cause (the log's last line) and the log's path
ON_FAILURE = " || {{ tail -n 1 {log:q} >&2; echo 'full log: '{log:q} >&2; exit 1; }}"


wildcard_constraints:
    c=paths.NAME_PATTERN.strip("^$"),
    clip=paths.CLIP_PATTERN.strip("^$"),
    chunk=paths.CHUNK_PATTERN.strip("^$"),


def bench(stage, *parts):
    """The rule's ``benchmark:`` file (Snakemake records the job's wall time and peak RSS)."""
    return rel(paths.benchmark_file(C, ".".join((stage,) + parts)))


def final_targets(c):
    """The report and every artefact it shows, all requested: Snakemake does not rebuild a
    missing intermediate file when what is built from it is up to date, so a deleted
    ``summary.json`` is rebuilt (and the report after it) only because it is a target."""
    return [rel(stages.outputs("90-report", c)["report"]), *registered(c),
            rel(evidence.register_file(c))]


def registered(c):
    """Every artefact the report shows but the evidence register (made before the report,
    from these files)."""
    shown = stages.inputs("90-report", c, None, PARAMS[c])
    shown.pop("notebook")
    shown.pop("evidence", None)
    files = [p for v in shown.values() for p in (v if isinstance(v, list) else [v])]
    return [rel(p) for p in files]


rule all:
    input:
        lambda w: [f for c in CROSSINGS for f in final_targets(c)],
        [rel(evidence.seal_file(c)) for c in CROSSINGS],


# ---- 05 simulate: only for synthetic crossings whose raw folder does not exist yet -------
# data/raw/<c> is never written again once it exists (the rule is not even defined then).
for _c in CROSSINGS:
    if PARAMS[_c].get("scene") and not paths.raw_dir(_c).exists():

        rule:
            name:
                f"simulate_{_c.replace('-', '_').replace('.', '_')}"
            output:
                *[rel(p) for p in stages.raw_files(_c, PARAMS[_c]).values()],
                directory(rel(paths.gnss_dir(_c))),
            log:
                logf("05-simulate-scene", c=_c),
            benchmark:
                rel(paths.benchmark_file(_c, "05-simulate")),
            params:
                spec=rel(paths.params_file(_c)),
                out=rel(paths.raw_dir(_c)),
            shell:
                (f"{PY} -m lib.simulate {{params.spec:q}} --out {{params.out:q}} > {{log:q}} 2>&1"
                 + ON_FAILURE)


# ---- 05 simulate-scene notebook: a rendered frame, contact sheet and truth plots ----------
rule simulate_scene_notebook:
    input:
        unpack(stage_in("05-simulate-scene")),
    output:
        **stage_out("05-simulate-scene"),
    log:
        logf("05-simulate-scene.notebook"),
    benchmark:
        bench("05-simulate-scene.notebook"),
    params:
        sections=sections("05-simulate-scene"),
        io=io_json,
    shell:
        stage_cmd("05-simulate-scene")


# ---- 10 calibrate-camera -------------------------------------------------------------------
rule calibrate_camera:
    input:
        unpack(stage_in("10-calibrate-camera")),
    output:
        **stage_out("10-calibrate-camera"),
    log:
        logf("10-calibrate-camera"),
    benchmark:
        bench("10-calibrate-camera"),
    params:
        sections=sections("10-calibrate-camera"),
        io=io_json,
    shell:
        stage_cmd("10-calibrate-camera")


# ---- 15 frame-timing (per clip): declared vs measured rate, drops, repeats, timestamp sigma --
rule frame_timing:
    input:
        unpack(stage_in("15-frame-timing")),
    output:
        **stage_out("15-frame-timing"),
    log:
        logf("15-frame-timing", CLIP),
    benchmark:
        bench("15-frame-timing", CLIP),
    params:
        sections=sections("15-frame-timing"),
        io=io_json,
    shell:
        stage_cmd("15-frame-timing")


# ---- 20 detect-vehicles (per clip) -----------------------------------------------------------
rule detect_vehicles:
    input:
        unpack(stage_in("20-detect-vehicles")),
    output:
        **stage_out("20-detect-vehicles"),
    log:
        logf("20-detect-vehicles", CLIP),
    benchmark:
        bench("20-detect-vehicles", CLIP),
    params:
        sections=sections("20-detect-vehicles"),
        io=io_json,
    threads: 2
    shell:
        stage_cmd("20-detect-vehicles")


# ---- chunk jobs of a chunked clip (video.chunk_s; lib.chunks): detection and tracking of one
# chunk each, gathered by stage 20 and stitched by stage 30 -----------------------------------
def chunk_in(step):
    return lambda w: {k: rel_any(v) for k, v in
                      stages.chunk_inputs(step, w.c, w.clip, w.chunk, PARAMS[w.c]).items()}


def chunk_out(step):
    return {k: rel(v) for k, v in stages.chunk_outputs(step, C, CLIP, "{chunk}").items()}


def chunk_sections(section):
    return lambda w: json.dumps({section: PARAMS[w.c][section], "video": PARAMS[w.c]["video"]},
                                sort_keys=True)


def chunk_cmd(step):
    return (f"{PY} -m lib.chunks {step} {{wildcards.c:q}} {{wildcards.clip:q}} "
            "{wildcards.chunk:q} --io {params.io:q} > {log:q} 2>&1" + ON_FAILURE)


rule detect_chunk:
    input:
        unpack(chunk_in("detect")),
    output:
        **chunk_out("detect"),
    log:
        rel(paths.log_file(C, "20-detect-vehicles", CLIP, "{chunk}")),
    benchmark:
        bench("20-detect-vehicles", CLIP, "{chunk}"),
    params:
        sections=chunk_sections("detection"),
        io=io_json,
    threads: 2
    shell:
        chunk_cmd("detect")


rule track_chunk:
    input:
        unpack(chunk_in("track")),
    output:
        **chunk_out("track"),
    log:
        rel(paths.log_file(C, "30-track-vehicles", CLIP, "{chunk}")),
    benchmark:
        bench("30-track-vehicles", CLIP, "{chunk}"),
    params:
        sections=chunk_sections("tracking"),
        io=io_json,
    threads: 2
    shell:
        chunk_cmd("track")


# ---- 30 track-vehicles (per clip) ------------------------------------------------------------
rule track_vehicles:
    input:
        unpack(stage_in("30-track-vehicles")),
    output:
        **stage_out("30-track-vehicles"),
    log:
        logf("30-track-vehicles", CLIP),
    benchmark:
        bench("30-track-vehicles", CLIP),
    params:
        sections=sections("30-track-vehicles"),
        io=io_json,
    threads: 2
    shell:
        stage_cmd("30-track-vehicles")


# ---- 40 trajectories (per clip) --------------------------------------------------------------
rule trajectories:
    input:
        unpack(stage_in("40-trajectories")),
    output:
        **stage_out("40-trajectories"),
    log:
        logf("40-trajectories", CLIP),
    benchmark:
        bench("40-trajectories", CLIP),
    params:
        sections=sections("40-trajectories"),
        io=io_json,
    shell:
        stage_cmd("40-trajectories")


# ---- 45 smoothing-sweep (crossings with truth) -----------------------------------------------
rule smoothing_sweep:
    input:
        unpack(stage_in("45-smoothing-sweep")),
    output:
        **stage_out("45-smoothing-sweep"),
    log:
        logf("45-smoothing-sweep"),
    benchmark:
        bench("45-smoothing-sweep"),
    params:
        sections=sections("45-smoothing-sweep"),
        io=io_json,
    shell:
        stage_cmd("45-smoothing-sweep")


# ---- 50 align-gnss (crossings with GNSS logs) ------------------------------------------------
rule align_gnss:
    input:
        unpack(stage_in("50-align-gnss")),
    output:
        **stage_out("50-align-gnss"),
    log:
        logf("50-align-gnss"),
    benchmark:
        bench("50-align-gnss"),
    params:
        sections=sections("50-align-gnss"),
        io=io_json,
    shell:
        stage_cmd("50-align-gnss")


# ---- 60 validate-simulation (crossings with truth) -------------------------------------------
rule validate_simulation:
    input:
        unpack(stage_in("60-validate-simulation")),
    output:
        **stage_out("60-validate-simulation"),
    log:
        logf("60-validate-simulation"),
    benchmark:
        bench("60-validate-simulation"),
    params:
        sections=sections("60-validate-simulation"),
        io=io_json,
    shell:
        stage_cmd("60-validate-simulation")


# ---- 70 braking-events -------------------------------------------------------------------------
rule braking_events:
    input:
        unpack(stage_in("70-braking-events")),
    output:
        **stage_out("70-braking-events"),
    log:
        logf("70-braking-events"),
    benchmark:
        bench("70-braking-events"),
    params:
        sections=sections("70-braking-events"),
        io=io_json,
    shell:
        stage_cmd("70-braking-events")


# ---- 80 braking-statistics ---------------------------------------------------------------------
rule braking_statistics:
    input:
        unpack(stage_in("80-braking-statistics")),
    output:
        **stage_out("80-braking-statistics"),
    log:
        logf("80-braking-statistics"),
    benchmark:
        bench("80-braking-statistics"),
    params:
        sections=sections("80-braking-statistics"),
        io=io_json,
    shell:
        stage_cmd("80-braking-statistics")


# ---- 90 report ---------------------------------------------------------------------------------
rule report:
    input:
        unpack(stage_in("90-report")),
    output:
        **stage_out("90-report"),
    log:
        logf("90-report"),
    benchmark:
        bench("90-report"),
    params:
        sections=sections("90-report"),
        io=io_json,
    shell:
        stage_cmd("90-report", extra="--no-input --html {output.report:q}")


# ---- evidence register: every raw input and output by SHA-256, before the report (which
# states its hash); the seal after it (make verify checks both) -----------------------------
rule evidence:
    input:
        lambda w: registered(w.c),
    output:
        rel(evidence.register_file(C)),
    log:
        rel(paths.log_file(C, "99-evidence")),
    shell:
        (f"{PY} -m lib.evidence build {{wildcards.c:q}} > {{log:q}} 2>&1" + ON_FAILURE)


rule evidence_seal:
    input:
        lambda w: [rel(p) for p in stages.outputs("90-report", w.c).values()],
        rel(evidence.register_file(C)),
    output:
        rel(evidence.seal_file(C)),
    log:
        rel(paths.log_file(C, "99-evidence-seal")),
    shell:
        (f"{PY} -m lib.evidence seal {{wildcards.c:q}} > {{log:q}} 2>&1" + ON_FAILURE)
