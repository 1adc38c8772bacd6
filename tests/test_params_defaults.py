"""The schema is the only default: every params default is held once, in
``lib/schemas/<section>.json``.

Each stage's section loader returns exactly the schema defaults for an empty or a partial
section (walked here independently of :func:`lib.params.fill_defaults`) and leaves a filled
section as it is; the smoothers have no parameter defaults of their own; and no module of
``lib`` holds a copy of a params default: neither a ``DEFAULTS``-style dict or list nor a
``.get(key, value)`` / ``.get(key) or value`` fallback on a params key.
"""
from __future__ import annotations

import ast
import copy
import importlib
import inspect
import json
import pkgutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from jsonschema import Draft202012Validator

import lib
from lib import calibration, detection, events, gnss, params, paths, smoothing, stats, tracking
from lib import timing, trajectory, validation

LIB = Path(lib.__file__).resolve().parent
SECTIONS = params.available_sections()

#: The function each stage reads its section through (the filled section it works with).
LOADERS = {
    "calibration": calibration.section,
    "detection": lambda sec: detection.Detector(sec).params,
    "events": events.section,
    # lib.gnss (read_gnss, align_drive, gnss_files) and lib.stats.summarise fill their section
    # with lib.params.section_params directly
    "gnss": lambda sec: params.section_params("gnss", sec),
    "report": lambda sec: params.validate({"crossing": "x", "report": sec})["report"],
    "stats": lambda sec: params.section_params("stats", sec),
    "sweep": lambda sec: validation.section(sec, "sweep"),
    "timing": timing.section,
    "tracking": lambda sec: tracking.Tracker(sec, 0.04).params,
    "trajectory": trajectory.section,
    "validation": validation.section,
    # lib.chunks (the Snakefile's chunk plan) and stages 20 / 30 fill it with section_params
    "video": lambda sec: params.section_params("video", sec),
}


def schema_defaults(sch: dict) -> dict:
    """``{key: default}`` of a schema object, walked without lib.params: an object property
    whose default is a mapping gives its own properties' defaults over that mapping."""
    out = {}
    for key, sub in (sch.get("properties") or {}).items():
        if "default" not in sub:
            continue
        d = copy.deepcopy(sub["default"])
        if isinstance(d, dict) and "properties" in sub:
            d = {**d, **schema_defaults(sub)}
        out[key] = d
    return out


def objects(sch: dict, path: str):
    """``(path, schema)`` of the section and of every object property with ``properties``."""
    yield path, sch
    for key, sub in (sch.get("properties") or {}).items():
        if "properties" in sub:
            yield from objects(sub, f"{path}.{key}")


def _norm(v):
    """Comparable form of a value: tuples as lists, numpy arrays unequal to everything."""
    if isinstance(v, np.ndarray):
        return object()
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, dict):
        return {k: _norm(x) for k, x in v.items()}
    return v


def _same(a, b) -> bool:
    """Equal values (``True`` is not ``1``)."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    try:
        return bool(_norm(a) == _norm(b))
    except Exception:  # noqa: BLE001 - incomparable values are not copies
        return False


# ---- the schemas ---------------------------------------------------------------------------

def test_every_section_has_a_loader():
    assert sorted(LOADERS) == SECTIONS


@pytest.mark.parametrize("name", SECTIONS)
def test_schema_defaults_are_valid_and_held_once(name):
    """The defaults validate against the schema; every key has one (except the keys of a
    block whose default is null: the block is given as a whole); a block with keys has the
    default ``{}`` or ``null``, so its keys' defaults are not repeated in the block's."""
    sch = params.section_schema(name)
    Draft202012Validator(sch).validate(params.defaults(name))
    for path, obj in objects(sch, name):
        for key, sub in obj["properties"].items():
            if obj.get("default", {}) is None:
                continue
            assert "default" in sub, f"{path}.{key} has no default"
            if "properties" in sub:
                assert sub["default"] in ({}, None), \
                    f"{path}.{key}: the block's default repeats its keys' defaults"


def test_defaults_are_copies():
    """A caller that changes the defaults it was handed does not change anyone else's."""
    got = params.defaults("trajectory")
    got["rts"]["jerk_ms3"] = -1.0
    got["vehicle_dims"]["car"].append(0.0)
    sch = params.section_schema("trajectory")
    assert params.defaults("trajectory", "rts") == schema_defaults(sch["properties"]["rts"])
    assert params.defaults("trajectory") == schema_defaults(sch)
    with pytest.raises(KeyError, match="trajectory.rts.nope"):
        params.defaults("trajectory", "rts", "nope")


# ---- the loaders -----------------------------------------------------------------------------

@pytest.mark.parametrize("name", SECTIONS)
def test_loader_of_an_empty_section_gives_the_schema_defaults(name):
    sch = params.section_schema(name)
    got = LOADERS[name]({})
    assert got == schema_defaults(sch)
    assert got == params.defaults(name) == params.fill_defaults({}, sch)


