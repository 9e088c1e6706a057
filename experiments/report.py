"""The result tables of README.md and experiments/README.md, written from the results.

Run:  python -m experiments.report            # rewrite the tables in place
      python -m experiments.report --check    # exit 1 when a table differs from its JSON
      python -m experiments.report --record-default   # (see below)

Each table lives between two marker comments in a Markdown file::

    <!-- report:NAME -->
    ...generated, never edited by hand...
    <!-- /report -->

and ``NAME`` is one of `BLOCKS` (`experiments._blocks`, bench_paper's in
`experiments._paper_blocks`): a function of the committed results
(``experiments/results/*.json``, ``docs/default_metrics.json``) that returns the
Markdown. A block's text depends on the JSON alone (no clock, no machine, no git state),
so a fresh clone regenerates exactly what is committed. ``--check`` rewrites nothing:
it exits 1 naming each block that differs from what the JSON gives (with a diff), and
2 when a marker is malformed or names no known block.

Both modes also *print* (never fail on) a provenance flag for each result a block reads
(`experiments._provenance.flags`):

- ``no provenance``: the JSON has no ``machine`` object with its git commit (results
  written before the benchmarks recorded it);
- ``dirty``: ``machine.dirty``, the measured code differed from the commit;
- ``stale``: a ``shfit`` definition the result measures differs *in code* between its
  commit and the working tree, or appeared or vanished (`experiments._stale`: the
  top-level definitions its script reaches by imports and then by name, each
  fingerprinted by its name and its syntax tree without docstrings and imports, so a
  definition moved to another module, or a rewritten import, leaves the result fresh);
  the flag names the definitions. The script is the one its ``machine.command`` names
  (``python -m experiments.bench_x`` or, recorded before the benchmarks were a
  package, ``bench_x.py``: ``experiments/bench_x.py``; ``shfit ...``:
  ``shfit/app/cli.py``). A change to the benchmark script itself, to a config or to
  code it does not reach leaves the result fresh;
- ``commit unknown``: the commit is not in this clone's history.

Absolute times in every table are CPU wall seconds on the machine its JSON records
(no result here was measured on a GPU); ratios measured side by side in one run are
the figures to compare across machines.

``--record-default [DIR]`` runs ``shfit run configs/default.toml --out DIR`` (default
``/tmp/default_run``) and writes ``docs/default_metrics.json``: the run's
``metrics.json`` with the benchmark ``machine`` facts (git commit, dirty flag, command,
load average at the start and the end) merged into its ``machine`` object.

Pure standard library (no jax) except ``--record-default``, so CI runs ``--check`` in
seconds.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import subprocess
import sys
from pathlib import Path

from . import _provenance as P
from ._blocks import BLOCKS, SOURCES

#: The Markdown files whose marked blocks this script owns.
FILES = (P.ROOT / "README.md", P.ROOT / "experiments" / "README.md")
BEGIN = re.compile(r"<!-- report:([a-z0-9_]+) -->")
END = "<!-- /report -->"


# --------------------------------------------------------------------------------------
# Blocks in Markdown files


class MarkerError(ValueError):
    pass


def render_blocks(text: str, where: str) -> tuple[str, list[tuple[str, str, str]], set]:
    """``text`` with every marked block regenerated; the blocks that changed as
    ``(name, old, new)``; the block names seen."""
    lines = text.split("\n")
    out, changed, seen = [], [], set()
    i = 0
    while i < len(lines):
        m = BEGIN.fullmatch(lines[i].strip())
        out.append(lines[i])
        if lines[i].strip() == END:
            raise MarkerError(f"{where}:{i + 1}: {END} without an opening marker")
        if not m:
            i += 1
            continue
        name = m.group(1)
        if name not in BLOCKS:
            raise MarkerError(f"{where}:{i + 1}: unknown block {name!r}; expected one of "
                              f"{', '.join(sorted(BLOCKS))}")
        j = i + 1
        while j < len(lines) and lines[j].strip() != END:
            if BEGIN.fullmatch(lines[j].strip()):
                raise MarkerError(f"{where}:{j + 1}: block {name!r} opened at line {i + 1}"
                                  " is not closed before the next one")
            j += 1
        if j == len(lines):
            raise MarkerError(f"{where}:{i + 1}: block {name!r} has no {END}")
        old = "\n".join(lines[i + 1:j])
        new = "\n".join(["", *BLOCKS[name][0](name), ""])
        if old != new:
            changed.append((name, old, new))
        seen.add(name)
        out += new.split("\n")
        out.append(lines[j])
        i = j + 1
    return "\n".join(out), changed, seen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true",
                    help="exit 1 when a table differs from what the JSON gives")
    ap.add_argument("--record-default", nargs="?", const="/tmp/default_run", default=None,
                    metavar="DIR", help="run configs/default.toml into DIR and write "
                                        "docs/default_metrics.json")
    ap.add_argument("--files", nargs="*", type=Path, default=None,
                    help="Markdown files (default README.md and experiments/README.md)")
    a = ap.parse_args(argv)
    if a.record_default is not None:
        record_default(Path(a.record_default))
    files = a.files or list(FILES)
    bad, used = [], set()
    for f in files:
        try:
            text = f.read_text()
            new, changed, seen = render_blocks(text, str(f))
        except OSError as e:
            print(f"report: cannot read {f}: {e}", file=sys.stderr)
            return 2
        except MarkerError as e:
            print(f"report: {e}", file=sys.stderr)
            return 2
        for name in seen:
            used.update(BLOCKS[name][1])
        for name, old, nw in changed:
            bad.append(f"{f}: block {name!r}")
            if a.check:
                sys.stdout.writelines(difflib.unified_diff(
                    (old + "\n").splitlines(True), (nw + "\n").splitlines(True),
                    f"{f} [{name}] as committed", f"{f} [{name}] from the JSON"))
        if not a.check and changed:
            f.write_text(new)
    for name in SOURCES:
        if name in used:
            path, d = P.result(name)
            for msg in P.flags(name, path, d):
                print(f"flag: {msg}")
    if a.check:
        if bad:
            print("report --check: these tables differ from the results (run `python -m "
                  "experiments.report`):\n  " + "\n  ".join(bad), file=sys.stderr)
            return 1
        print(f"report --check: every table matches its JSON ({len(used)} results read)")
    else:
        print(f"report: {len(bad)} block(s) rewritten" + (": " + ", ".join(bad) if bad
                                                        else ""))
    return 0


def record_default(out: Path) -> None:
    """``shfit run configs/default.toml --out out``, then ``docs/default_metrics.json``."""
    from ._common import finish_facts, machine_facts, write_json  # jax: only here

    facts = machine_facts()
    cmd = [sys.executable, "-m", "shfit.app.cli", "run", "configs/default.toml", "--out",
           str(out)]
    facts["command"] = "shfit run configs/default.toml --out " + str(out)
    r = subprocess.run(cmd, cwd=P.ROOT)
    if r.returncode != 0:
        raise SystemExit(f"report: shfit run failed (exit {r.returncode})")
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["machine"] = {**metrics.get("machine", {}), **finish_facts(facts)}
    write_json(P.DEFAULT_METRICS, metrics)
    print(f"wrote {P.DEFAULT_METRICS}")


if __name__ == "__main__":
    sys.exit(main())
