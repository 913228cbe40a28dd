"""Fixtures of the stage tests: ``si``, the synthetic-input helpers (stage_inputs.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def load_stage_inputs():
    """The helper module, loaded by path (tests run with --import-mode=importlib)."""
    name = "dm4d_test_stage_inputs"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, Path(__file__).with_name("stage_inputs.py")
        )
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture(scope="session")
def si():
    return load_stage_inputs()
