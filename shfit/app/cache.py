"""The results store's encoding and the cache of work shared between runs.

- `to_json(obj)`: the JSON text of a result (``metrics.json``, ``results.jsonl`` lines,
  cache metadata): numpy and JAX arrays and scalars become lists and numbers, tuples
  lists, and non-finite floats ``null`` (JSON has no inf/NaN).
- `cache_key(cfg, sections)`: a short hash of the config keys a piece of work depends
  on (whole sections, or some of their keys), plus a scene file's path, size and
  modification time.
- `Cache(root)`: ``<name>-<key>.json`` (metadata) and ``<name>-<key>.npz`` (arrays)
  files under ``root``, each written atomically; a missing or unreadable pair is a miss.
  ``Cache(None)`` caches nothing.

An ablation (`shfit.app.ablation.run_ablation`) gives every run the same cache folder, so
the work that does not depend on the swept keys (reference, exact SH, dense grid,
probes) is done once.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
from pathlib import Path

import jax
import numpy as np

from shfit.app.config import Config, config_to_dict
from shfit.io.volumes import atomic_write

__all__ = ["Cache", "cache_key", "to_json", "format_bytes"]


def _json_default(o):
    if isinstance(o, np.generic | jax.Array):
        return np.asarray(o).item() if np.ndim(o) == 0 else np.asarray(o).tolist()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite_or_none(x):
    """Replace non-finite floats by None (JSON has no inf/NaN)."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def to_json(obj, *, indent: int | None = 2, sort_keys: bool = False) -> str:
    """JSON text of ``obj`` (arrays as lists, non-finite floats as ``null``)."""
    plain = _finite_or_none(json.loads(json.dumps(obj, default=_json_default)))
    return json.dumps(plain, indent=indent, sort_keys=sort_keys)


def cache_key(cfg: Config, sections: dict[str, tuple[str, ...] | None]) -> str:
    """Hash of the ``sections`` of ``cfg`` (``None``: the whole section, else those keys)."""
    d = config_to_dict(cfg)
    sel = {}
    for sec, keys in sections.items():
        sel[sec] = d[sec] if keys is None else {k: d[sec][k] for k in keys}
    if cfg.scene.kind == "file":
        p = cfg.resolve_path(cfg.scene.path)
        with contextlib.suppress(OSError):
            st = p.stat()
            sel["_file"] = [str(p.resolve()), st.st_size, st.st_mtime_ns]
    blob = json.dumps(sel, sort_keys=True, default=_json_default)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class Cache:
    """Metadata and arrays of finished work, by name and `cache_key`."""

    def __init__(self, root: Path | str | None):
        self.root = Path(root) if root else None

    def get(self, name: str, key: str) -> tuple[dict, dict[str, np.ndarray]] | None:
        """``(info, arrays)`` stored under ``name`` and ``key``, or None."""
        if self.root is None:
            return None
        meta = self.root / f"{name}-{key}.json"
        arr = self.root / f"{name}-{key}.npz"
        if not (meta.is_file() and arr.is_file()):
            return None
        try:
            with np.load(arr) as z:
                arrays = {k: z[k] for k in z.files}
            return json.loads(meta.read_text()), arrays
        except (OSError, ValueError):
            return None

    def put(self, name: str, key: str, info: dict, arrays: dict) -> None:
        """Store ``info`` and ``arrays`` (arrays first: a pair is complete once its
        metadata exists)."""
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        atomic_write(self.root / f"{name}-{key}.npz", buf.getvalue())
        atomic_write(self.root / f"{name}-{key}.json", to_json(info))


def format_bytes(n) -> str:
    """A byte count for tables and figures: ``"512 B"``, ``"1.4 kB"``, ``"2.2 MB"``
    (powers of 1000); ``None`` gives ``"-"``."""
    if n is None:
        return "-"
    n = float(n)
    for unit in ("B", "kB", "MB"):
        if abs(n) < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"
