"""lib.pipeline runs a stage notebook with papermill (given only its own params sections and
files), renders HTML, and leaves no half-written notebook when a cell fails."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import nbformat
import pytest
import yaml

from lib import paths, pipeline


def _stage_notebook(path, body):
    nb = nbformat.v4.new_notebook()
    p = nbformat.v4.new_code_cell('params_file: str = "params/x.yaml"\ncrossing: str = "x"\n'
                                  'calibration: dict = {}')
    p.metadata["tags"] = ["parameters"]
    nb.cells = [nbformat.v4.new_markdown_cell("# test stage"), p, nbformat.v4.new_code_cell(body)]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, path)


@pytest.fixture
def fake_root(tmp_path, monkeypatch):
    (tmp_path / "notebooks").mkdir()
    (tmp_path / "params").mkdir()
    (tmp_path / "params" / "x.yaml").write_text(yaml.safe_dump({"crossing": "x",
                                                                "description": "from file"}))
    monkeypatch.setattr(paths, "ROOT", tmp_path)
    monkeypatch.setenv("WORKBENCH_DATA", str(tmp_path / "data"))
    return tmp_path


def test_run_stage_injects_params_and_renders_html(fake_root):
    _stage_notebook(fake_root / "notebooks" / "00-echo.ipynb",
                    "import json, pathlib\n"
                    "pathlib.Path('echo.json').write_text(json.dumps("
                    "{'crossing': crossing, 'params_file': params_file, 'clip': clip}))")
    out = pipeline.run_stage("00-echo", "x", clip="cam1")
    assert out == fake_root / "data" / "processed" / "x" / "notebooks" / "00-echo.cam1.ipynb"
    assert out.with_suffix(".html").read_text().lstrip().lower().startswith("<!doctype html")
    echo = json.loads((fake_root / "echo.json").read_text())  # cwd is the project root
    assert echo == {"crossing": "x", "params_file": "params/x.yaml", "clip": "cam1"}


def test_a_stage_is_given_only_its_sections_and_files(fake_root):
    """A DAG stage gets the crossing, its clip, its own validated section (schema defaults
    filled) and the rule's files, nothing else of the params file."""
    from lib import params

    got = pipeline.injected_parameters("40-trajectories", "x", "cam1")
    assert set(got) == {"crossing", "clip", "trajectory", "inputs", "outputs"}
    assert got["trajectory"] == params.load(fake_root / "params" / "x.yaml")["trajectory"]
    assert got["inputs"] == {"calibration": str(paths.calibration_file("x")),
                             "tracks": str(paths.tracks_file("x", "cam1"))}
    assert got["outputs"] == {"kinematics": str(paths.kinematics_file("x", "cam1"))}
    io = {"input": {"tracks": "a.parquet", "calibration": "c.json", "notebook": "nb.ipynb"},
          "output": {"kinematics": "k.parquet", "notebook": "o.ipynb", "html": "o.html"}}
    got = pipeline.injected_parameters("40-trajectories", "x", "cam1", io)
    assert got["inputs"] == {"tracks": "a.parquet", "calibration": "c.json"}  # the rule's files
    assert got["outputs"] == {"kinematics": "k.parquet"}
    rep = pipeline.injected_parameters("90-report", "x")
    assert set(rep) == {"crossing", "clips", "params", "inputs", "outputs"}
    assert rep["params"]["description"] == "from file"


def test_failing_cell_leaves_no_output_under_final_name(fake_root):
    _stage_notebook(fake_root / "notebooks" / "00-fail.ipynb", "raise ValueError('bad input: x')")
    import papermill as pm

    with pytest.raises(pm.PapermillExecutionError, match="bad input"):
        pipeline.run_stage("00-fail", "x")
    out = pipeline.executed_notebook("x", "00-fail")
    assert not out.exists() and not out.with_suffix(".html").exists()
    assert out.with_suffix(".failed.ipynb").exists()


def test_bad_params_fail_before_running(fake_root):
    (fake_root / "params" / "x.yaml").write_text("crossing: x\nnot_a_key: 1\n")
    _stage_notebook(fake_root / "notebooks" / "00-echo.ipynb", "1")
    from lib.params import ParamsError

    with pytest.raises(ParamsError, match="not_a_key"):
        pipeline.run_stage("00-echo", "x")


