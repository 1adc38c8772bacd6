"""Run one stage notebook for a crossing: papermill execution + HTML rendering.

Used by the Snakefile (one rule per stage) and usable by hand::

    python -m lib.pipeline 40-trajectories demo --clip cam1

loads and validates ``params/demo.yaml`` once and executes ``notebooks/40-trajectories.ipynb``
with only what that stage is given (:func:`lib.stages.parameters`): ``crossing``, ``clip`` (or
``clips``), the stage's own validated sections (here ``trajectory``) and its named ``inputs``
and ``outputs`` — the rule's ``{input}`` / ``{output}`` when the Snakefile passes them with
``--io``, else the same files from :mod:`lib.stages`. It writes
``data/processed/demo/notebooks/40-trajectories.cam1.ipynb`` and renders the ``.html`` beside
it. Both files are written atomically (temp file + rename), so an interrupted run leaves
no half-written notebook under the final name.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from . import params as params_mod
from . import paths, stages
from .provenance import atomic_path, write_text


def notebook_source(stage: str) -> Path:
    """``notebooks/<stage>.ipynb``; raises ``FileNotFoundError`` naming it when absent (or when
    ``stage`` is not a plain notebook stem such as ``40-trajectories``)."""
    if not re.match(r"^[0-9]{2}-[A-Za-z0-9-]+$", str(stage)):
        raise FileNotFoundError(f"{stage!r}: not a stage notebook name (NN-name, e.g. "
                                f"40-trajectories; see notebooks/)")
    nb = paths.ROOT / "notebooks" / f"{stage}.ipynb"
    if not nb.is_file():
        raise FileNotFoundError(f"{nb}: no such stage notebook")
    return nb


def executed_notebook(crossing: str, stage: str, clip: str | None = None) -> Path:
    """Where the executed copy of a stage notebook goes."""
    return paths.stage_notebook(crossing, stage, clip)


def injected_parameters(stage: str, crossing: str, clip: str | None = None,
                        io: dict | None = None) -> dict:
    """The papermill parameters of a stage run.

    The crossing's params file is loaded and validated here, once. A DAG stage
    (:data:`lib.stages.STAGES`) gets :func:`lib.stages.parameters`: ``crossing``, ``clip`` or
    ``clips``, its own sections, ``inputs`` and ``outputs`` (``io``: the rule's
    ``{"input": ..., "output": ...}``). A notebook outside the DAG gets ``crossing``, ``clip``
    (when given) and ``params_file`` (relative to the project root).
    """
    pf = paths.params_file(crossing)
    P = params_mod.load(pf)  # validate first: a bad params file fails here with key paths
    if stage in stages.STAGES:
        return stages.parameters(stage, crossing, clip, P, io)
    try:
        rel = str(paths.resolve(pf).relative_to(paths.ROOT))
    except ValueError:
        rel = str(pf)
    out = {"params_file": rel, "crossing": crossing}
    if clip is not None:
        out["clip"] = clip
    return out


#: nbconvert template folder (``collapsed``: JupyterLab's HTML with each code cell folded)
TEMPLATES = Path(__file__).resolve().parent / "templates"


def render_html(ipynb: Path, html: Path, no_input: bool = False) -> Path:
    """Render an executed notebook to standalone HTML (atomic write): code cells folded under
    a "code" line that opens them with a click (``lib/templates/collapsed``; a reader sees
    the text, tables and figures first), or left out (``no_input``: the report)."""
    import nbformat
    from nbconvert import HTMLExporter

    nb = nbformat.read(ipynb, as_version=4)
    exporter = HTMLExporter(template_name="collapsed", extra_template_basedirs=[str(TEMPLATES)])
    if no_input:
        exporter.exclude_input = True
        exporter.exclude_input_prompt = True
        exporter.exclude_output_prompt = True
    body, _ = exporter.from_notebook_node(nb)
    return write_text(html, body)


def run_stage(stage: str, crossing: str, clip: str | None = None, io: dict | None = None,
              html: Path | None = None, no_input: bool = False, log_output: bool = False) -> Path:
    """Execute a stage notebook with papermill and render it to HTML.

    ``io`` is the rule's ``{"input": {...}, "output": {...}}`` (see :func:`injected_parameters`).
    Returns the path of the executed notebook. Raises ``papermill.PapermillExecutionError``
    (with the failing cell's traceback) when a cell fails; the failed notebook is kept beside
    the target as ``<name>.failed.ipynb`` for inspection.
    """
    import papermill as pm

    src = notebook_source(stage)
    out = executed_notebook(crossing, stage, clip)
    parameters = injected_parameters(stage, crossing, clip, io)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        try:
            pm.execute_notebook(str(src), str(tmp), parameters=parameters, cwd=str(paths.ROOT),
                                kernel_name="python3", log_output=log_output, progress_bar=False)
        except Exception:
            failed = out.with_suffix(".failed.ipynb")
            if Path(tmp).exists():
                os.replace(tmp, failed)
                print(f"executed notebook with the error kept at {failed}", file=sys.stderr)
            raise
    render_html(out, html or out.with_suffix(".html"), no_input=no_input)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lib.pipeline", description=__doc__.split("\n\n")[0])
    ap.add_argument("stage", help="notebook stem, e.g. 10-calibrate-camera")
    ap.add_argument("crossing", help="crossing name (params/<crossing>.yaml)")
    ap.add_argument("--clip", default=None, help="clip stem for per-clip stages")
    ap.add_argument("--io", default=None, help='the rule\'s files as JSON: {"input": {...}, '
                    '"output": {...}} (default: the stage\'s files from lib.stages)')
    ap.add_argument("--html", default=None, help="HTML output (default beside the notebook)")
    ap.add_argument("--no-input", action="store_true", help="hide code cells in the HTML")
    ap.add_argument("--log-output", action="store_true", help="stream cell output to the log")
    a = ap.parse_args(argv)
    try:
        paths.check_name(a.crossing)
        if a.clip is not None:
            paths.check_name(a.clip, "clip")
        io = json.loads(a.io) if a.io else None
        run_stage(a.stage, a.crossing, a.clip, io, Path(a.html) if a.html else None,
                  a.no_input, a.log_output)
    except (params_mod.ParamsError, paths.InvalidName, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a failing cell: its exception is the one-line cause
        import traceback

        traceback.print_exc()
        print(f"error: {failure_line(a.stage, a.crossing, a.clip, exc)}", file=sys.stderr)
        return 1
    return 0


def failure_line(stage: str, crossing: str, clip: str | None, exc: BaseException) -> str:
    """One line saying which stage failed and why (the last line of the console message).

    For a failing notebook cell (``papermill.PapermillExecutionError``) the cause is the cell's
    exception (``ename: evalue``), e.g. ``CalibrationError: .../points.csv: ...``.
    """
    where = f"{stage} ({crossing}{'/' + clip if clip else ''})"
    ename, evalue = getattr(exc, "ename", None), getattr(exc, "evalue", None)
    cause = f"{ename}: {evalue}" if ename else f"{type(exc).__name__}: {exc}"
    cause = " ".join(str(cause).split())
    return f"{where} failed: {cause}"


if __name__ == "__main__":
    sys.exit(main())
