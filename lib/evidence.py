"""Evidence register of a crossing: every raw input and every output, by content hash, and a
check that nothing has changed since.

The register (``data/processed/<c>/evidence.json``, written by the DAG after every stage but
the report, or by ``python -m lib.evidence build <c>``) holds

* ``params``: the params file ``params/<c>.yaml`` (path, SHA-256, size);
* ``raw``: every file under ``data/raw/<c>`` (path relative to the data folder, SHA-256,
  size in bytes, and for a video its media facts from :func:`lib.video.probe`: frame size,
  frame count, nominal rate, duration, codec, time source);
* ``outputs``: every file a stage of :mod:`lib.stages` writes for the crossing that exists
  (path, SHA-256, size, the producing ``stage`` and ``clip``, ``params_sha256`` = SHA-256 of
  the canonical JSON of the params the stage reads (:meth:`lib.stages.Stage.reads`; its
  Snakemake rerun trigger), and ``code``: the git commit recorded in the artefact's own
  provenance where it has one (Parquet metadata, a JSON ``provenance`` key), else the commit
  at registration);
* ``code`` (commit and dirty flag at registration) and ``created_utc``.

The report is made after the register and states the register's SHA-256 on its first screen
(:func:`register_line`), so a reader knows which evidence it was computed from; the DAG's last
rule then writes the seal ``data/processed/<c>/evidence.seal.json`` (:func:`seal`): the
register's SHA-256 and the report's files (``report.html``, its notebook) by SHA-256 and size.

``make verify CROSSING=<c>`` (``python -m lib.evidence verify <c>``) reruns nothing: it hashes
the params file and every registered file again and exits 0 when each is byte-identical to
its entry, or 1 naming the first file that differs, is missing or has changed size; where a
seal exists it also checks that the register is the one sealed, that the report's files are
the sealed ones and that the report names the register's hash. A file is identified by its
SHA-256 (FIPS 180-4), so one changed byte anywhere is found.
"""
from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping

from . import params as _params
from . import paths, provenance, stages

__all__ = ["REGISTER_NAME", "SEAL_NAME", "REPORT_STAGE", "VIDEO_SUFFIXES", "EvidenceError",
           "register_file", "seal_file", "build", "write", "register_line", "seal", "verify",
           "main"]

#: File name of the register in ``data/processed/<c>/``.
REGISTER_NAME = "evidence.json"
#: File name of the seal (register hash + the report's files) in ``data/processed/<c>/``.
SEAL_NAME = "evidence.seal.json"
#: The stage made after the register (its outputs are sealed, not registered).
REPORT_STAGE = "90-report"
#: Raw files whose media facts are recorded.
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".ts", ".webm")


class EvidenceError(RuntimeError):
    """A register that cannot be built or read (names the file and what to do)."""


def register_file(c: str) -> Path:
    """``data/processed/<c>/evidence.json``."""
    return paths.processed_file(c, REGISTER_NAME)


def seal_file(c: str) -> Path:
    """``data/processed/<c>/evidence.seal.json``."""
    return paths.processed_file(c, SEAL_NAME)


def _rel(p: Path) -> str:
    """Path relative to the data folder (so a moved data folder still verifies)."""
    try:
        return Path(p).resolve().relative_to(paths.data_dir().resolve()).as_posix()
    except ValueError:
        return str(p)


def _entry(p: Path) -> dict[str, Any]:
    return {"path": _rel(p), "sha256": provenance.sha256(p), "size": p.stat().st_size}


def _media(p: Path) -> dict[str, Any] | None:
    from . import video

    try:
        info = video.probe(p)
    except Exception as exc:  # an undecodable file is evidence too: say so
        return {"error": f"{type(exc).__name__}: {exc}"}
    return {"width": info.width, "height": info.height, "n_frames": info.n_frames,
            "nominal_fps": info.nominal_fps, "duration_s": info.duration_s,
            "codec": info.codec, "time_source": info.time_source}


def _params_sha256(st: stages.Stage, P: Mapping) -> str:
    blob = json.dumps(st.reads(P), sort_keys=True, default=provenance._json_default)
    return hashlib.sha256(blob.encode()).hexdigest()


