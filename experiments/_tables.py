"""The report's number formats, Markdown tables and source lines (pure standard library).
"""

from __future__ import annotations

import math

from . import _provenance as P


def fnum(x, spec=".3g", none="-") -> str:
    if x is None or isinstance(x, bool) or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return format(x, spec)


def fbytes(n) -> str:
    # shfit.app.cache.format_bytes's rule, kept here: report.py imports no shfit (no jax)
    if n is None:
        return "-"
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


def fx(x) -> str:
    return "-" if x is None else f"{fnum(x)}x"


def fspread(r: dict, key: str = "render_s", spec=".3f") -> str:
    """``median (min-max)`` of a timing record, or the median alone."""
    stem = key[:-2] if key.endswith("_s") else key
    v, lo, hi = r.get(key), r.get(f"{stem}_min_s"), r.get(f"{stem}_max_s")
    if v is None:
        return "-"
    if lo is None or hi is None or not r.get("repeats"):
        return fnum(v, spec)
    return f"{fnum(v, spec)} ({fnum(lo, spec)}–{fnum(hi, spec)})"


def reached(x) -> str:
    return "yes" if x is True else ("no" if x is False else "-")


def table(header: list[str], rows: list[list[str]], align: str | None = None) -> list[str]:
    align = align or "l" + "r" * (len(header) - 1)
    sep = ["---:" if a == "r" else "---" for a in align]
    return ["| " + " | ".join(header) + " |", "|" + "|".join(sep) + "|"] + \
        ["| " + " | ".join(r) + " |" for r in rows]


def source_line(name: str, d: dict) -> str:
    """Which result, measured at which commit, how, and on what (for under a table)."""
    p = P.provenance(d)
    if p["commit"] is None:
        prov = "no recorded commit (written before the results recorded their provenance)"
    else:
        prov = f"commit `{p['commit'][:9]}`" + (" with uncommitted changes" if p["dirty"]
                                                else "")
    cpu = f"{p['cpus'] or '?'}-core CPU" + (f" ({p['cpu']})" if p["cpu"] else "")
    load = ""
    if p["load"][0] is not None:
        load = f", load average {p['load'][0]:.1f}" + (
            f" at the start, {p['load'][1]:.1f} at the end" if p["load"][1] is not None
            else " at the start")
    cmd = f" by `{p['command']}`" if p["command"] else ""
    runs = d.get("runs") if isinstance(d, dict) else None
    if runs and len({r.get("git") for r in runs}) > 1:  # a merge of runs at several commits
        prov = "commits " + ", ".join(
            f"`{(r.get('git') or '?')[:9]}` ({', '.join(r.get('scenes', []))})"
            + (" with uncommitted changes" if r.get("dirty") else "") for r in runs)
    return (f"Source: `experiments/results/{name}.json`{cmd}, {prov}; measured on a {cpu}"
            f"{load}; times are CPU wall seconds.")


def missing(name: str) -> list[str]:
    return [f"(no results: `experiments/results/{name}.json` is absent.)"]
