"""Shared fixtures: device and dtype (kornia-style), the shared-data folder, tolerances."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def pytest_addoption(parser):
    parser.addoption("--device", action="store", default="cpu", help="cpu or cuda")
    parser.addoption("--dtype", action="store", default="float32", help="float32 or float64")


@pytest.fixture
def device(request) -> torch.device:
    name = request.config.getoption("--device")
    if name.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip("CUDA requested but not available")
    return torch.device(name)


@pytest.fixture
def dtype(request) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[request.config.getoption("--dtype")]


@pytest.fixture
def shared_data() -> Path:
    """The real-data folder beside the checkout; skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA


def tolerance(dtype: torch.dtype) -> float:
    return {torch.float32: 1e-4, torch.float64: 1e-9}[dtype]
