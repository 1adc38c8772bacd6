"""Shared fixtures: a temporary data root so tests never touch the repository's data/."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from lib import paths

#: Real third-party data (../shared/data beside the clone); tests that need it skip when absent.
SHARED_DATA = paths.ROOT.parent / "shared" / "data"


@pytest.fixture
def data_root(tmp_path, monkeypatch) -> Path:
    """Point ``lib.paths.data_dir()`` at a temporary folder for the test."""
    root = tmp_path / "data"
    for sub in ("raw", "interim", "processed"):
        (root / sub).mkdir(parents=True)
    monkeypatch.setenv("WORKBENCH_DATA", str(root))
    return root


def require_shared(*parts: str) -> Path:
    """Path inside ../shared/data, or skip the test with a reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real third-party data not present at {p} (see shared/data/README.md)")
    return p
