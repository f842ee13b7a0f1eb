"""Shared fixtures. Tests that read the real reference samples skip when ../shared is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REFERENCE_DATA = Path(
    os.environ.get(
        "BUOL_REFERENCE_DATA", Path(__file__).resolve().parents[2] / "shared" / "reference-data"
    )
)

# Two cores are shared by data loading and math in CI; one intra-op thread keeps tests predictable.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def reference_data() -> Path:
    """Folder with the real 3D-Front / Matterport3D samples; skips the test when absent."""
    if not (REFERENCE_DATA / "front3d-sample").is_dir():
        pytest.skip(f"reference samples not found at {REFERENCE_DATA} (set BUOL_REFERENCE_DATA)")
    return REFERENCE_DATA
