"""Shared fixtures.

- ``x64``: run a test with ``jax_enable_x64`` on (float64 on request), restored after.
- ``shared_data``: the ``../shared/data`` folder beside the checkout, or a clean skip.

The whole session compiles through JAX's persistent cache, by the same rule as the
`shfit` command (`shfit.app.jaxcache`: ``$SHFIT_JAX_CACHE``, ``""`` for none, else
``$JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/shfit/jax``), turned on here before any
test compiles, so the in-process CLI tests do not switch it on half-way.

Shared helpers (real-data paths, small volumes, the least-squares zoo) live in
``tests/helpers.py``; tests ``import helpers as H`` rather than importing from here.

Run-time shape/type checking of annotated signatures is opt-in, not on by default:
``python -m pytest --jaxtyping-packages=shfit,beartype.beartype tests/...`` installs
jaxtyping's import hook with beartype over every ``shfit`` module. It is not in
pyproject's ``addopts`` because it costs CPU (measured 2-core CPU, load 6-9: user time
of tests/fields/test_poly.py 57 s -> 69 s, of the four io test files 6.2 s -> 10.7 s) and has
not been run over the whole suite.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest
from helpers import SHARED_DATA

from shfit.app.jaxcache import enable_compilation_cache

enable_compilation_cache()


@pytest.fixture
def x64():
    """Enable float64 for the duration of one test."""
    prev = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", prev)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} is absent")
    return SHARED_DATA


os.environ.setdefault("SHFIT_TEST", "1")
