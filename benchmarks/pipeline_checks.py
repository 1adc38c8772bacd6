"""Pipeline checks (raw immutability, resumability) for one crossing, measured end to end.

1. raw immutability: SHA-256 of every file under ``data/raw/<c>`` after the raw folder exists
   (rendered first with the simulate rule when absent) and again after every later Snakemake
   run; any added, removed or changed file is listed.
2. no-op rerun: a second ``snakemake --cores N --config crossings=<c>`` with nothing changed
   must print "Nothing to be done"; otherwise the rules that ran and Snakemake's reasons are
   printed.
3. params scope: the smoother bandwidth in the ``trajectory`` section of ``params/<c>.yaml``
   is changed IN PLACE (the Snakefile reads that file) inside try/finally, which restores the
   original bytes (checked by SHA-256); ``snakemake --dry-run``, ``--list-changes params`` and
   ``--summary`` show what would rerun; none of simulate / calibrate / detect / track may.
4. determinism and resume: the data artefacts (``.parquet .json .csv .yaml .xlsx`` under
   ``data/interim/<c>`` and ``data/processed/<c>``, not executed notebooks, HTML or figures)
   of the full run are the reference. interim/processed of <c> are deleted (raw never) and the
   pipeline is run again uninterrupted (determinism), then deleted again and run in a new
   process group that is SIGKILLed (with every descendant, including Jupyter kernels, which
   run in their own sessions) a few seconds after the ``--kill-rule`` job (default
   track_vehicles) has started; the stale Snakemake lock files of the killed run (only
   those) are removed and the run resumed with ``--rerun-incomplete``. Artefacts are
   compared byte for byte; files that differ are compared by content (parquet data vs.
   key-value metadata, JSON key paths, xlsx zip members, CSV lines) and the earliest stage
   with a difference is named.

With ``--fresh`` and no ``data/raw/<c>`` yet, the raw folder is instead rendered inside the
first full run (one Snakemake invocation, as ``make demo`` does on a fresh clone), which is
the case where a Snakefile whose job inputs depend on whether raw/<c> exists fails check 2.

Usage (from the repository root; takes ~3 full pipeline runs of the crossing)::

    .venv/bin/python benchmarks/pipeline_checks.py sim-brake4-60 [--cores 2]
    .venv/bin/python benchmarks/pipeline_checks.py demo --skip resume
    .venv/bin/python benchmarks/pipeline_checks.py sim-const50-0 --fresh --skip determinism

Logs of every Snakemake call go to ``benchmarks/out/pipeline_checks/<c>/``, the measured
results to ``benchmarks/out/pipeline_checks/<c>/results.json``. Exit status 0 when every
check passed, 1 otherwise. Do not run it while another Snakemake process works on the same
crossing: it deletes and rebuilds ``data/interim/<c>`` and ``data/processed/<c>``.

Standard library only (PyYAML and pyarrow from the venv are imported lazily: PyYAML to edit
the params file, pyarrow only to explain a parquet byte difference).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = ROOT / ".venv" / "bin"
SNAKEMAKE = str(VENV_BIN / "snakemake") if (VENV_BIN / "snakemake").exists() else "snakemake"

ARTEFACT_SUFFIXES = {".parquet", ".json", ".csv", ".yaml", ".xlsx"}
EXCLUDED_DIRS = {"notebooks", "figures"}
UPSTREAM_RULES = ("simulate", "simulate_scene_notebook", "calibrate_camera", "detect_vehicles",
                  "track_vehicles")
# artefact name pattern -> producing stage, in pipeline order (earliest difference = culprit)
STAGES = [
    (r"calibration\.json$", "10 calibrate_camera"),
    (r"\.detections\.parquet$", "20 detect_vehicles"),
    (r"\.tracks\.parquet$", "30 track_vehicles"),
    (r"\.kinematics\.parquet$", "40 trajectories"),
    (r"smoothing(_sweep\.csv|\.recommended\.yaml)$", "45 smoothing_sweep"),
    (r"gnss_alignment\.json$", "50 align_gnss"),
    (r"validation\.json$", "60 validate_simulation"),
    (r"events(\.rejected)?\.(csv|xlsx)$", "70 braking_events"),
    (r"summary\.json$", "80 braking_statistics"),
]
SMOOTHER_BANDWIDTH = {"butterworth": "cutoff_hz", "spline": "lam", "savgol": "window_s",
                      "rts": "jerk_ms3"}


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------
def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def hash_tree(d: Path) -> dict[str, str]:
    """{relative path: sha256} of every regular file under ``d`` (hidden files included)."""
    out = {}
    if not d.exists():
        return out
    for dirpath, _dirs, files in os.walk(d):
        for name in files:
            p = Path(dirpath) / name
            if p.is_file() and not p.is_symlink():
                out[str(p.relative_to(d))] = sha256(p)
    return dict(sorted(out.items()))


def mtimes(d: Path) -> dict[str, int]:
    return {str(p.relative_to(d)): p.stat().st_mtime_ns for p in d.rglob("*") if p.is_file()}


def diff_maps(a: dict, b: dict) -> dict[str, list[str]]:
    return {"added": sorted(set(b) - set(a)), "removed": sorted(set(a) - set(b)),
            "changed": sorted(k for k in set(a) & set(b) if a[k] != b[k])}


def artefact_files(c: str) -> list[Path]:
    files = []
    for base in (ROOT / "data" / "interim" / c, ROOT / "data" / "processed" / c):
        if not base.exists():
            continue
        for p in base.rglob("*"):
            rel = p.relative_to(base)
            if p.is_file() and p.suffix in ARTEFACT_SUFFIXES and not (
                    set(rel.parts[:-1]) & EXCLUDED_DIRS):
                files.append(p)
    return sorted(files)


def code_fingerprint(c: str) -> dict[str, str]:
    """sha256 of everything a stage's result depends on besides raw data: lib/ (with the
    schemas), the stage notebooks, the Snakefile and workflow/, params/<c>.yaml. If it changes
    while the checks run (someone edits code), artefact comparisons mean nothing."""
    files = [ROOT / "Snakefile", ROOT / "params" / f"{c}.yaml"]
    for d, pat in (("lib", "*.py"), ("lib", "*.json"), ("notebooks", "*.ipynb"),
                   ("workflow", "*")):
        files += [p for p in (ROOT / d).rglob(pat) if p.is_file() and "__pycache__" not in p.parts]
    return {str(p.relative_to(ROOT)): sha256(p) for p in sorted(set(files)) if p.exists()}


def hash_artefacts(c: str) -> dict[str, str]:
    return {str(p.relative_to(ROOT)): sha256(p) for p in artefact_files(c)}


def all_files(c: str) -> set[str]:
    out = set()
    for base in (ROOT / "data" / "interim" / c, ROOT / "data" / "processed" / c):
        if base.exists():
            out |= {str(p.relative_to(ROOT)) for p in base.rglob("*") if p.is_file()}
    return out


def _rel(p: Path) -> str:
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return str(p)


def temp_leftovers(c: str) -> list[str]:
    """Hidden files under interim/processed of <c>: lib.provenance's atomic writes use
    '.<name>.XXXX<suffix>' temp files beside the target, which a SIGKILL leaves behind."""
    return sorted(f for f in all_files(c) if Path(f).name.startswith("."))


def stage_of(path: str) -> str:
    for pat, stage in STAGES:
        if re.search(pat, path):
            return stage
    return "?"


def stage_rank(stage: str) -> int:
    return next((i for i, (_p, s) in enumerate(STAGES) if s == stage), len(STAGES))


def job_stats(text: str) -> dict[str, int]:
    """The 'Job stats' table of a Snakemake run or dry run: {rule: count} (without 'total')."""
    m = re.search(r"Job stats:\n.*?\n-+\s+-+\n(.*?)\n\s*total\s+\d+", text, re.S)
    if not m:
        return {}
    out = {}
    for line in m.group(1).splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            out[parts[0]] = int(parts[1])
    return out


def rules_started(text: str) -> list[str]:
    return re.findall(r"^\s*(?:local)?rule (\w+):", text, re.M)


def rules_finished(text: str) -> list[str]:
    return re.findall(r"Finished jobid: \d+ \(Rule: (\w+)\)", text)


def reasons(text: str) -> dict[str, str]:
    """{rule: reason} from the job blocks Snakemake prints."""
    out = {}
    for m in re.finditer(r"^\s*(?:local)?rule (\w+):\n(.*?)(?=^\S|\Z)", text, re.M | re.S):
        r = re.search(r"reason: (.*)", m.group(2))
        if r and m.group(1) not in out:
            out[m.group(1)] = r.group(1).strip()
    return out


def nothing_to_do(text: str) -> bool:
    return "Nothing to be done" in text


def is_upstream(rule: str) -> bool:
    return rule.startswith("simulate") or rule in UPSTREAM_RULES


class Runner:
    """Runs Snakemake in the repository root and keeps every log."""

    def __init__(self, crossing: str, cores: int, outdir: Path):
        self.c = crossing
        self.cores = cores
        self.outdir = outdir
        self.n = 0

    def cmd(self, *extra: str) -> list[str]:
        # targets and options go before --config, which takes every following word
        return [SNAKEMAKE, "--cores", str(self.cores), *extra, "--config", f"crossings={self.c}"]

    def log_path(self, name: str) -> Path:
        self.n += 1
        return self.outdir / f"{self.n:02d}-{name}.log"

    def run(self, name: str, *extra: str, check: bool = True) -> tuple[int, str, float]:
        cmd = self.cmd(*extra)
        log = self.log_path(name)
        print(f"  $ snakemake {' '.join(cmd[1:])}   (log {_rel(log)})", flush=True)
        t0 = time.monotonic()
        p = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
        dt = time.monotonic() - t0
        log.write_text(p.stdout)
        if check and p.returncode != 0:
            tail = "\n".join(p.stdout.splitlines()[-40:])
            raise RuntimeError(f"snakemake {name} failed (rc {p.returncode}); log {log}\n{tail}")
        return p.returncode, p.stdout, dt


# ------------------------------------------------------------------------------------------
# process-tree kill (only the processes this script started)
# ------------------------------------------------------------------------------------------
def _ppid_map() -> dict[int, int]:
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                out[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    return out


def descendants(pid: int) -> list[int]:
    pp = _ppid_map()
    children: dict[int, list[int]] = {}
    for p, q in pp.items():
        children.setdefault(q, []).append(p)
    out, todo = [], [pid]
    while todo:
        for ch in children.get(todo.pop(), []):
            out.append(ch)
            todo.append(ch)
    return out


def alive(pid: int) -> bool:
    try:
        st = Path(f"/proc/{pid}/stat").read_text()
        return st.rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def kill_tree(proc: subprocess.Popen) -> list[int]:
    """SIGKILL the process group of ``proc`` and every descendant (Jupyter kernels start their
    own sessions, so the group alone would leave them running). Returns the killed pids."""
    pids = [proc.pid] + descendants(proc.pid)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    proc.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.2)
    return pids


# ------------------------------------------------------------------------------------------
# explaining differences
# ------------------------------------------------------------------------------------------
def _json_paths(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                out.append(f"{prefix}/{k} (only in {'new' if k in b else 'ref'})")
            else:
                out += _json_paths(a[k], b[k], f"{prefix}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += _json_paths(x, y, f"{prefix}[{i}]")
        return out
    if a != b:
        if isinstance(a, float) and isinstance(b, float):
            return [f"{prefix} ({a!r} vs {b!r}, rel {abs(a - b) / max(abs(a), abs(b), 1e-300):.1e})"]
        return [f"{prefix} ({str(a)[:60]!r} vs {str(b)[:60]!r})"]
    return []


EQUIVALENT = "EQUIVALENT:"  # prefix of an explanation that means "same content, other bytes"


def _xlsx_cells(ref: Path, new: Path) -> str:
    """Compare every cell value of two workbooks (openpyxl from the venv, lazily)."""
    import openpyxl

    wa = openpyxl.load_workbook(ref, read_only=True, data_only=True)
    wb = openpyxl.load_workbook(new, read_only=True, data_only=True)
    if wa.sheetnames != wb.sheetnames:
        return f"sheets differ: {wa.sheetnames} vs {wb.sheetnames}"
    bad = []
    for name in wa.sheetnames:
        ra = [tuple(r) for r in wa[name].iter_rows(values_only=True)]
        rb = [tuple(r) for r in wb[name].iter_rows(values_only=True)]
        if ra != rb:
            bad.append(name)
    if not bad:
        return f"{EQUIVALENT} cell values of all sheets identical"
    return f"cell values differ in sheets {bad}"


def explain(ref: Path, new: Path) -> str:
    """One line saying where two versions of an artefact differ."""
    suf = ref.suffix
    try:
        if suf == ".json":
            paths = _json_paths(json.loads(ref.read_text()), json.loads(new.read_text()))
            prov = [p for p in paths if p.startswith("/provenance")]
            return (f"JSON differs at {len(paths)} key path(s) ({len(prov)} under /provenance): "
                    + "; ".join(paths[:6]))
        if suf == ".xlsx":
            with zipfile.ZipFile(ref) as za, zipfile.ZipFile(new) as zb:
                ma = {n: hashlib.sha256(za.read(n)).hexdigest() for n in za.namelist()}
                mb = {n: hashlib.sha256(zb.read(n)).hexdigest() for n in zb.namelist()}
                info_a = {i.filename: i.date_time for i in za.infolist()}
                info_b = {i.filename: i.date_time for i in zb.infolist()}
            d = diff_maps(ma, mb)
            members = d["changed"] + d["added"] + d["removed"]
            if not members:
                stamp = "zip member timestamps differ" if info_a != info_b else "zip container differs"
                return f"{EQUIVALENT} xlsx: every member identical ({stamp}); cell values identical"
            cells = [m for m in members if not m.startswith("docProps/")]
            stamps = " and zip member timestamps" if info_a != info_b else ""
            if not cells:
                return (f"{EQUIVALENT} xlsx members differ only in {members} (the workbook's "
                        f"dcterms:created/modified save time, openpyxl sets it on every save)"
                        f"{stamps}; every sheet is byte-identical, so cell values are identical")
            return f"xlsx members differ: {members}{stamps}; " + _xlsx_cells(ref, new)
        if suf == ".parquet":
            import pyarrow.parquet as pq  # venv; only to explain a difference

            ta, tb = pq.read_table(ref), pq.read_table(new)
            data_same = ta.replace_schema_metadata(None).equals(tb.replace_schema_metadata(None))
            mda = {k.decode(): v for k, v in (ta.schema.metadata or {}).items()}
            mdb = {k.decode(): v for k, v in (tb.schema.metadata or {}).items()}
            md_keys = [k for k in set(mda) | set(mdb) if mda.get(k) != mdb.get(k)]
            msg = f"parquet data {'IDENTICAL' if data_same else 'DIFFERENT'}"
            if data_same and not md_keys:
                return f"{EQUIVALENT} parquet data and key-value metadata identical (encoding differs)"
            if not data_same and ta.schema == tb.schema and ta.num_rows == tb.num_rows:
                cols = [n for n in ta.column_names if not ta[n].equals(tb[n])]
                msg += f" (columns {cols})"
            elif not data_same:
                msg += f" (rows {ta.num_rows} vs {tb.num_rows})"
            if md_keys:
                sub = []
                for k in md_keys:
                    try:
                        sub += [f"{k}{p}" for p in _json_paths(json.loads(mda.get(k, b"null")),
                                                                json.loads(mdb.get(k, b"null")))]
                    except ValueError:
                        sub.append(k)
                msg += f"; metadata differs: {sub[:6]}"
            return msg
        la, lb = ref.read_text().splitlines(), new.read_text().splitlines()
        bad = [i for i, (x, y) in enumerate(zip(la, lb)) if x != y]
        if len(la) != len(lb):
            return f"text: {len(la)} vs {len(lb)} lines"
        return (f"text: {len(bad)} of {len(la)} lines differ; first line {bad[0] + 1}: "
                f"{la[bad[0]][:80]!r} vs {lb[bad[0]][:80]!r}")
    except Exception as exc:  # explaining must never hide the main result
        return f"(could not explain: {exc!r})"


def compare_artefacts(ref_hashes: dict, ref_dir: Path, new_hashes: dict) -> dict:
    """Byte comparison + explanation; ``ref_dir`` holds a copy of the reference artefacts."""
    d = diff_maps(ref_hashes, new_hashes)
    details = {f: explain(ref_dir / f, ROOT / f) for f in d["changed"]}
    stages = sorted({stage_of(f) for f in d["changed"] + d["added"] + d["removed"]},
                    key=stage_rank)
    real = d["added"] + d["removed"] + [f for f in d["changed"]
                                         if not details[f].startswith(EQUIVALENT)]
    real_stages = sorted({stage_of(f) for f in real}, key=stage_rank)
    return {"identical": not any(d.values()), "equivalent": not real,
            "n_files": len(ref_hashes), **d, "details": details,
            "content_differs": sorted(real), "stages_with_differences": stages,
            "earliest_stage": stages[0] if stages else None,
            "earliest_stage_content": real_stages[0] if real_stages else None}


def verdict(cmp_: dict) -> str:
    if cmp_["identical"]:
        return f"all {cmp_['n_files']} byte-identical"
    n_eq = len(cmp_["changed"]) - len([f for f in cmp_["content_differs"] if f in cmp_["changed"]])
    if cmp_["equivalent"]:
        return (f"{cmp_['n_files'] - n_eq} byte-identical, {n_eq} same content other bytes "
                f"({', '.join(Path(f).name for f in cmp_['changed'])})")
    return (f"{len(cmp_['content_differs'])} differ in content "
            f"({', '.join(Path(f).name for f in cmp_['content_differs'])}); earliest stage "
            f"{cmp_['earliest_stage_content']}")


def snapshot(files: dict, dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    for f in files:
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dest / f)


def wipe_outputs(c: str) -> None:
    for base in (ROOT / "data" / "interim" / c, ROOT / "data" / "processed" / c):
        if base.exists():
            shutil.rmtree(base)


# ------------------------------------------------------------------------------------------
# the checks
# ------------------------------------------------------------------------------------------
def check_raw(raw_before: dict, c: str, label: str, res: dict) -> None:
    now = hash_tree(ROOT / "data" / "raw" / c)
    d = diff_maps(raw_before, now)
    ok = not any(d.values())
    res["raw"]["after"].append({"after": label, "identical": ok, **d})
    print(f"  raw/{c}: {len(now)} files, {'byte-identical' if ok else 'CHANGED ' + str(d)}"
          f" after {label}", flush=True)


def touch_smoothing(runner: Runner, c: str, res: dict, param: str | None) -> None:
    import yaml  # venv (PyYAML): the params file is YAML

    pf = ROOT / "params" / f"{c}.yaml"
    original = pf.read_bytes()
    h0 = hashlib.sha256(original).hexdigest()
    data = yaml.safe_load(original.decode("utf-8"))
    schema = json.loads((ROOT / "lib" / "schemas" / "trajectory.json").read_text())["properties"]
    traj = data.get("trajectory") or {}
    if param:
        key, _, val = param.partition("=")
        keys = key.split(".")
        if keys[0] != "trajectory":
            raise SystemExit("--param must name a trajectory.* key")
    else:
        smoother = traj.get("smoother", schema["smoother"]["default"])
        sub = SMOOTHER_BANDWIDTH[smoother]
        keys, val = ["trajectory", smoother, sub], None
    node = schema
    cur = traj
    for k in keys[1:-1]:
        cur = cur.get(k) or {}
        node = node[k]["properties"]
    old = cur.get(keys[-1], node[keys[-1]].get("default"))
    new = yaml.safe_load(val) if val else (round(old * 1.5, 6) if old else 1.0)
    # set it
    tgt = data
    for k in keys[:-1]:
        if not isinstance(tgt.get(k), dict):  # absent or null section
            tgt[k] = {}
        tgt = tgt[k]
    tgt[keys[-1]] = new
    where = ".".join(keys)
    out = {"param": where, "old": old, "new": new}
    # --list-changes params also lists some files with nothing changed (seen with Snakemake
    # 9.27: every stage's .html and 90-report.ipynb); take that baseline first
    _, lc0, _ = runner.run("baseline-list-changes-params", "--list-changes", "params")
    print(f"  editing params/{c}.yaml in place: {where}: {old} -> {new}", flush=True)
    try:
        pf.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
        _, dry, _ = runner.run("touch-dry-run", "--dry-run")
        _, lc, _ = runner.run("touch-list-changes-params", "--list-changes", "params")
        _, summ, _ = runner.run("touch-summary", "--summary")
    finally:
        pf.write_bytes(original)
        restored = hashlib.sha256(pf.read_bytes()).hexdigest() == h0
        print(f"  params/{c}.yaml restored: {'byte-identical (sha256 ' + h0[:12] + ')' if restored else 'NOT IDENTICAL'}",
              flush=True)
    jobs = job_stats(dry)
    def listed(text):
        return set(l.strip() for l in text.splitlines() if l.strip().startswith(("data/", "logs/")))
    baseline = sorted(listed(lc0))
    changed = sorted(listed(lc) - listed(lc0))
    summ_lines = [l for l in summ.splitlines() if "\t" in l]
    pending = sorted(l.split("\t")[0] for l in summ_lines[1:] if l.split("\t")[-1].strip() != "no update")
    bad = sorted(r for r in jobs if is_upstream(r))
    pending_upstream = [f for f in pending if stage_rank(stage_of(f)) <= stage_rank("30 track_vehicles")
                        or re.search(r"/notebooks/(05|10|20|30)-", f)]
    out.update(restored=restored, would_run=jobs, reasons=reasons(dry),
               list_changes_params=changed, list_changes_params_baseline=baseline, summary_pending=pending,
               summary_header=summ_lines[0] if summ_lines else None,
               upstream_would_run=bad, summary_pending_upstream=pending_upstream,
               ok=bool(jobs) and "trajectories" in jobs and not bad and not pending_upstream
               and restored)
    print(f"  would run: {', '.join(f'{k} x{v}' if v > 1 else k for k, v in jobs.items())}")
    print(f"  --list-changes params (new entries; {len(baseline)} listed even before the edit): {changed}")
    print(f"  --summary: {len(pending)} files with plan 'update pending', data artefacts among them: "
          f"{[f for f in pending if '/notebooks/' not in f]}; upstream (05-30) among them: "
          f"{pending_upstream or 'none'}")
    _, after, _ = runner.run("touch-restored-dry-run", "--dry-run")
    out["after_restore_nothing_to_do"] = nothing_to_do(after)
    print(f"  after restoring: dry run says {'Nothing to be done' if nothing_to_do(after) else 'WORK: ' + str(job_stats(after))}")
    res["touch"] = out


def incomplete_markers(c: str) -> list[str]:
    """Output files of <c> that Snakemake has marked incomplete (.snakemake/incomplete holds
    one file per output, named by the base64 of its path)."""
    import base64

    d = ROOT / ".snakemake" / "incomplete"
    out = []
    for f in (d.iterdir() if d.exists() else []):
        try:
            name = base64.urlsafe_b64decode(f.name + "=" * (-len(f.name) % 4)).decode()
        except ValueError:
            continue
        if f"/{c}/" in name:
            out.append(name)
    return sorted(out)


def _lock_is_ours(lock: Path, c: str) -> bool:
    """True when a Snakemake lock file names data files of crossing ``c`` and of no other."""
    try:
        text = lock.read_text()
    except OSError:
        return False
    crossings = set(re.findall(r"data/(?:raw|interim|processed)/([^/\s]+)/", text))
    return crossings == {c}


def killed_run(runner: Runner, c: str, kill_rule: str, kill_delay: float, timeout: float,
               res: dict) -> None:
    locks_dir = ROOT / ".snakemake" / "locks"
    locks_before = set(os.listdir(locks_dir)) if locks_dir.exists() else set()
    cmd = runner.cmd()
    log = runner.log_path("killed-run")
    print(f"  $ snakemake {' '.join(cmd[1:])}  (new process group; SIGKILL {kill_delay:g} s "
          f"after '{kill_rule}' starts; log {_rel(log)})", flush=True)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    lines: list[str] = []
    started = threading.Event()
    pat = re.compile(rf"^\s*(?:local)?rule {re.escape(kill_rule)}:")

    def reader():
        for line in proc.stdout:
            lines.append(line)
            if pat.match(line):
                started.set()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    t0 = time.monotonic()
    got = started.wait(timeout)
    t_start = time.monotonic() - t0
    info = {"kill_rule": kill_rule, "rule_started": got}
    if got:
        time.sleep(kill_delay)
    finished_before = rules_finished("".join(lines))
    if proc.poll() is None:
        pids = kill_tree(proc)
        info.update(killed=True, killed_pids=len(pids),
                    survivors=[p for p in pids if alive(p)])
    else:
        info.update(killed=False)
    th.join(5)
    text = "".join(lines)
    log.write_text(text + f"\n### KILLED by pipeline_checks.py (SIGKILL to process group and "
                          f"descendants) at t={time.monotonic() - t0:.1f} s\n")
    info.update(t_rule_start_s=round(t_start, 1), t_kill_s=round(time.monotonic() - t0, 1),
                finished_before_kill=rules_finished(text),
                running_at_kill=[r for r in rules_started(text) if r not in rules_finished(text)])
    info["mid_stage"] = bool(got and info.get("killed")
                             and kill_rule in info["running_at_kill"])
    print(f"  '{kill_rule}' started at {t_start:.1f} s; killed at {info['t_kill_s']} s; "
          f"finished before the kill: {info['finished_before_kill']}; running: "
          f"{info['running_at_kill']}; survivors {info.get('survivors')}", flush=True)
    info["incomplete_markers"] = incomplete_markers(c)
    # leftovers (temp files of atomic writes, half-written outputs) in interim/processed
    info["files_after_kill"] = sorted(all_files(c))
    info["temp_leftovers_after_kill"] = temp_leftovers(c)
    print(f"  temp files of interrupted atomic writes left by the kill: "
          f"{info['temp_leftovers_after_kill'] or 'none'}")
    # stale locks of the killed run only: lock files that appeared after it started and list
    # files of crossing <c> only (another crossing's Snakemake keeps its locks; never --unlock)
    new_locks = sorted(n for n in (set(os.listdir(locks_dir)) if locks_dir.exists() else set())
                       - locks_before if _lock_is_ours(locks_dir / n, c))
    for name in new_locks:
        (locks_dir / name).unlink(missing_ok=True)
    info["stale_locks_removed"] = new_locks
    print(f"  removed the killed run's stale lock files {new_locks}; outputs marked incomplete: "
          f"{[Path(f).name for f in info['incomplete_markers']]}")
    _, out, dt = runner.run("resume-rerun-incomplete", "--rerun-incomplete")
    info.update(resume_s=round(dt, 1), resume_ran=rules_finished(out),
                resume_reasons=reasons(out))
    info["resume_redid_finished"] = sorted(set(info["resume_ran"]) & set(info["finished_before_kill"]))
    print(f"  resume ran {info['resume_ran']} in {dt:.0f} s; reran already finished stages: "
          f"{info['resume_redid_finished'] or 'none'}", flush=True)
    res["kill"] = info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("crossing", nargs="?", default="demo", help="params/<crossing>.yaml (default demo)")
    ap.add_argument("--cores", type=int, default=2, help="snakemake --cores (default 2)")
    ap.add_argument("--kill-rule", default="track_vehicles",
                    help="SIGKILL the run --kill-delay seconds after this rule's job starts "
                         "(default track_vehicles)")
    ap.add_argument("--kill-delay", type=float, default=3.0, help="seconds (default 3)")
    ap.add_argument("--kill-timeout", type=float, default=3600.0,
                    help="give up waiting for --kill-rule after this many seconds")
    ap.add_argument("--param", default=None,
                    help="trajectory key to touch, e.g. trajectory.butterworth.cutoff_hz=0.8 "
                         "(default: the bandwidth key of the active smoother x 1.5)")
    ap.add_argument("--fresh", action="store_true",
                    help="when data/raw/<c> is absent, let the first full run render it in "
                         "the same Snakemake invocation (what `make demo` does on a fresh "
                         "clone) instead of rendering it first with its own call")
    ap.add_argument("--skip", action="append", default=[],
                    choices=["noop", "touch", "determinism", "resume"])
    a = ap.parse_args(argv)
    c = a.crossing
    if not (ROOT / "params" / f"{c}.yaml").exists():
        print(f"params/{c}.yaml: no such crossing", file=sys.stderr)
        return 2
    outdir = ROOT / "benchmarks" / "out" / "pipeline_checks" / c
    outdir.mkdir(parents=True, exist_ok=True)
    for old in outdir.glob("*.log"):
        old.unlink()
    runner = Runner(c, a.cores, outdir)
    raw = ROOT / "data" / "raw" / c
    res: dict = {"crossing": c, "cores": a.cores, "snakemake": SNAKEMAKE,
                 "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "raw": {"after": []}, "runs": {}}
    t_all = time.monotonic()
    code0 = code_fingerprint(c)

    def code_check(label: str) -> bool:
        d = diff_maps(code0, code_fingerprint(c))
        changed = d["added"] + d["removed"] + d["changed"]
        res.setdefault("code_changes", {})[label] = changed
        if changed:
            print(f"  WARNING: code/params changed since the checks started ({label}): {changed}"
                  " -- artefact differences may come from these edits, not from the pipeline")
        return not changed

    print(f"== 0. raw folder data/raw/{c}", flush=True)
    fresh = a.fresh and not raw.exists()
    res["fresh"] = fresh
    if fresh:
        print("  absent; --fresh: the full run renders it in the same Snakemake invocation "
              "(as `make demo` on a fresh clone); hashed right after that run")
    elif not raw.exists():
        _, out, dt = runner.run("render-raw", str(raw.relative_to(ROOT)))
        res["raw"]["rendered_s"] = round(dt, 1)
        print(f"  rendered in {dt:.0f} s")
    if fresh:
        _, out, dt = runner.run("fresh-full-run")
        res["runs"]["full"] = {"s": round(dt, 1), "ran": rules_finished(out),
                               "nothing_to_do": nothing_to_do(out)}
        print(f"  fresh full run {dt:.0f} s; ran {rules_finished(out)}")
    raw_before = hash_tree(raw)
    raw_mtimes = mtimes(raw)
    res["raw"]["n_files"] = len(raw_before)
    res["raw"]["bytes"] = sum((raw / f).stat().st_size for f in raw_before)
    (outdir / "raw.sha256").write_text("".join(f"{h}  {f}\n" for f, h in raw_before.items()))
    print(f"  {len(raw_before)} files, {res['raw']['bytes']} bytes hashed "
          f"(benchmarks/out/pipeline_checks/{c}/raw.sha256)")

    print("== 1. full run (reference)", flush=True)
    if not fresh:
        _, out, dt = runner.run("full-run")
        res["runs"]["full"] = {"s": round(dt, 1), "ran": rules_finished(out),
                               "nothing_to_do": nothing_to_do(out)}
        print(f"  {dt:.0f} s; ran {rules_finished(out) or 'nothing'}")
        check_raw(raw_before, c, "full run", res)
    ref = hash_artefacts(c)
    ref_all = all_files(c)
    ref_dir = outdir / "reference"
    snapshot(ref, ref_dir)
    res["reference_artefacts"] = ref
    print(f"  {len(ref)} data artefacts hashed (copy in {ref_dir.relative_to(ROOT)})")

    if "noop" not in a.skip:
        print("== 2. second run, nothing changed", flush=True)
        _, out, dt = runner.run("second-run")
        ok = nothing_to_do(out)
        ev = [l for l in out.splitlines() if "Nothing to be done" in l]
        res["noop"] = {"ok": ok, "s": round(dt, 1), "evidence": ev, "ran": rules_finished(out),
                       "reasons": reasons(out)}
        print(f"  {dt:.1f} s; " + (f"snakemake: {ev[0].strip()!r}" if ok else
                                   f"DID WORK: {rules_finished(out)}"))
        for r, why in (reasons(out) if not ok else {}).items():
            print(f"    {r}: {why}")
        if not ok:  # then it was an extra uninterrupted run: compare with the reference
            res["noop"]["vs_reference"] = compare_artefacts(ref, ref_dir, hash_artefacts(c))
            _, out3, _ = runner.run("third-run")
            res["noop"]["third_run_nothing_to_do"] = nothing_to_do(out3)
            print(f"  a third run: {'Nothing to be done' if nothing_to_do(out3) else 'DID WORK: ' + str(rules_finished(out3))}")
        check_raw(raw_before, c, "second run", res)

    if "touch" not in a.skip:
        print("== 3. touching the smoothing parameter (trajectory section)", flush=True)
        try:
            touch_smoothing(runner, c, res, a.param)
        except Exception as exc:
            res["touch"] = {"ok": False, "error": repr(exc)}
            print(f"  FAILED: {exc}")

    if "determinism" not in a.skip:
        print("== 4a. determinism: delete interim/processed, second uninterrupted run", flush=True)
        wipe_outputs(c)
        _, out, dt = runner.run("uninterrupted-rerun")
        cmp_ = compare_artefacts(ref, ref_dir, hash_artefacts(c))
        res["determinism"] = {"s": round(dt, 1), **cmp_,
                              "code_unchanged": code_check("determinism")}
        print(f"  {dt:.0f} s; artefacts vs reference: {verdict(cmp_)}")
        for f, why in cmp_["details"].items():
            print(f"    {f}: {why}")
        check_raw(raw_before, c, "uninterrupted rerun", res)

    if "resume" not in a.skip:
        print("== 4b. kill mid-stage, resume with --rerun-incomplete", flush=True)
        wipe_outputs(c)
        killed_run(runner, c, a.kill_rule, a.kill_delay, a.kill_timeout, res)
        new = hash_artefacts(c)
        cmp_ = compare_artefacts(ref, ref_dir, new)
        res["resume"] = cmp_
        res["resume"]["code_unchanged"] = code_check("resume")
        now_files = all_files(c)
        left = sorted((now_files - ref_all) | set(temp_leftovers(c)))
        res["resume"]["unexpected_files"] = left
        res["resume"]["missing_files"] = sorted(ref_all - now_files)
        print(f"  artefacts vs reference: {verdict(cmp_)}")
        for f, why in cmp_["details"].items():
            print(f"    {f}: {why}")
        if left:
            print(f"  files not in the reference run (temp leftovers?): {left}")
        if res["resume"]["missing_files"]:
            print(f"  files of the reference run missing now: {res['resume']['missing_files']}")
        check_raw(raw_before, c, "killed + resumed run", res)
        _, out, _ = runner.run("after-resume")
        res["kill"]["after_resume_nothing_to_do"] = nothing_to_do(out)
        print(f"  one more run after the resume: {'Nothing to be done' if nothing_to_do(out) else 'DID WORK: ' + str(rules_finished(out))}")

    res["raw"]["mtimes_unchanged"] = mtimes(raw) == raw_mtimes
    res["total_s"] = round(time.monotonic() - t_all, 1)

    # ---------------------------------------------------------------- summary table
    rows = []
    raw_ok = all(r["identical"] for r in res["raw"]["after"])
    rows.append(("raw byte-identical (sha256, %d files) after %d runs" % (
        res["raw"]["n_files"], len(res["raw"]["after"])), raw_ok,
        "mtimes unchanged" if res["raw"]["mtimes_unchanged"] else "mtimes CHANGED"))
    rows.append(("full run", True, f"{res['runs']['full']['s']:.0f} s, "
                 f"{len(res['runs']['full']['ran'])} jobs"))
    if "noop" in res:
        n = res["noop"]
        rows.append(("second run does no work", n["ok"],
                     n["evidence"][0].strip() if n["ok"] else f"ran {n['ran']}"))
    if "touch" in res:
        t = res["touch"]
        rows.append((f"touch {t.get('param')} reruns only trajectory+later", t.get("ok", False),
                     ("would run " + ", ".join(t["would_run"])) if t.get("would_run") is not None
                     else t.get("error", "")))
        rows.append(("params file restored byte-identical", t.get("restored", False), ""))
    if "determinism" in res:
        d = res["determinism"]
        rows.append(("two uninterrupted runs: same artefacts", d["equivalent"], verdict(d)
                     + ("" if d["code_unchanged"] else "  [CODE CHANGED DURING THE CHECK]")))
    if "resume" in res:
        k, r = res["kill"], res["resume"]
        rows.append((f"killed mid-stage ({k['kill_rule']})", k["mid_stage"],
                     f"at {k['t_kill_s']} s; finished before: {len(k['finished_before_kill'])} jobs"))
        rows.append(("resume redid no finished stage", not k["resume_redid_finished"],
                     f"resume ran {len(k['resume_ran'])} jobs in {k['resume_s']:.0f} s"))
        rows.append(("killed+resumed = reference artefacts", r["equivalent"], verdict(r)
                     + ("" if r["code_unchanged"] else "  [CODE CHANGED DURING THE CHECK]")))
        rows.append(("no temp/partial leftovers after resume", not r["unexpected_files"],
                     ", ".join(r["unexpected_files"])))
        rows.append(("run after resume does no work", k.get("after_resume_nothing_to_do", False), ""))
    w = max(len(r[0]) for r in rows)
    print(f"\n== summary: pipeline checks for crossing '{c}' ({a.cores} cores, "
          f"{res['total_s']:.0f} s in all)")
    print(f"{'check'.ljust(w)}  result  detail")
    print(f"{'-' * w}  ------  ------")
    for name, ok, detail in rows:
        print(f"{name.ljust(w)}  {'PASS' if ok else 'FAIL'}    {detail}")
    res["summary"] = [{"check": n, "pass": bool(o), "detail": d} for n, o, d in rows]
    (outdir / "results.json").write_text(json.dumps(res, indent=1, default=str))
    print(f"\nresults: {(outdir / 'results.json').relative_to(ROOT)}; logs: "
          f"{outdir.relative_to(ROOT)}/NN-*.log")
    return 0 if all(o for _n, o, _d in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
