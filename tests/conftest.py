"""Shared test helpers: where the real benchmark data lives."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The real-data folder: $PHOTOSTEREO_DATA, default ../shared/data beside the repo.

    Skips the calling test, with the reason, when the folder is absent.
    """
    root = Path(os.environ.get("PHOTOSTEREO_DATA", REPO.parent / "shared" / "data"))
    if not root.is_dir():
        pytest.skip(f"real data not found at {root} (set PHOTOSTEREO_DATA)")
    return root


@pytest.fixture
def data():
    return data_root()