def test_snakemake_dag_dry_run():
    """The DAG of the shipped demo crossing resolves (snakemake --dry-run)."""
    exe = shutil.which("snakemake", path=str(paths.ROOT / ".venv" / "bin")) or shutil.which("snakemake")
    if exe is None:
        pytest.skip("snakemake not installed")
    if not (paths.ROOT / "params" / "demo.yaml").exists():
        pytest.skip("params/demo.yaml not shipped yet")
    r = subprocess.run([exe, "--dry-run", "--nolock", "--quiet", "--cores", "1", "--config", "crossings=demo"],
                       cwd=paths.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_slurm_profile_dry_run():
    """The shipped SLURM profile parses and resolves the DAG (no cluster needed for -n)."""
    exe = shutil.which("snakemake", path=str(paths.ROOT / ".venv" / "bin")) or shutil.which("snakemake")
    if exe is None:
        pytest.skip("snakemake not installed")
    r = subprocess.run([exe, "--profile", "profiles/slurm", "--dry-run", "--nolock", "--quiet",
                        "--config", "crossings=demo"],
                       cwd=paths.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("name", ["../../tmp/x", "$(touch pwned)", "a b", "x;rm -rf y", "..", ""])
def test_crossing_names_that_could_escape_data_or_reach_a_shell_are_refused(fake_root, name, capsys):
    _stage_notebook(fake_root / "notebooks" / "00-echo.ipynb", "1")
    assert pipeline.main(["00-echo", name]) == 2
    assert "not allowed" in capsys.readouterr().err
    assert not (fake_root / "pwned").exists() and not (fake_root / "data").exists()
    with pytest.raises(paths.InvalidName):
        paths.processed_dir(name)
    assert pipeline.main(["00-echo", "x", "--clip", name]) == 2


def test_stage_names_cannot_point_outside_notebooks(fake_root, capsys):
    assert pipeline.main(["../../etc/x", "x"]) == 2
    assert "not a stage notebook name" in capsys.readouterr().err


def test_snakefile_refuses_a_crossing_name_with_shell_characters(tmp_path):
    exe = shutil.which("snakemake", path=str(paths.ROOT / ".venv" / "bin")) or shutil.which("snakemake")
    if exe is None:
        pytest.skip("snakemake not installed")
    marker = tmp_path / "pwned"
    r = subprocess.run([exe, "--dry-run", "--nolock", "--quiet", "--cores", "1", "--config",
                        f"crossings=$(touch {marker})"],
                       cwd=paths.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "not allowed" in r.stdout + r.stderr
    assert not marker.exists()


def test_a_failing_stage_ends_with_its_one_line_cause(fake_root, capsys):
    """The Snakefile shows the log's last line on the console when a stage fails."""
    _stage_notebook(fake_root / "notebooks" / "00-fail.ipynb",
                    "raise ValueError('points.csv: row 3: u is not a number')")
    assert pipeline.main(["00-fail", "x", "--clip", "cam1"]) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == "error: 00-fail (x/cam1) failed: ValueError: points.csv: row 3: u is not a number"


def test_workbench_data_moves_every_output_of_the_dag(tmp_path):
    exe = shutil.which("snakemake", path=str(paths.ROOT / ".venv" / "bin")) or shutil.which("snakemake")
    if exe is None:
        pytest.skip("snakemake not installed")
    import os

    env = dict(os.environ, WORKBENCH_DATA=str(tmp_path))
    r = subprocess.run([exe, "--dry-run", "--nolock", "--printshellcmds", "--cores", "1",
                        "--config", "crossings=demo"],
                       cwd=paths.ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    outs = []
    for line in r.stdout.splitlines():
        if line.startswith(("    output:", "    log:")):
            outs += [s.strip() for s in line.split(":", 1)[1].split(",")]
    assert len(outs) > 30
    assert all(o.startswith(str(tmp_path)) for o in outs), [o for o in outs if not o.startswith(str(tmp_path))]


def test_every_dag_notebook_declares_what_its_stage_is_given():
    """The `parameters` cell of each DAG notebook names every parameter lib.pipeline injects
    (papermill would otherwise add undeclared ones silently) and no ``params_file``: a stage
    notebook never reads the params file itself."""
    import ast

    from lib import params, stages

    P = params.load(paths.params_file("demo"))
    for name, st in stages.STAGES.items():
        nb = nbformat.read(paths.ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
        cell = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
        assert len(cell) == 1, name
        declared = {n.target.id for n in ast.parse(cell[0].source).body
                    if isinstance(n, ast.AnnAssign)}
        given = set(stages.parameters(name, "demo", "cam1" if st.per_clip else None, P))
        assert given <= declared, (name, given - declared)
        assert "params_file" not in declared, name
        src = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
        assert "for_notebook" not in src and "params_file" not in src, name


def test_stage_files_live_under_the_data_folders(tmp_path, monkeypatch):
    from lib import params, stages

    monkeypatch.setenv("WORKBENCH_DATA", str(tmp_path))
    P = params.load(paths.params_file("demo"))
    for name, st in stages.STAGES.items():
        ins, outs = stages.files(name, "demo", "cam1" if st.per_clip else None, P)
        for f in [*ins.values(), *outs.values()]:
            for p in (f if isinstance(f, list) else [f]):
                assert str(p).startswith(str(tmp_path)), (name, p)


def test_stage_html_folds_code_and_the_report_leaves_it_out(tmp_path):
    """Stage notebooks render with each code cell folded under "code" (one click opens it);
    the report's HTML (no_input) has no code at all."""
    import nbformat

    from lib.pipeline import render_html

    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("# Title\n\nText."),
                                         nbformat.v4.new_code_cell("secret_name = 41 + 1")])
    src = tmp_path / "n.ipynb"
    nbformat.write(nb, src)
    folded = render_html(src, tmp_path / "n.html").read_text()
    assert folded.count('<details class="wb-code">') == 1 and "secret_name" in folded
    assert "Title" in folded
    bare = render_html(src, tmp_path / "r.html", no_input=True).read_text()
    assert "wb-code" not in bare.split("</style>")[-1] and "secret_name" not in bare