def _artefact_code(p: Path) -> dict[str, Any] | None:
    """The git record in an artefact's own provenance (Parquet metadata or a JSON file's
    ``provenance`` key), or None."""
    try:
        if p.suffix == ".parquet":
            rec = provenance.read_parquet_provenance(p)
        elif p.suffix == ".json":
            obj = json.loads(p.read_text())
            rec = obj.get("provenance") if isinstance(obj, dict) else None
        else:
            return None
    except Exception:
        return None
    return rec.get("git") if isinstance(rec, dict) else None


def _stage_outputs(c: str, P: Mapping) -> list[tuple[str, str | None, Path]]:
    """``(stage, clip, path)`` of every output file the crossing's stages declare, but the
    report's (made after the register; :func:`seal`)."""
    out = []
    for name, st in stages.STAGES.items():
        if name == REPORT_STAGE:
            continue
        for clip in (P["clips"] if st.per_clip else [None]):
            for v in stages.outputs(name, c, clip).values():
                for p in (v if isinstance(v, (list, tuple)) else [v]):
                    out.append((name, clip, Path(p)))
    return out


def build(c: str) -> dict[str, Any]:
    """The evidence register of crossing ``c`` as a dict (see the module docstring)."""
    pf = paths.params_file(c)
    if not pf.is_file():
        raise EvidenceError(f"{pf}: no params file for crossing {c!r}; create it with "
                            f"`python -m lib.crossing new {c} ...`")
    P = _params.load(pf)
    raw = paths.raw_dir(c)
    if not raw.is_dir():
        raise EvidenceError(f"{raw}: no raw folder for crossing {c!r}; run `make demo "
                            f"CROSSING={c}` (or put its raw files there) first")
    here = provenance.git_commit()
    raw_entries = []
    for p in sorted(q for q in raw.rglob("*") if q.is_file()):
        e = _entry(p)
        if p.suffix.lower() in VIDEO_SUFFIXES:
            e["media"] = _media(p)
        raw_entries.append(e)
    outs = []
    own = register_file(c).resolve()
    for name, clip, p in _stage_outputs(c, P):
        if not p.is_file() or p.resolve() == own:
            continue
        e = _entry(p)
        e.update({"stage": name, "clip": clip,
                  "params_sha256": _params_sha256(stages.stage(name), P),
                  "code": _artefact_code(p) or here})
        outs.append(e)
    if not outs:
        raise EvidenceError(f"{paths.processed_dir(c)}: crossing {c!r} has no stage outputs "
                            f"yet; run `make demo CROSSING={c}` first")
    return {"crossing": c,
            "created_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "code": here, "params": {**_entry(pf), "path": str(pf.relative_to(paths.ROOT))
                                     if pf.is_relative_to(paths.ROOT) else str(pf)},
            "raw": raw_entries, "outputs": outs}


def write(c: str) -> Path:
    """Build the register of ``c`` and write it atomically to :func:`register_file`."""
    return provenance.write_json(register_file(c), build(c))


def register_line(c: str, path: str | Path | None = None) -> str:
    """One line for the report's first screen naming the evidence register it was made
    from (``path``, default :func:`register_file`): its path, SHA-256 and number of files (a
    sentence saying it is absent otherwise)."""
    rf = Path(path) if path is not None else register_file(c)
    if not rf.is_file():
        return (f"No evidence register ({_rel(rf)} is absent): the files behind this report "
                "are not registered.")
    reg = json.loads(rf.read_text())
    n = len(reg.get("raw", [])) + len(reg.get("outputs", []))
    return (f"Evidence register `{_rel(rf)}`, SHA-256 `{provenance.sha256(rf)}`: the params file "
            f"and {n} files (every raw input and stage output) this report was computed from; "
            f"`make verify CROSSING={c}` checks them and this report.")


def seal(c: str) -> Path:
    """Write the seal of ``c`` (see the module docstring): the register's SHA-256 and the
    report stage's output files (SHA-256, size), after the report was made from them."""
    rf = register_file(c)
    if not rf.is_file():
        raise EvidenceError(f"{rf}: no evidence register for crossing {c!r}; run `python -m "
                            f"lib.evidence build {c}` before the report")
    files = [_entry(Path(p)) for v in stages.outputs(REPORT_STAGE, c).values()
             for p in (v if isinstance(v, (list, tuple)) else [v]) if Path(p).is_file()]
    return provenance.write_json(seal_file(c), {
        "crossing": c, "register": {"path": _rel(rf), "sha256": provenance.sha256(rf)},
        "report": files,
        "created_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")})


