"""The committed results the report reads, and where each came from: `result` (its
JSON), `provenance` (commit, dirty flag, command, machine and load, in both recorded
forms) and `flags` (printed by ``python -m experiments.report``, never failing it:
absent, no provenance, dirty, commit unknown, stale per `experiments._stale`).

Pure standard library (no jax).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from . import _stale

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
DEFAULT_METRICS = ROOT / "docs" / "default_metrics.json"
#: Where the command-line interface lives now, and where it lived before the
#: subpackages (results written then name it).
CLI_SCRIPTS = ("shfit/app/cli.py", "shfit/cli.py")
#: Changed definitions named in a ``stale`` flag before "and N more".
NAMED = 6


def load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def result(name: str) -> tuple[Path, dict | None]:
    p = DEFAULT_METRICS if name == "default_metrics" else RESULTS / f"{name}.json"
    return p, load(p)


def provenance(d: dict) -> dict:
    """``commit``, ``dirty``, ``command``, ``cpu``, ``cpus``, ``load`` of a result, from
    its ``machine`` object (both the current form, ``git`` a commit string, and the
    first one, ``git: {head, dirty}``); ``commit`` None when it has none."""
    m = d.get("machine") if isinstance(d, dict) else None
    if not isinstance(m, dict):
        return dict(commit=None, dirty=None, command=None, cpu=None, cpus=None,
                    load=(None, None), backend=None)
    git, dirty = m.get("git"), m.get("dirty")
    if isinstance(git, dict):
        git, dirty = git.get("head"), git.get("dirty", dirty)
    end = m.get("loadavg_end", d.get("loadavg_end"))
    return dict(commit=git or None, dirty=dirty, command=m.get("command"),
                cpu=m.get("cpu"), cpus=m.get("cpus"), backend=m.get("backend"),
                load=(_first(m.get("loadavg_start")), _first(end)))


def _first(x):
    return x[0] if isinstance(x, list | tuple) and x else None


def scripts_of(name: str, d: dict) -> tuple[str, ...]:
    """The script (paths from the root, the first a tree holds) whose imports say what
    result ``name`` measures, from its ``machine.command``: ``python -m
    experiments.bench_x ...`` and, as recorded before the benchmarks were a package,
    ``bench_x.py ...`` are ``experiments/bench_x.py``; ``shfit ...`` is the command-line
    interface (`CLI_SCRIPTS`); else ``experiments/<name>.py``."""
    words = (provenance(d).get("command") or "").split()
    if words[:2] == ["python", "-m"] and len(words) > 2:
        words = words[2:]
    first = words[0] if words else ""
    if first in ("shfit", "shfit.app.cli", "shfit.cli") or name == "default_metrics":
        return CLI_SCRIPTS
    if first.endswith(".py"):
        return (f"experiments/{Path(first).name}",)
    if first.startswith("experiments."):
        return (first.replace(".", "/") + ".py",)
    return (f"experiments/{name}.py",)


def script_of(name: str, d: dict) -> Path:
    """The first of `scripts_of` in the working tree (else the first), as a path."""
    cands = scripts_of(name, d)
    return ROOT / next((s for s in cands if (ROOT / s).is_file()), cands[0])


def _known(commit: str) -> bool | None:
    try:
        r = subprocess.run(("git", "cat-file", "-e", f"{commit}^{{commit}}"), cwd=ROOT,
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.returncode == 0


def flags(name: str, path: Path, d: dict | None) -> list[str]:
    """The provenance flags of one result (printed, never failing the check)."""
    rel = path.relative_to(ROOT)
    if d is None:
        return [f"{rel}: absent (its tables say so)"]
    p = provenance(d)
    out = []
    if p["commit"] is None:
        out.append(f"{rel}: no provenance (no machine.git commit recorded)")
        return out
    if p["dirty"]:
        out.append(f"{rel}: dirty (the measured code differed from {p['commit'][:9]})")
    known = _known(p["commit"])
    if known is None:
        return out + [f"{rel}: staleness unknown (no git here)"]
    if not known:
        out.append(f"{rel}: commit unknown ({p['commit'][:9]} not in this history)")
        return out
    got = _stale.changed_definitions(ROOT, p["commit"], scripts_of(name, d))
    if got is None:
        out.append(f"{rel}: staleness unknown (git could not read {p['commit'][:9]})")
        return out
    changed, reached = got
    if changed:
        more = f" and {len(changed) - NAMED} more" if len(changed) > NAMED else ""
        out.append(f"{rel}: stale (measured at {p['commit'][:9]}; since then "
                   f"{len(changed)} of the definitions it reaches changed in code "
                   f"({reached} reached now): {', '.join(changed[:NAMED])}{more})")
    return out
