"""Shared fixtures: the CC0 default data (downloaded into the user cache once) and ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

import pipeline.usd  # noqa: F401  registers the schema plugin before any test touches pxr.Usd

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def anny():
    from pipeline.assets.anny import default_data

    return default_data()


@pytest.fixture(scope="session")
def makehuman(anny):
    from pipeline.assets.makehuman import MakeHumanAssets

    return MakeHumanAssets(anny)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA
