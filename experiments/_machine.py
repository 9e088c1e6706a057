"""Machine facts every result records: platform, CPU, memory, software versions, backend
and dtype, the git commit (``git``) and whether the measured code differed from it
(``dirty``, ``modified``), the command line (``python -m experiments.bench_x ...``),
and the load average at the start and the end. Every results JSON carries them as its
top-level ``machine`` object (`experiments.report` flags results that are dirty, or
older than the code they measure).
"""

from __future__ import annotations

import contextlib
import datetime
import importlib.metadata
import os
import platform
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]



def _git(*args) -> str:
    return subprocess.run(("git", *args), cwd=ROOT, capture_output=True, text=True,
                          timeout=10).stdout.strip()


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


#: The code a benchmark measures: ``dirty`` is true when any of it differs from the
#: commit ``git`` (tracked changes or untracked files; the results folder excluded).
MEASURED_PATHS = ("shfit", "experiments", "configs", "pyproject.toml",
                  ":(exclude)experiments/results")


def command_line() -> str:
    """The command that runs this process: ``python -m experiments.bench_x --quick`` for a
    script run as a module (how every benchmark runs), else the script's file name and
    its arguments (``bench_x.py --quick``: the form results written before the
    benchmarks were a package record; `experiments.report` reads both)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    name = getattr(spec, "name", None)
    if name:
        head = ["python", "-m", name[:-len(".__main__")] if name.endswith(".__main__")
                else name]
    else:
        head = [Path(sys.argv[0]).name]
    return " ".join([*head, *sys.argv[1:]])


def machine_facts() -> dict:
    """Machine, software, source and load facts, taken at the start of a run: ``git`` is
    the commit (HEAD), ``dirty`` whether `MEASURED_PATHS` differ from it (``modified``:
    their ``git status --porcelain`` lines), ``command`` the command line."""
    cpu = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    head, modified = None, None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        head = _git("rev-parse", "HEAD") or None
        modified = _git("status", "--porcelain", "--", *MEASURED_PATHS).splitlines()
    return dict(platform=platform.platform(), cpu=cpu, cpus=os.cpu_count(), mem_gib=mem,
                git=head, dirty=None if modified is None else bool(modified),
                modified=modified,
                command=command_line(),
                python=platform.python_version(), jax=jax.__version__,
                numpy=np.__version__, mitsuba=_version("mitsuba"),
                backend=jax.default_backend(), dtype=str(jnp.zeros(()).dtype),
                loadavg_start=list(os.getloadavg()),
                started=datetime.datetime.now().isoformat(timespec="seconds"))


def finish_facts(facts: dict) -> dict:
    """``facts`` with the load average and time at the end (call before each write; the
    last call's figures stand)."""
    facts["loadavg_end"] = list(os.getloadavg())
    facts["finished"] = datetime.datetime.now().isoformat(timespec="seconds")
    return facts


def device_tag() -> str:
    """``""`` on the CPU; on an accelerator ``_<device kind>`` (``_nvidia_h100_80gb_hbm3``:
    letters, digits and ``_``), so a GPU's results never overwrite the CPU's."""
    if jax.default_backend() == "cpu":
        return ""
    kind = getattr(jax.devices()[0], "device_kind", jax.default_backend())
    return "_" + "".join(c if c.isalnum() else "_" for c in str(kind).lower()).strip("_")
