"""Load and validate ``params/<crossing>.yaml``.

A params file holds one crossing's settings: top-level ``crossing`` (name) and ``clips`` (video
clip stems under ``data/raw/<crossing>/videos``), an optional ``scene`` (simulator spec, for
synthetic crossings only) and one section per stage (``calibration``, ``detection``, ...).

Each section's JSON Schema lives in ``lib/schemas/<section>.json`` (owned by the stage's module);
:func:`available_sections` lists them. Validation reports every problem with its key path and the file,
e.g. ``params/demo.yaml: calibration.click_sigma_px: -1 is less than the minimum of 0``; unknown
keys are errors (``additionalProperties: false``), missing optional keys take the schema
``default``.
"""
from __future__ import annotations

import copy
import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml
from jsonschema import Draft202012Validator

from . import paths

SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"


class ParamsError(ValueError):
    """A params file is missing, unreadable, or fails validation; the message names the file
    and the key path of every problem."""


def available_sections() -> list[str]:
    """Stage sections that have a schema in ``lib/schemas``."""
    return sorted(p.stem for p in SCHEMA_DIR.glob("*.json") if p.stem != "params")


@lru_cache(maxsize=None)
def section_schema(name: str) -> dict:
    """JSON Schema of one section (``lib/schemas/<name>.json``)."""
    with open(SCHEMA_DIR / f"{name}.json", encoding="utf-8") as f:
        return json.load(f)


def schema() -> dict:
    """The full params schema: top-level keys plus every section schema."""
    props: dict[str, Any] = {
        "crossing": {"type": "string", "pattern": paths.NAME_PATTERN,
                     "description": "crossing / scene name; selects data/raw/<crossing>"},
        "clips": {"type": "array", "items": {"type": "string", "pattern": paths.CLIP_PATTERN},
                  "default": ["cam1"],
                  "description": "video clip stems under data/raw/<crossing>/videos"},
        "description": {"type": "string", "default": ""},
        # the simulator validates its own spec (lib.simulate); here only its type is checked
        "scene": {"type": ["object", "null"], "default": None},
    }
    for name in available_sections():
        sch = copy.deepcopy(section_schema(name))
        sch.setdefault("default", {})
        props[name] = sch
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "type": "object",
        "required": ["crossing"],
        "additionalProperties": False,
        "properties": props,
    }


def _key_path(error) -> str:
    parts = [str(p) for p in error.absolute_path]
    return ".".join(parts) if parts else "<top level>"


def fill_defaults(instance: Any, sch: Mapping) -> Any:
    """Return a copy of ``instance`` with missing object properties set to the schema
    ``default`` (recursively, also inside defaults)."""
    if not isinstance(instance, dict) or sch.get("type") not in ("object", ["object", "null"], None):
        return instance
    out = dict(instance)
    for key, sub in (sch.get("properties") or {}).items():
        if key not in out and "default" in sub:
            out[key] = copy.deepcopy(sub["default"])
        if key in out and isinstance(out[key], dict):
            out[key] = fill_defaults(out[key], sub)
    return out


def section_params(name: str, section: Mapping[str, Any] | None) -> dict:
    """One stage's section with the schema defaults filled in (for code that is handed a
    section directly, e.g. ``make_detector``), so that code and schema defaults cannot drift.

    Raises
    ------
    ParamsError
        ``section`` is a whole params mapping (has ``crossing`` or a ``name`` key) instead of
        its ``name`` section.
    """
    sec = dict(section or {})
    if "crossing" in sec or name in sec:
        raise ParamsError(f"expected the '{name}' section of the params, got the whole params "
                          f"mapping (pass params['{name}'])")
    return fill_defaults(sec, section_schema(name))


def defaults(name: str, *path: str) -> Any:
    """The schema defaults of section ``name``, or of the subsection at the key ``path`` in it
    (e.g. ``defaults("trajectory", "rts")``), with every nested default filled: the one place
    library code takes a params default from.

    Raises
    ------
    KeyError
        ``path`` names no key that has a default in the section's schema.
    """
    out = _section_defaults(name)
    for depth, key in enumerate(path):
        if not isinstance(out, dict) or key not in out:
            raise KeyError(f"lib/schemas/{name}.json: no default at "
                           f"{'.'.join((name,) + path[:depth + 1])}")
        out = out[key]
    return copy.deepcopy(out)


@lru_cache(maxsize=None)
def _section_defaults(name: str) -> dict:
    """The filled defaults of one section, computed once (:func:`defaults` hands out copies)."""
    return fill_defaults({}, section_schema(name))