@pytest.mark.parametrize("name", SECTIONS)
def test_loader_fills_the_other_keys_of_a_partial_block(name):
    """A block (the section or a nested object) that names only its first key gets every
    other key's default: the nested blocks are filled key by key, not replaced."""
    sch = params.section_schema(name)
    full = schema_defaults(sch)
    n = 0
    for path, obj in objects(sch, name):
        keys = [k for k, sub in obj["properties"].items() if "default" in sub]
        if len(keys) < 2 or obj.get("default", {}) is None:
            continue
        inner = path.split(".")[1:]
        block = full
        for k in inner:
            block = block[k]
        partial = {keys[0]: copy.deepcopy(block[keys[0]])}
        for k in reversed(inner):
            partial = {k: partial}
        assert LOADERS[name](partial) == full, path
        n += 1
    assert n >= 1


@pytest.mark.parametrize("path", sorted(p.name for p in (paths.ROOT / "params").glob("*.yaml")))
def test_loaders_keep_the_shipped_params_as_loaded(path):
    """For every shipped params file the code works with the section params.load filled."""
    P = params.load(f"params/{path}")
    for name in SECTIONS:
        assert LOADERS[name](copy.deepcopy(P[name])) == P[name], (path, name)


# ---- the smoothers ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", smoothing.METHODS)
def test_smoothers_have_no_defaults_of_their_own(method):
    """Every parameter of trajectory.<method> is a keyword-only smoother argument without a
    default; check_params fills exactly the schema's."""
    sig = inspect.signature(smoothing.SMOOTHERS[method]).parameters
    dflt = schema_defaults(params.section_schema("trajectory"))[method]
    for key in dflt:
        assert sig[key].kind is inspect.Parameter.KEYWORD_ONLY, (method, key)
        assert sig[key].default is inspect.Parameter.empty, (method, key)
    assert smoothing.check_params(method, {}) == dflt
    first = next(iter(dflt))
    assert smoothing.check_params(method, {first: dflt[first]}) == dflt


def test_gnss_smoothing_takes_the_gnss_schema_defaults():
    sm = params.section_schema("gnss")["properties"]["smoothing"]
    dflt = schema_defaults(sm)
    for method in sm["properties"]["method"]["enum"]:
        assert gnss.smoothing_from_params({"method": method}) == {"method": method,
                                                                   **dflt[method]}
    assert gnss.smoothing_from_params(None) == {"method": dflt["method"], **dflt[dflt["method"]]}
    # a flat dict (method + some parameters) gets the rest from the same block
    assert gnss.smoothing_from_params({"method": "rts", "jerk_ms3": 1.0}) == \
        {"method": "rts", **dflt["rts"], "jerk_ms3": 1.0}
    t = np.arange(0, 10, 0.1)
    assert gnss.GnssTrack(t, 3 * t, 0 * t).smoothing == gnss.smoothing_from_params(None)


# ---- stage entry points -----------------------------------------------------------------------

def test_events_noise_model_takes_the_trajectory_defaults(data_root):
    cal = paths.calibration_file("x")
    cal.parent.mkdir(parents=True, exist_ok=True)
    H = np.eye(3).tolist()
    cal.write_text(json.dumps({"H_image_to_world": H}))
    tp = schema_defaults(params.section_schema("trajectory"))
    assert events.noise_model(cal, {"crossing": "x"}) == {
        "H": H, "pixel_sigma_px": tp["pixel_sigma_px"], "split_sigma_px": tp["split_sigma_px"],
        "meas_sigma_m": tp["rts"]["meas_sigma_m"], "H_samples": None}
    nm = events.noise_model(cal, {"crossing": "x", "trajectory": {"pixel_sigma_px": 1.0,
                                                                  "rts": {"jerk_ms3": 0.3}}})
    assert nm["pixel_sigma_px"] == 1.0 and nm["meas_sigma_m"] == tp["rts"]["meas_sigma_m"]
    # the calibration's Monte-Carlo homographies: the schema's number of draws, or none
    draws = schema_defaults(params.section_schema("events"))["phase"]["calibration_draws"]
    S = np.tile(np.eye(3).ravel(), (draws + 7, 1)).tolist()
    cal.write_text(json.dumps({"H_image_to_world": H, "uncertainty": {"H_samples": S}}))
    assert events.noise_model(cal, {"crossing": "x"})["H_samples"].shape == (draws, 3, 3)
    off = events.noise_model(cal, {"crossing": "x", "events": {"phase": {"calibration_draws": 0}}})
    assert off["H_samples"] is None


def test_stats_summary_and_thresholds_use_the_schema_defaults():
    rng = np.random.default_rng(4)
    ev = pd.DataFrame({"mean_decel_ms2": rng.normal(2.9, 0.2, 12),
                       "mfdd_decel_ms2": rng.normal(3.1, 0.2, 12)})
    dflt = schema_defaults(params.section_schema("stats"))
    fast = {"n_bootstrap": 200}
    got = stats.summarise(ev, fast)
    assert json.dumps(got, sort_keys=True, default=str) == \
        json.dumps(stats.summarise(ev, {**dflt, **fast}), sort_keys=True, default=str)
    assert list(got["quantities"]) == dflt["quantities"]
    x = ev["mean_decel_ms2"].to_numpy()
    assert stats.thresholds_table(x) == stats.thresholds_table(x, dflt["thresholds"])


