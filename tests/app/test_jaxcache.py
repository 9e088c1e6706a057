"""The command line's persistent compilation cache (shfit.app.jaxcache): where it goes,
that ``SHFIT_JAX_CACHE=""`` turns it off, and that a second process loads what the first
compiled (a cache hit reported by JAX's own monitoring events, not a timing)."""

from __future__ import annotations

import os
import subprocess
import sys

from shfit.app.jaxcache import ENV, cache_dir


def test_cache_dir_rules(tmp_path):
    assert cache_dir({ENV: ""}) is None
    assert cache_dir({ENV: str(tmp_path)}) == tmp_path
    assert cache_dir({ENV: str(tmp_path), "JAX_COMPILATION_CACHE_DIR": "/x"}) == tmp_path
    assert cache_dir({"JAX_COMPILATION_CACHE_DIR": str(tmp_path)}) == tmp_path
    assert cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "shfit" / "jax"


_CHILD = """
import jax, jax.numpy as jnp
from shfit.app.jaxcache import enable_compilation_cache
print("DIR", enable_compilation_cache())
hits = []
jax.monitoring.register_event_listener(
    lambda e, **k: hits.append(e) if e.endswith("/cache_hits") else None)
jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cos(x))(jnp.ones(7)).block_until_ready()
print("HITS", len(hits))
"""


def _child(env_value):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env[ENV] = env_value
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                         text=True, check=True).stdout
    lines = dict(line.split(" ", 1) for line in out.splitlines() if " " in line)
    return lines["DIR"], int(lines["HITS"])


def test_second_process_loads_from_the_cache(tmp_path):
    folder = tmp_path / "cache"
    assert _child(str(folder)) == (str(folder), 0)  # cold: compiled and stored
    assert any(folder.iterdir())
    assert _child(str(folder))[1] > 0  # warm: loaded


def test_empty_value_turns_it_off(tmp_path):
    assert _child("") == ("None", 0)