def with_defaults(data: Mapping[str, Any] | None) -> dict:
    """A whole params mapping with the schema defaults of the top-level keys and of every
    section filled in, without validation (for library code handed params that may not come
    from :func:`load`, e.g. in tests)."""
    return fill_defaults(dict(data or {}), schema())


def validate(data: Any, source: str | os.PathLike = "<params>") -> dict:
    """Validate a params mapping and fill defaults.

    Parameters
    ----------
    data : dict
        Parsed params.
    source : str or path
        File name used in error messages.

    Returns
    -------
    dict
        Validated params with defaults filled in.

    Raises
    ------
    ParamsError
        Listing every problem as ``<source>: <key.path>: <message>``.
    """
    if not isinstance(data, dict):
        raise ParamsError(f"{source}: expected a mapping of keys at the top level, got "
                          f"{type(data).__name__}")
    sch = schema()
    errors = sorted(Draft202012Validator(sch).iter_errors(data), key=lambda e: list(e.absolute_path))
    if errors:
        lines = []
        for e in errors:
            msg = e.message
            if e.validator == "additionalProperties":
                msg = "unknown key(s): " + msg.split("(")[-1].rstrip(")") if "(" in msg else msg
            if e.validator == "required":
                msg = "missing required key: " + msg
            lines.append(f"{source}: {_key_path(e)}: {msg}")
        raise ParamsError("invalid params\n  " + "\n  ".join(lines))
    return fill_defaults(data, sch)


def load(path: str | os.PathLike) -> dict:
    """Read and validate a params YAML file (relative paths are taken from the project root).

    Raises
    ------
    ParamsError
        When the file is missing, is not YAML, or fails validation.
    """
    data = read_yaml(paths.resolve(path), ParamsError, "params file", name=path)
    check_name(data, path)
    return validate(data, source=path)


def check_name(data: Any, path: str | os.PathLike) -> None:
    """A crossing's name is the file name of its params: ``params/<crossing>.yaml``.

    A copied params file that still names the crossing it was copied from would run every stage
    on the other crossing's folders (and overwrite them), so a ``crossing:`` key that differs
    from the file's stem is an error naming both.

    Raises
    ------
    ParamsError
        When ``data['crossing']`` is given and differs from ``Path(path).stem``.
    """
    if not isinstance(data, dict) or "crossing" not in data:
        return
    stem = Path(path).stem
    if str(data["crossing"]) != stem:
        raise ParamsError(
            f"{path}: crossing: '{data['crossing']}' differs from the file name '{stem}' "
            f"(a crossing's name is the name of its params file): set 'crossing: {stem}' in "
            f"{path}, or rename the file to params/{data['crossing']}.yaml")


def read_yaml(path: str | os.PathLike, error: type[Exception] = ParamsError,
              what: str = "params file", name: str | os.PathLike | None = None) -> Any:
    """Parse a YAML file; an empty file gives ``{}``.

    Raises ``error`` naming the file (``name``, default ``path``) when it is missing or is not
    valid YAML.
    """
    name = path if name is None else name
    if not Path(path).is_file():
        raise error(f"{name}: {what} not found")
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as exc:
        raise error(f"{name}: not valid YAML: {exc}") from exc
    return {} if data is None else data


def apply_overrides(P: Mapping, sets: Sequence[str] | None) -> dict:
    """A copy of params ``P`` with ``section.key.sub=value`` overrides (each value parsed as
    YAML, e.g. ``detection.yolox.tiles=[2,2]``) applied; validate the result afterwards."""
    out = copy.deepcopy(dict(P))
    for item in sets or []:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ParamsError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        *path, last = key.split(".")
        d = out
        for k in path:
            d = d.setdefault(k, {})
        d[last] = yaml.safe_load(val)
    return out


def deep_merge(base: Mapping, override: Mapping) -> dict:
    """Recursive dict merge; ``override`` wins on conflicts."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def for_notebook(params_file: str | os.PathLike, **overrides: Any) -> dict:
    """Params for a stage notebook: the file's content, with the notebook's (papermill-
    injected or hand-edited) sections merged on top, validated again.

    ``None`` or empty-dict overrides are ignored, so the parameters cell can default every
    section to ``{}``.
    """
    data = read_yaml(paths.resolve(params_file), ParamsError, "params file", name=params_file)
    if not isinstance(data, dict):
        raise ParamsError(f"{params_file}: expected a mapping of keys at the top level")
    check_name(data, params_file)
    ov = {k: v for k, v in overrides.items() if v not in (None, {}, [])}
    return validate(deep_merge(data, ov), source=params_file)
