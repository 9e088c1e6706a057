"""JAX's persistent compilation cache, on by default for the command line.

Most of a run's first minute is XLA compilation, paid again by every process. The
`shfit` command therefore points JAX's persistent cache at a per-user folder before it
compiles anything, so a second run (or a test run, or an ablation's next process) loads
the executables instead of compiling them. Entries are keyed by the program, the
jax/jaxlib version, the backend and its flags, so a changed program never reuses a
stale entry.

Where: ``$SHFIT_JAX_CACHE`` when set (``""`` turns the cache off), else JAX's own
``$JAX_COMPILATION_CACHE_DIR`` when set, else ``$XDG_CACHE_HOME/shfit/jax`` (by default
``~/.cache/shfit/jax``). A folder that cannot be created leaves the cache off with a
warning; nothing else changes.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path

__all__ = ["ENV", "cache_dir", "enable_compilation_cache"]

#: The environment variable that moves (a path) or disables (``""``) the cache.
ENV = "SHFIT_JAX_CACHE"


def cache_dir(env: Mapping[str, str] | None = None) -> Path | None:
    """The cache folder the environment asks for (module docstring), or None when off."""
    env = os.environ if env is None else env
    if ENV in env:
        return Path(env[ENV]).expanduser() if env[ENV] else None
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(env["JAX_COMPILATION_CACHE_DIR"]).expanduser()
    base = env.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "shfit" / "jax"


def enable_compilation_cache(env: Mapping[str, str] | None = None) -> Path | None:
    """Point JAX's persistent compilation cache at `cache_dir` and cache every
    compilation (no minimum compile time or entry size: a run's many sub-second
    compilations add up). Returns the folder, or None when the cache stays off. Call it
    before the first compilation; later calls change nothing already compiled."""
    path = cache_dir(env)
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        warnings.warn(f"{ENV}: cannot create the compilation cache {path} ({e}); "
                      "compiling without it", stacklevel=2)
        return None
    import jax  # here, so that reading the setting costs no jax import

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path