# ---- no copies in lib ------------------------------------------------------------------------

def _lib_modules():
    for m in pkgutil.walk_packages(lib.__path__, "lib."):
        if not m.name.endswith("__main__"):
            yield importlib.import_module(m.name)


def _containers(value, where, depth=0):
    """Every dict and list inside a module-level value (nested up to 4 levels)."""
    if depth > 4:
        return
    if isinstance(value, dict):
        yield where, value
        for k, v in value.items():
            yield from _containers(v, f"{where}[{k!r}]", depth + 1)
    elif isinstance(value, (list, tuple)):
        yield where, value
        for i, v in enumerate(value):
            yield from _containers(v, f"{where}[{i}]", depth + 1)


def test_no_module_holds_a_copy_of_a_params_default():
    """No module-level dict of lib has two or more keys of one schema block with their
    default values (a DEFAULTS dict, whole or in part), and no module-level list equals a
    list default that is not a choice of enum values and holds objects, strings or at least
    four numbers (a short list of numbers, e.g. the simulator's car of the same nominal size
    as trajectory.vehicle_dims.car, is a coincidence, not a copy)."""
    blocks = [(path, schema_defaults(obj)) for n in SECTIONS
              for path, obj in objects(params.section_schema(n), n)]
    blocks = [(p, d) for p, d in blocks if len(d) >= 2]
    lists = []
    for n in SECTIONS:
        for path, obj in objects(params.section_schema(n), n):
            for key, sub in obj["properties"].items():
                d = sub.get("default")
                if isinstance(d, list) and len(d) >= 2 and "enum" not in (sub.get("items") or {}) \
                        and (len(d) >= 4 or any(isinstance(x, (dict, str)) for x in d)):
                    lists.append((f"{path}.{key}", d))
    hits = []
    for mod in _lib_modules():
        for name, value in vars(mod).items():
            if name.startswith("__") or not isinstance(value, (dict, list, tuple)):
                continue
            for where, c in _containers(value, f"{mod.__name__}.{name}"):
                if isinstance(c, dict):
                    for path, d in blocks:
                        same = [k for k in c if isinstance(k, str) and k in d and _same(c[k], d[k])]
                        if len(same) >= 2:
                            hits.append(f"{where}: keys {same} copy the defaults of {path}")
                else:
                    hits += [f"{where}: copies the default of {path}" for path, d in lists
                             if _same(list(c), d)]
    assert not hits, "\n".join(hits)


def _param_keys() -> dict[str, list]:
    """``{key: [its defaults]}`` of every params key: top-level keys and section keys."""
    keys: dict[str, list] = {}
    for key, sub in params.schema()["properties"].items():
        if key not in SECTIONS:
            keys.setdefault(key, []).append(sub.get("default"))
    for n in SECTIONS:
        for _, obj in objects(params.section_schema(n), n):
            for key, sub in obj["properties"].items():
                keys.setdefault(key, []).append(sub.get("default"))
    return keys


def _fallbacks(tree):
    """``(node, key, fallback)`` of ``x.get("key", fallback)`` and ``x.get("key") or fallback``."""
    def get_key(call, nargs):
        if isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute) \
                and call.func.attr == "get" and len(call.args) == nargs \
                and isinstance(call.args[0], ast.Constant) and isinstance(call.args[0].value, str):
            return call.args[0].value
        return None

    for node in ast.walk(tree):
        key = get_key(node, 2)
        if key is not None:
            yield node, key, node.args[1]
        elif isinstance(node, ast.BoolOp) and isinstance(node.op, ast.Or):
            key = get_key(node.values[0], 1)
            if key is not None:
                yield node, key, node.values[1]


def test_no_get_fallback_on_a_params_key():
    """No ``.get(key, value)`` or ``.get(key) or value`` in lib where ``key`` is a params key
    and ``value`` a literal (a second copy of its default, or a different one): for a key
    with an underscore any literal counts, for a short one (``h``, ``t``, ``n``: common dict
    keys) a literal equal to one of its schema defaults."""
    keys = _param_keys()
    hits = []
    for f in sorted(LIB.rglob("*.py")):
        for node, key, fallback in _fallbacks(ast.parse(f.read_text(encoding="utf-8"))):
            if key not in keys:
                continue
            try:
                value = ast.literal_eval(fallback)
            except ValueError:
                continue                       # not a literal (a computed value, nan, ...)
            if "_" in key or any(_same(value, d) for d in keys[key]):
                hits.append(f"{f.relative_to(LIB.parent)}:{node.lineno}: {ast.unparse(node)}")
    assert not hits, "\n".join(hits)
