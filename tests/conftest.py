"""Shared fixtures.

- ``x64``: run a test with ``jax_enable_x64`` on (float64 on request), restored after.
- ``shared_data``: the ``../shared/data`` folder beside the checkout, or a clean skip.
- jaxtyping + beartype check the annotated public signatures when both are installed
  (see pyproject's ``[tool.pytest.ini_options]``).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = (ROOT / ".." / "shared" / "data").resolve()


@pytest.fixture
def x64():
    """Enable float64 for the duration of one test."""
    prev = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", prev)


def shared_file(name: str) -> Path:
    """Path of a file in ``../shared/data``, skipping the test when it is absent."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"{path} is absent (real volumes live in ../shared/data)")
    return path


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} is absent")
    return SHARED_DATA


os.environ.setdefault("SHFIT_TEST", "1")
