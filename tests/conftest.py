"""Shared fixtures. Built assets are cached in ~/.cache/synthgen (keyed by builder source)."""

from __future__ import annotations

import numpy as np
import pytest

from synthgen.assets.registry import load_registry


@pytest.fixture(scope="session")
def registry():
    """The built-in registry, shared so each mesh is built or loaded once per test run."""
    return load_registry()


@pytest.fixture
def K_vga():
    """A 640x480 pinhole camera."""
    return np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
