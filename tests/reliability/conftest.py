"""Fixtures of the reliability suite: small synthetic data in every source format."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from .helpers import SIZES


@pytest.fixture(scope="session")
def synth_data(tmp_path_factory) -> Path:
    """The synthetic sample data in every source format, small (written once per test worker)."""
    from pipelines import synth

    out = tmp_path_factory.mktemp("synth") / "data"
    synth.write_all(out, **SIZES)
    return out


@pytest.fixture
def data(synth_data, tmp_path) -> Path:
    """A private copy of the small sample data, free to damage."""
    dst = tmp_path / "data"
    shutil.copytree(synth_data, dst, symlinks=True)
    return dst
