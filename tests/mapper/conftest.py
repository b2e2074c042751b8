"""Shared fixtures for the mapper tests."""
from __future__ import annotations

from pathlib import Path

import pytest

from matmap.mapper.geometry import Intrinsics

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def redwood_dir() -> Path:
    p = REPO.parent / "shared" / "data" / "rgbd" / "redwood_livingroom"
    if not p.is_dir():
        pytest.skip("../shared/data/rgbd/redwood_livingroom is absent (real Redwood frames needed)")
    return p


@pytest.fixture(scope="session")
def scene():
    from matmap.devkit.synthetic import make_scene
    return make_scene(0)


@pytest.fixture
def small_k() -> Intrinsics:
    return Intrinsics(160, 120, 131.25, 131.25, 79.5, 59.5)