def _seal_problems(c: str) -> list[str]:
    """What the seal finds wrong (empty without a seal): another register, changed report
    files, a report that does not name the register."""
    sf = seal_file(c)
    if not sf.is_file():
        return []
    try:
        doc = json.loads(sf.read_text())
        reg, files = doc["register"], doc["report"]
    except (ValueError, KeyError, TypeError) as exc:
        return [f"{sf}: not an evidence seal ({exc}); rerun the report"]
    out = []
    rf = register_file(c)
    h = provenance.sha256(rf)
    if h != reg["sha256"]:
        out.append(f"{rf}: register differs from the one sealed with the report (sha256 "
                   f"{reg['sha256'][:12]} -> {h[:12]})")
    for e in files:
        p = _resolve(e["path"])
        if not p.is_file():
            out.append(f"{p}: report file missing (sealed sha256 {e['sha256'][:12]})")
        elif p.stat().st_size != e["size"]:
            out.append(f"{p}: report file changed size ({e['size']} -> {p.stat().st_size} bytes)")
        elif provenance.sha256(p) != e["sha256"]:
            out.append(f"{p}: report file differs from the seal")
        elif p.suffix == ".html" and reg["sha256"] not in p.read_text(errors="replace"):
            out.append(f"{p}: the report does not name the register's SHA-256 "
                       f"{reg['sha256'][:12]}")
    return out


def _resolve(entry_path: str) -> Path:
    p = Path(entry_path)
    return p if p.is_absolute() else paths.data_dir() / p


def verify(c: str) -> list[str]:
    """Compare the params file and every registered file of ``c`` with the register.

    Returns
    -------
    list of str
        One line per file that is missing, changed size or content, in register order
        (params, raw, outputs); empty when everything is exactly as registered.
    """
    rf = register_file(c)
    if not rf.is_file():
        raise EvidenceError(f"{rf}: no evidence register for crossing {c!r}; run `make demo "
                            f"CROSSING={c}` (its last rule writes it) or `python -m "
                            f"lib.evidence build {c}`")
    try:
        reg = json.loads(rf.read_text())
        entries = [("params", reg["params"], paths.resolve(reg["params"]["path"]))]
        entries += [("raw", e, _resolve(e["path"])) for e in reg["raw"]]
        entries += [("output", e, _resolve(e["path"])) for e in reg["outputs"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise EvidenceError(f"{rf}: not an evidence register ({exc}); rebuild it with "
                            f"`python -m lib.evidence build {c}`") from None
    problems = []
    for kind, e, p in entries:
        if not p.is_file():
            problems.append(f"{p}: {kind} file missing (registered sha256 {e['sha256'][:12]})")
        elif p.stat().st_size != e["size"]:
            problems.append(f"{p}: {kind} file changed size ({e['size']} -> "
                            f"{p.stat().st_size} bytes)")
        else:
            h = provenance.sha256(p)
            if h != e["sha256"]:
                problems.append(f"{p}: {kind} file differs from the register (sha256 "
                                f"{e['sha256'][:12]} -> {h[:12]})")
    return problems + _seal_problems(c)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lib.evidence",
                                 description="Build or verify a crossing's evidence register.")
    ap.add_argument("action", choices=["build", "seal", "verify"])
    ap.add_argument("crossing")
    a = ap.parse_args(argv)
    try:
        paths.check_name(a.crossing)
        if a.action == "build":
            print(write(a.crossing))
            return 0
        if a.action == "seal":
            print(seal(a.crossing))
            return 0
        problems = verify(a.crossing)
    except (EvidenceError, paths.InvalidName) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if problems:
        print(f"FAIL {a.crossing}: {problems[0]}", file=sys.stderr)
        if len(problems) > 1:
            print(f"  ({len(problems) - 1} more differing file(s); all: "
                  + "; ".join(problems[1:6]) + (" ..." if len(problems) > 6 else "") + ")",
                  file=sys.stderr)
        return 1
    rf = register_file(a.crossing)
    reg = json.loads(rf.read_text())
    sealed = seal_file(a.crossing).is_file()
    print(f"OK {a.crossing}: params file and {len(reg['raw']) + len(reg['outputs'])} "
          f"registered files match {rf}" + ("; the report is the sealed one and names the "
                                            "register" if sealed else "; no seal (no report yet)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
