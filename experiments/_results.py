"""Where results go and how they are written: `results_path` (``experiments/results/``,
``_quick`` for a smoke run, a device tag on an accelerator), atomic JSON, text and PNG
writes, and the number formats of the printed tables.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

from shfit.app.cache import format_bytes as fmt_bytes  # noqa: F401 - the one byte format, for the benches
from shfit.app.cache import to_json
from shfit.io.volumes import atomic_write

from ._machine import ROOT, device_tag

RESULTS = ROOT / "experiments" / "results"
#: The real Disney cloud (1/16 resolution), never committed; scripts skip it when absent.
WDAS = ROOT / ".." / "shared" / "data" / "wdas_cloud_sixteenth.vdb"
#: OpenVDB's sample smoke plume (Houdini, half floats, 111x222x112), never committed;
#: scripts skip it when absent (`smoke_overrides` loads it through the Disney config).
SMOKE = ROOT / ".." / "shared" / "data" / "smoke1.vdb"


def results_path(name: str, quick: bool, suffix: str = ".json") -> Path:
    """Where a script's results go: ``<name>_quick`` for a smoke run (git-ignored), with
    `device_tag` appended on an accelerator (issue 13: a GPU's results are separate
    files, named by device)."""
    return RESULTS / f"{name}{device_tag()}{'_quick' if quick else ''}{suffix}"


def write_json(path, obj) -> None:
    """Atomic JSON write (arrays as lists, non-finite floats as null)."""
    atomic_write(Path(path), to_json(obj) + "\n")


def write_text(path, text: str) -> None:
    atomic_write(Path(path), text)


def save_figure(fig, path, **savefig_kw) -> Path:
    """A matplotlib figure as PNG, written atomically; the figure is closed."""
    import matplotlib.pyplot as plt  # matplotlib is slow to import; plots only

    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kw)
    plt.close(fig)
    atomic_write(Path(path), buf.getvalue())
    return Path(path)


def log(*a):
    print(*a, flush=True)


def fnum(x, spec=".3g", none="-") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return format(x, spec)


def ratio(a, b):
    if a is None or b is None or b == 0:
        return None
    return float(a) / float(b)
