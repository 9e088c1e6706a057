"""The result tables of README.md and experiments/README.md, written from the results.

Run:  python experiments/report.py            # rewrite the tables in place
      python experiments/report.py --check    # exit 1 when a table differs from its JSON
      python experiments/report.py --record-default   # (see below)

Each table lives between two marker comments in a Markdown file::

    <!-- report:NAME -->
    ...generated, never edited by hand...
    <!-- /report -->

and ``NAME`` is one of `BLOCKS`: a function of the committed results
(``experiments/results/*.json``, ``docs/default_metrics.json``) that returns the
Markdown. A block's text depends on the JSON alone (no clock, no machine, no git state),
so a fresh clone regenerates exactly what is committed. ``--check`` rewrites nothing:
it exits 1 naming each block that differs from what the JSON gives (with a diff), and
2 when a marker is malformed or names no known block.

Both modes also *print* (never fail on) a provenance flag for each result a block reads:

- ``no provenance``: the JSON has no ``machine`` object with its git commit (results
  written before ``experiments/_common.py`` recorded it);
- ``dirty``: ``machine.dirty``, the measured code differed from the commit;
- ``stale``: a module the result measures differs between its commit and ``HEAD``
  in code (a change to docstrings and comments alone leaves it fresh)
  (``git diff --name-only <commit> HEAD -- <modules>``; the flag names them). The
  modules a result measures (`measured_modules`) are the ``shfit/`` modules reachable
  by imports from the script that wrote it (its ``machine.command``: ``bench_x.py`` is
  ``experiments/bench_x.py``, ``shfit ...`` is ``shfit/app/cli.py``), read with `ast`
  (no import runs): the script's own imports, those of the ``experiments/`` helpers it
  imports (``_common.py``), and, transitively, each ``shfit`` module's imports, at
  module level or inside a function. A name imported from the package
  (``from shfit import Camera``) counts as the module that defines it; the package's
  ``__init__.py`` re-exports are not followed (they change no measured code). A change
  to the benchmark script itself, to a config or to a module outside that closure
  leaves the result fresh;
- ``commit unknown``: the commit is not in this clone's history.

Absolute times in every table are CPU wall seconds on the machine its JSON records
(no result here was measured on a GPU); ratios measured side by side in one run are
the figures to compare across machines.

``--record-default [DIR]`` runs ``shfit run configs/default.toml --out DIR`` (default
``/tmp/default_run``) and writes ``docs/default_metrics.json``: the run's
``metrics.json`` with the benchmark ``machine`` facts (git commit, dirty flag, command,
load average at the start and the end) merged into its ``machine`` object.

Pure standard library (no jax) except ``--record-default``, so CI runs ``--check`` in
a second.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import json
import math
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
DEFAULT_METRICS = ROOT / "docs" / "default_metrics.json"
#: The Markdown files whose marked blocks this script owns.
FILES = (ROOT / "README.md", ROOT / "experiments" / "README.md")
BEGIN = re.compile(r"<!-- report:([a-z0-9_]+) -->")
END = "<!-- /report -->"


# --------------------------------------------------------------------------------------
# Reading results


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


def _git(*args) -> subprocess.CompletedProcess:
    return subprocess.run(("git", *args), cwd=ROOT, capture_output=True, text=True,
                          timeout=20)


def flags(name: str, path: Path, d: dict | None,
          modules: list[str] | None = None) -> list[str]:
    """The provenance flags of one result (printed, never failing the check).
    ``modules``: the files it measures (default `measured_modules` of its script)."""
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
    try:
        known = _git("cat-file", "-e", f"{p['commit']}^{{commit}}").returncode == 0
    except (OSError, subprocess.SubprocessError):
        return out + [f"{rel}: staleness unknown (no git here)"]
    if not known:
        out.append(f"{rel}: commit unknown ({p['commit'][:9]} not in this history)")
        return out
    if modules is None:
        modules = measured_modules(script_of(name, d))
    changed = changed_since(p["commit"], modules)
    if changed is None:
        out.append(f"{rel}: staleness unknown (git diff failed)")
    elif changed:
        more = f" and {len(changed) - 6} more" if len(changed) > 6 else ""
        out.append(f"{rel}: stale (measured at {p['commit'][:9]}; since then "
                   f"{len(changed)} of the {len(modules)} modules it measures changed: "
                   f"{', '.join(changed[:6])}{more})")
    return out


def changed_since(commit: str, modules: list[str]) -> list[str] | None:
    """Which of ``modules`` (paths from the root) differ between ``commit`` and HEAD;
    None when git fails."""
    if not modules:
        return []
    r = _git("diff", "--name-only", commit, "HEAD", "--", *modules)
    if r.returncode != 0:
        return None
    return sorted(x for x in r.stdout.splitlines() if x and not _same_code(commit, x))


def _code(source: str) -> str | None:
    """A Python module's syntax tree without its docstrings and comments (`ast.dump`),
    or None when it does not parse."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return None
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def _same_code(commit: str, path: str) -> bool:
    """Whether a ``.py`` file changed only in docstrings and comments between
    ``commit`` and HEAD (so a result measured at ``commit`` still measures it)."""
    if not path.endswith(".py"):
        return False
    old, new = _git("show", f"{commit}:{path}"), _git("show", f"HEAD:{path}")
    if old.returncode != 0 or new.returncode != 0:
        return False
    a, b = _code(old.stdout), _code(new.stdout)
    return a is not None and a == b


def script_of(name: str, d: dict) -> Path:
    """The script whose imports say what result ``name`` measures: the first word of its
    ``machine.command`` (``bench_x.py`` -> ``experiments/bench_x.py``; ``shfit`` ->
    ``shfit/app/cli.py``), else ``experiments/<name>.py``."""
    cmd = provenance(d).get("command") or ""
    first = cmd.split()[0] if cmd.split() else ""
    if first in ("shfit", "shfit.app.cli") or name == "default_metrics":
        return ROOT / "shfit" / "cli.py"
    if first.endswith(".py"):
        return ROOT / "experiments" / Path(first).name
    return ROOT / "experiments" / f"{name}.py"


def _module_path(module: str) -> Path | None:
    """The file of a dotted module under the root (``shfit.render.image`` ->
    ``shfit/render/image.py`` or ``shfit/render/__init__.py``), None when there is none."""
    base = ROOT.joinpath(*module.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _package_exports(package: str) -> dict[str, str]:
    """``name -> module`` of the ``from .x import name`` lines in a package's
    ``__init__.py`` (what ``from package import name`` resolves to)."""
    p = _module_path(package)
    out: dict[str, str] = {}
    if p is None or p.name != "__init__.py":
        return out
    for node in ast.walk(_parse(p)):
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            for a in node.names:
                out[a.asname or a.name] = f"{package}.{node.module}"
    return out


def _parse(path: Path) -> ast.AST:
    try:
        return ast.parse(path.read_text(), str(path))
    except (OSError, SyntaxError, ValueError):
        return ast.Module(body=[], type_ignores=[])


def _imports(path: Path, package: str | None) -> set[str]:
    """Dotted modules imported anywhere in ``path`` (``package``: the file's own
    package, for relative imports; names imported from a package resolved by
    `_package_exports`)."""
    out: set[str] = set()
    for node in ast.walk(_parse(path)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if package is None:
                    continue
                parts = package.split(".")
                parts = parts[:len(parts) - (node.level - 1)]
                mod = ".".join(parts + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            exports = _package_exports(mod)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if _module_path(sub) is not None:
                    out.add(sub)  # a submodule (from shfit import render)
                elif a.name in exports:
                    out.add(exports[a.name])  # a re-exported name: its module
                else:
                    out.add(mod)  # a name defined in mod itself
    return out


#: The package whose modules a result measures.
PACKAGE = "shfit"


def measured_modules(script: Path) -> list[str]:
    """The `PACKAGE` modules (paths from the root, sorted) that ``script`` reaches by
    imports (module docstring, ``stale``); the script itself and helpers beside it
    (``experiments/_common.py``) are followed but not listed. Empty when the script is
    absent."""
    if not script.is_file():
        return []
    seen: set[Path] = set()
    todo: list[tuple[Path, str | None]] = [(script, None)]
    found: set[str] = set()
    if script.is_relative_to(ROOT / PACKAGE):
        rel = script.relative_to(ROOT).with_suffix("")
        found.add(str(script.relative_to(ROOT)))
        todo = [(script, ".".join(rel.parts[:-1]))]
    while todo:
        path, package = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        for mod in _imports(path, package):
            if mod == PACKAGE or mod.startswith(PACKAGE + "."):
                p = _module_path(mod)
                if p is None or p == ROOT / PACKAGE / "__init__.py":
                    continue  # the package's re-exports are not followed
                found.add(str(p.relative_to(ROOT)))
                pkg = mod if p.name == "__init__.py" else mod.rpartition(".")[0]
                todo.append((p, pkg))
            elif package is None and "." not in mod:
                helper = script.parent / f"{mod}.py"  # from _common import ...
                if helper.is_file():
                    todo.append((helper, None))
    return sorted(found)


# --------------------------------------------------------------------------------------
# Formatting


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
    p = provenance(d)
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


# --------------------------------------------------------------------------------------
# bench_paper


def _flip(r):
    return (r.get("image") or {}).get("flip")


def paper_sizes(d: dict, sc: dict | None = None) -> str:
    """The image sizes of a bench_paper result (of scene ``sc``, else the run's)."""
    src = sc if sc is not None and "timed_size" in sc else d
    s, e = src.get("timed_size", src.get("size")), src.get("error_size")
    if s == e:
        return f"times and FLIP both at {s}x{s}" + (
            " (not the paper's 256x256: a reference image there costs tens of minutes on "
            "the shared 2-core CPU)" if s < 256 else "")
    return (f"times at {s}x{s} but FLIP at {e}x{e} (an older run: the sizes differ, see "
            "experiments/README.md)")


def _scene_sizes(d: dict) -> str:
    """Each measured scene's size (one per scene: every time and error at it)."""
    per = [(s["scene"]["name"], s.get("timed_size"), s.get("error_size"))
           for s in d.get("scenes", {}).values() if "rows" in s]
    if not per or any(t is None for _, t, _ in per):
        return paper_sizes(d)
    if len({(t, e) for _, t, e in per}) == 1:
        return paper_sizes(d, next(s for s in d["scenes"].values() if "rows" in s))
    return "; ".join(f"{n}: {paper_sizes(d, dict(timed_size=t, error_size=e))}"
                     for n, t, e in per)


def _paper_fit(r: dict) -> bool:
    """A fit at the paper's placement, unweighted (older results: every fit)."""
    return r.get("strategy", "isosurface") == "isosurface" and \
        r.get("weights", "none") == "none"


def _fit_label(r: dict) -> str:
    extra = [x for x in (None if r.get("strategy", "isosurface") in (None, "isosurface")
                         else f"{r['strategy']} placement",
                         None if r.get("weights", "none") == "none"
                         else f"{r['weights']}-weighted") if x]
    if r.get("model") == "tucker":  # from the swept grid: a rank, no samples
        head = (f"Tucker rank {'x'.join(map(str, r.get('rank') or []))} of the "
                f"{r.get('grid_nodes')}-node swept grid, {r.get('storage_dtype', 'float32')}")
    elif r.get("rank"):  # Tucker fitted from the samples
        head = (f"{r['model']} rank {'x'.join(map(str, r['rank']))}, {r['samples']} samples,"
                f" {r.get('storage_dtype', 'float32')}")
    else:
        head = f"{r['model']} degree {r.get('degree')}, {r['samples']} samples"
    return head + (", " + ", ".join(extra) if extra else "")


def block_paper_table(_name) -> list[str]:
    path, d = result("bench_paper")
    if d is None:
        return missing("bench_paper")
    sc = d.get("scenes", {}).get("paper")
    if not sc or "rows" not in sc:
        return ["(bench_paper.json has no paper scene.)"]
    rows = sc["rows"]
    base = sc.get("dense_baseline")
    dense = sorted((r["longest"], k) for k, r in rows.items()
                   if r.get("kind") == "dense" and r.get("build") == "sweep")
    fits = {k: r for k, r in rows.items() if r.get("kind") == "fitted"}
    pick = [("bare march (floor)", "bare_march")]
    if dense:
        b = f"dense_sweep@{base}" if f"dense_sweep@{base}" in rows else dense[-1][1]
        R = rows[b]["longest"]
        pick += [(f"dense grid, {R} nodes on the long axis, swept", b),
                 ("same grid, naive build" + (" (extrapolated)" if rows.get(
                     f"dense_naive@{R}", {}).get("extrapolated") else ""),
                  f"dense_naive@{R}")]
        if dense[0][1] != b:
            pick.append((f"dense grid, {dense[0][0]} nodes on the long axis", dense[0][1]))
    g = [k for k in fits if fits[k].get("model") == "global" and _paper_fit(fits[k])]
    if g:
        k = min(g, key=lambda k: abs(math.log(fits[k]["samples"] / 1000)))
        pick.append((f"global cubic, {fits[k]['samples']} samples (the paper)", k))
    if fits:
        k = min(fits, key=lambda k: (_flip(fits[k]) or math.inf))
        r = fits[k]
        pick.append((_fit_label(r) + " (lowest FLIP of the fits)", k))
    pick.append(("exact SH (truncation floor)", "exact_sh"))
    out = []
    for label, k in pick:
        r = rows.get(k)
        if r is None:
            continue
        once = r.get("render_s_once", r.get("render_s_error_size"))
        rs = fspread(r) if r.get("render_s") is not None else (
            f"{fnum(once, '.1f')} (once)" if once is not None else "-")
        out.append([label, fbytes(r.get("storage_bytes")) if k != "exact_sh" else "-",
                    fnum(r.get("precompute_s"), ".3g") if k != "exact_sh" else "-", rs,
                    fnum(_flip(r), ".4f")])
    s = sc.get("scene", {})
    shape = "x".join(map(str, s.get("shape", [])))
    return [f"{shape} sphere cloud, {s.get('bands')} SH bands; {paper_sizes(d, sc)}; "
            "render s is the median of the compiled calls (min–max):", "",
            *table(["method", "storage", "precompute s", "render s", "FLIP"], out), "",
            floor_sentence(rows), "", *_fronts_line(sc),
            *([f"Note: {sc['note']}.", ""] if sc.get("note") else []),
            source_line("bench_paper", d)]


def _fronts_line(sc: dict) -> list[str]:
    pngs = sc.get("plots") or []
    if not pngs:
        return []
    return ["Pareto fronts (FLIP against storage, precompute and render): "
            + ", ".join(f"`experiments/results/{x}`" for x in pngs) + ".", ""]


def block_paper_fields(_name) -> list[str]:
    """Per scene of bench_paper: the placement per model and the weighted/unweighted
    pairs (FLIP, and the equal-FLIP storage ratio interpolated on the dense front)."""
    path, d = result("bench_paper")
    if d is None:
        return missing("bench_paper")
    L = []
    for key, sc in d.get("scenes", {}).items():
        if "skipped" in sc:
            L += [f"{key}: skipped ({sc['skipped']}).", ""]
            continue
        pl, wp = sc.get("placement"), sc.get("weight_pairs")
        if not pl and not wp:
            continue
        s = sc["scene"]
        L += [f"{s['name']} ({'x'.join(map(str, s['shape']))}), {sc['timed_size']}x"
              f"{sc['timed_size']}:", ""]
        if pl:
            names = list(dict.fromkeys(k for e in pl.values() for k in e["flip"]))
            L += table(["model", "samples", *[f"FLIP {k}" for k in names], "best"],
                       [[m, str(e["count"]), *[fnum(e["flip"].get(k), ".4f") for k in names],
                         e["best"]] for m, e in pl.items()], "lr" + "r" * len(names) + "l")
            L.append("")
        if wp:
            L += table(["fit", "weights", "FLIP unweighted", "FLIP weighted",
                        "weighted / unweighted", "storage x interp (u / w)"],
                       [[e["unweighted"], e["weights"], fnum(e["flip"][0], ".4f"),
                         fnum(e["flip"][1], ".4f"), fnum(e["flip_ratio"], ".3f"),
                         f"{fx(e['storage_ratio_interp'][0])} / "
                         f"{fx(e['storage_ratio_interp'][1])}"] for e in wp], "llrrrr")
            L.append("")
        L += _fronts_line(sc)
    if not L:
        return ["(bench_paper.json predates the placement and weight measurements.)", "",
                source_line("bench_paper", d)]
    return [*L, "storage x interp: the dense grid of the fit's FLIP, interpolated log-log "
            "on the dense front, over the fit (- when the front does not bracket it).", "",
            source_line("bench_paper", d)]


#: "At the bare-march floor" is said of a field only when its render measured within
#: this factor of the bare march (the issue-7 target for the fitted render).
FLOOR_FACTOR = 1.25


def floor_sentence(rows: dict) -> str:
    """Which fields rendered within `FLOOR_FACTOR` of the bare march, and how far the
    others are (each field's own measured ``render_vs_bare``)."""
    near, far = [], []
    for k, r in rows.items():
        x = r.get("render_vs_bare")
        if r.get("kind") not in ("dense", "fitted") or x is None or r.get("render_of") or \
                r.get("build") == "naive":
            continue
        (near if x <= FLOOR_FACTOR else far).append(f"{k} {fnum(x, '.2f')}x")
    return (f"Render against the bare march (measured, x floor): within {FLOOR_FACTOR:g}x, "
            + (", ".join(near) or "none") + "; slower, " + (", ".join(far) or "none") + ".")


#: The bench_paper targets the README's summary shows, by key, in this order.
PAPER_TARGETS = (
    ("storage", "storage, dense / fitted at equal FLIP", ">= 1000x"),
    ("precompute_naive", "precompute, naive dense / fitted at equal FLIP", ">= 50x"),
    ("precompute_sweep", "precompute, best (swept) dense / fitted at equal FLIP", ">= 10x"),
    ("render_dense", "render, dense trilinear / fitted", ">= 4x"),
    ("render_bare", "render, fitted / bare march", "<= 1.25x"),
    ("flip_exact", "image error, best fitted / exact SH", "<= 2x"))


def _target_key(t: dict) -> str | None:
    if t.get("key"):
        return t["key"]
    name = t.get("target", "")
    if "interpolated" in name:
        return None  # the older runs' interpolated rows; their headline is the discrete
    for key, words in (("storage", "storage"), ("precompute_naive", "naive"),
                       ("precompute_sweep", "swept"), ("render_dense", "dense trilinear"),
                       ("render_bare", "bare march"), ("flip_exact", "exact-SH")):
        if words in name:
            return key
    return None


def _paper_target_cell(t: dict | None) -> str:
    if t is None:
        return "-"
    v = fx(t.get("measured"))
    if t.get("discrete") is not None:
        v += f" (discrete {fx(t['discrete'])})"
    return f"{v}, {reached(t.get('reached'))}"


def block_paper_targets(_name) -> list[str]:
    path, d = result("bench_paper")
    if d is None:
        return missing("bench_paper")
    scenes = [(k, s) for k, s in d.get("scenes", {}).items() if "targets" in s]
    if not scenes:
        return ["(bench_paper.json has no measured scene.)"]
    by = {k: {_target_key(t): t for t in s["targets"]} for k, s in scenes}
    hdr = ["target", "want"] + [s["scene"]["name"] for _, s in scenes]
    rows = [[what, want] + [_paper_target_cell(by[k].get(key)) for k, _ in scenes]
            for key, what, want in PAPER_TARGETS]
    interp = any(t.get("discrete") is not None for s in scenes for t in s[1]["targets"])
    note = ("Each cell: the measured ratio, and whether it reaches the target. At equal "
            "FLIP the headline is the dense grid interpolated log-log on the dense front "
            "to the fitted field's FLIP (the discrete match, the next grid run whose FLIP "
            "is at most the fit's, in brackets); a target is reached only by the "
            "interpolated figure." if interp else
            "Each cell: the measured ratio at equal FLIP over the configurations run "
            "(discrete matches: an older run, before the interpolated headline), and "
            "whether it reaches the target.")
    skipped = [f"{k}: {s['skipped']}" for k, s in d.get("scenes", {}).items()
               if "skipped" in s]
    for key, what in (("wdas", "the Disney cloud"), ("smoke", "the smoke plume")):
        if key not in d.get("scenes", {}) and (key == "wdas" or "sizes" in d):
            skipped.append(f"{what} was not run for this result")
    return [*table(hdr, rows, "ll" + "r" * len(scenes)), "", note
            + (" Skipped: " + "; ".join(skipped) + "." if skipped else ""), "",
            *_field_targets(scenes), f"Sizes: {_scene_sizes(d)}.", "",
            source_line("bench_paper", d)]


#: Issue 11's targets (bench_paper's ``field_targets``), by key, in this order.
FIELD_TARGET_ROWS = (
    ("flip_at", "best field FLIP"),
    ("storage", "storage, dense / field at equal FLIP"),
    ("precompute", "precompute, that field / swept dense at equal FLIP"),
    ("flip_exact", "best field FLIP / exact SH"),
    ("render_bare", "render, fastest Tucker field / bare march"))


def _field_targets(scenes) -> list[str]:
    """Issue 11's targets per scene (each cell: measured, reached, and the field), or
    nothing for a result that predates them."""
    have = [(k, s) for k, s in scenes if s.get("field_targets")]
    if not have:
        return []
    by = {k: {t["key"]: t for t in s["field_targets"]} for k, s in have}
    want = {t["key"]: t["want"] for _, s in have for t in s["field_targets"]}

    def cell(t):
        if t is None:
            return "-"
        v = fnum(t["measured"], ".4f") if t["key"] == "flip_at" else fx(t.get("measured"))
        return f"{v}, {reached(t.get('reached'))} ({t.get('pair') or '-'})"

    rows = [[what, want.get(key, "-")] + [cell(by[k].get(key)) for k, _ in have]
            for key, what in FIELD_TARGET_ROWS if key in want]
    return ["Fitted fields against issue 11's targets (storage and precompute at the "
            "largest storage ratio among the fields at FLIP <= 0.01, among all the fields "
            "the dense front brackets when none is; the field in brackets):", "",
            *table(["target", "want"] + [s["scene"]["name"] for _, s in have], rows,
                   "ll" + "r" * len(have)), ""]


# --------------------------------------------------------------------------------------
# bench_vs_mitsuba


def block_mitsuba(_name) -> list[str]:
    path, d = result("bench_vs_mitsuba")
    if d is None:
        return missing("bench_vs_mitsuba")
    if "new_view" not in d:
        return ["(bench_vs_mitsuba.json predates the fair comparison: rerun "
                "`python experiments/bench_vs_mitsuba.py`.)", "", source_line(
                    "bench_vs_mitsuba", d)]
    rows = []
    for k, rel in d["relight"].items():
        m = rel["mitsuba"]
        rows.append([f"relight ({k} transfer images)",
                     fnum(rel["relit_vs_reference"]["flip"], ".4f"),
                     f"{fnum(rel['relight']['relight_s'] * 1e3, '.2f')} ms",
                     _mitsuba_cell(m), fx(rel.get("mitsuba_over_relight")),
                     f"{fnum(rel['transfer_images']['transfer_images_s'], '.3f')} s once; "
                     f"break-even {fnum(rel.get('break_even_relights'), '.2g')} relights"])
    for k, m in d["new_view"].items():
        meth = d["methods"][k]
        rows.append([f"new view ({k}, full render)", fnum(m["flip_target"], ".4f"),
                     f"{fnum(meth['render_s'], '.3f')} s", _mitsuba_cell(m),
                     fx(m.get("mitsuba_over_ours")), "-"])
    s = d["timed_size"]
    faster = [k for k, m in d["new_view"].items() if (m.get("mitsuba_over_ours") or 0) > 1]
    slower = [k for k, m in d["new_view"].items() if m.get("mitsuba_over_ours") is not None
              and m["mitsuba_over_ours"] <= 1]
    rel = [r.get("mitsuba_over_relight") for r in d["relight"].values()
           if r.get("mitsuba_over_relight") is not None]
    above = [k for k, m in list(d["new_view"].items()) + [
        (f"relight {k}", r["mitsuba"]) for k, r in d["relight"].items()]
        if m.get("render_s") is not None and not m.get("reached")]
    summary = ("In words: relighting was " + (f"{fnum(min(rel))}x to {fnum(max(rel))}x"
                                              if rel else "not compared")
               + " faster than Mitsuba at equal FLIP; a full render from a new view was "
               + (f"faster than Mitsuba for {', '.join(faster)}" if faster else "")
               + (" and " if faster and slower else "")
               + (f"slower for {', '.join(slower)}" if slower else "")
               + (f". Mitsuba's timed images came out slightly above the target FLIP for "
                  f"{', '.join(above)} (the spp is interpolated on a noisy sweep), which "
                  "favours Mitsuba." if above else "."))
    return [f"{d['scene']['name']} ({'x'.join(map(str, d['scene']['shape']))} voxels), "
            f"{s}x{s} for every time and every FLIP; Mitsuba 3 `{d['mitsuba_variant']}` at "
            "equal FLIP: its images scored against our reference averaged over each pixel "
            "(its box filter), ours against our pixel-centre reference; spp interpolated "
            "log-log between the bracketing spp of its sweep, the best of four samplers, "
            "render timed apart from scene load (median of the timed renders, whose "
            "images are the ones scored):", "",
            *table(["ours", "FLIP", "our time", "Mitsuba at that FLIP", "Mitsuba / ours",
                    "transfer-image pass"], rows, "lrrrrl"), "", summary, "",
            source_line("bench_vs_mitsuba", d)]


def _mitsuba_cell(m: dict) -> str:
    if m.get("render_s") is None:
        return m.get("note", "not reached")
    return (f"{fnum(m['render_s'], '.3f')} s ({m['sampler']}, {m['spp']} spp; FLIP "
            f"{fnum(m['timed_flip'], '.4f')}{'' if m['reached'] else ', above the target'})")


def block_mitsuba_full(_name) -> list[str]:
    path, d = result("bench_vs_mitsuba")
    if d is None:
        return missing("bench_vs_mitsuba")
    if "new_view" not in d:
        return block_mitsuba(_name)
    L = block_mitsuba(_name)[:-1]
    pdx = d["pixel_definition"]
    L += [f"Pixel definition: Mitsuba at {pdx['mitsuba_spp']} spp has FLIP "
          f"{fnum(pdx['vs_pixel_average']['flip'], '.4f')} against the pixel-averaged "
          f"reference and {fnum(pdx['vs_pixel_centre']['flip'], '.4f')} against the "
          "pixel-centre one (the two references differ by FLIP "
          f"{fnum(pdx['pixel_average_vs_centre']['flip'], '.4f')}).", "",
          "Mitsuba's sweep (first sky; FLIP the mean of two seeds against the "
          "pixel-averaged reference; render s after a warm-up at that spp):", ""]
    samplers = d["mitsuba"]["samplers"]
    spps = sorted({r["spp"] for s in samplers.values() for r in s["sweep"]})
    rows = []
    for spp in spps:
        row = [str(spp)]
        for s in samplers.values():
            r = next((r for r in s["sweep"] if r["spp"] == spp), None)
            row.append("-" if r is None else
                       f"{fnum(r.get('flip', _flip(r)), '.4f')} / {fnum(r['render_s'], '.3f')} s")
        rows.append(row)
    L += table(["spp", *[f"{k} FLIP / s" for k in samplers]], rows)
    L += ["", "Our methods (renders interleaved with the bare march):", ""]
    rows = []
    for k, m in d["methods"].items():
        rows.append([k, fnum(m.get("precompute_s"), ".3g"), fspread(m), fx(m.get("x_bare")),
                     fnum((m.get("vs_reference") or {}).get("flip"), ".4f"),
                     str(m.get("timed_size", "-")), str(m.get("error_size") or "-")])
    L += table(["method", "precompute s", "render s", "x bare", "FLIP", "timed size",
                "error size"], rows)
    return [*L, "", source_line("bench_vs_mitsuba", d)]


# --------------------------------------------------------------------------------------
# bench_render, bench_speed_error


def block_render(_name) -> list[str]:
    path, d = result("bench_render")
    if d is None:
        return missing("bench_render")
    L = []
    for label, sc in d.get("scenes", {}).items():
        rows = []
        for k, r in sc["methods"].items():
            if "skipped" in r:
                rows.append([k, "skipped", "-", "-", "-", "-", "-"])
                continue
            ts = r.get("timed_size", r.get("size"))
            es = r.get("error_size", (r.get("vs_reference") or {}).get("size"))
            rs = fspread(r)
            if r.get("render_s_est") is not None:
                rs += f" (at {ts}; est. {fnum(r['render_s_est'], '.1f')} at {r['est_size']})"
            bare = sc["methods"]["bare_march"]["render_s"]
            rows.append([k, rs, fx(r["render_s"] / bare), fnum(r.get("compile_s"), ".2f"),
                         fnum((r.get("vs_reference") or {}).get("flip"), ".4f"),
                         str(ts), str(es or "-")])
        L += [f"{label} ({'x'.join(map(str, sc['shape']))}):", "",
              *table(["method", "render s", "x bare", "compile s", "FLIP", "timed size",
                      "error size"], rows), ""]
    return [*L, source_line("bench_render", d)]


def block_speed_error(name) -> list[str]:
    key = "bench_speed_error" + next((f"_{c}" for c in ("wdas", "smoke") if name.endswith(c)),
                                     "")
    path, d = result(key)
    if d is None:
        return missing(key)
    L = []
    fl = d.get("render_floor")
    if fl:
        rows = [[k, fspread(v), fnum(v.get("compile_s"), ".2f"), fx(v.get("x_bare")),
                 fx(v.get("dense_over_this"))] for k, v in fl["rows"].items()]
        L += [f"Render against its floor ({fl['size']}x{fl['size']}, {fl.get('note', '')}):",
              "", *table(["method", "render s", "compile s", "x bare march", "dense / this"],
                         rows), ""]
    rl = d.get("relighting")
    if rl:
        es = rl.get("error_size")
        L.append(f"Relighting ({rl['pair'][0]} -> {rl['pair'][1]}, field {rl['field']}): "
                 f"transfer images {fnum(rl['transfer_images_s'], '.3f')} s once, relight "
                 f"{fnum(rl['relight_s'] * 1e3, '.2f')} ms, fresh render "
                 f"{fnum(rl['fresh_render_s'], '.3f')} s, timed at {rl['size']}x{rl['size']}; "
                 f"relit FLIP {fnum(rl['relit_image']['flip'], '.4f')} at {es}x{es}.")
        mt = rl.get("mitsuba", {})
        if mt.get("available") and "match" in mt:
            m = mt["match"]
            L.append(f"Mitsuba 3 at that FLIP: {_mitsuba_cell(m)}; "
                     f"x{fnum(mt.get('mitsuba_over_relight'))} the relight, "
                     f"x{fnum(mt.get('mitsuba_over_fresh'))} our fresh render; break-even "
                     f"{fnum(mt.get('break_even_relights'), '.2g')} relights.")
        elif mt.get("available"):
            L.append(f"Mitsuba 3 ({mt['variant']}): {mt['render_spp']} spp at "
                     f"{mt['size']}x{mt['size']}, {fnum(mt['render_s'], '.3f')} s (an older "
                     "run: the next power of two of the sweep, scored at the error size "
                     "against the pixel-centre reference).")
        L.append("")
    tg = d.get("targets", [])
    if tg:
        L += table(["target", "want", "measured", "reached"],
                   [[t["target"], t["want"], fnum(t.get("measured")), reached(t.get("reached"))]
                    for t in tg], "llrl") + [""]
    s, e = d.get("size"), d.get("error_size")
    L.append(f"Sizes: sweeps timed at {s}x{s}, FLIP at {e}x{e}.")
    return [*L, "", source_line(key, d)]


# --------------------------------------------------------------------------------------
# The default run


def block_default_run(_name) -> list[str]:
    d = load(DEFAULT_METRICS)
    if d is None:
        return ["(no results: `docs/default_metrics.json` is absent; made by "
                "`python experiments/report.py --record-default`.)"]
    rows = []
    for k, m in d["methods"].items():
        im = m.get("image", {})
        rows.append([k, fbytes(m.get("storage_bytes")), fnum(m.get("precompute_s"), ".2f"),
                     fnum(m.get("render_s"), ".3f"), fnum(m.get("compile_s"), ".2f"),
                     fnum(m.get("field_rel_rms"), ".4f"),
                     fnum(im.get("psnr_db"), ".2f", none="inf"), fnum(im.get("flip"), ".4f")])
    s, img, lt = d["scene"], d["image"], d.get("lighting") or {}
    light = []
    if lt.get("sun_mode") == "direct":
        light.append("a direct sun")
    if lt.get("phase_g"):
        light.append(f"Henyey-Greenstein g = {lt['phase_g']:g}")
    p = provenance(d)
    src = ("Source: `docs/default_metrics.json` (`shfit run configs/default.toml`), "
           + (f"commit `{p['commit'][:9]}`" + (" with uncommitted changes" if p["dirty"]
                                               else "") if p["commit"] else
              "no recorded commit")
           + f"; {d['machine'].get('cpus', '?')}-core CPU, {d['machine'].get('dtype')}"
           + (f", load average {p['load'][0]:.1f} at the start" if p["load"][0] is not None
              else "")
           + f"; {fnum(d.get('wall_s'), '.0f')} s wall; times are CPU wall seconds.")
    return [f"{s['name']} {'x'.join(map(str, s['shape']))}, {img['width']}x{img['height']}, "
            f"{d.get('sh_bands')} SH bands" + (", " + ", ".join(light) if light else "")
            + "; render times exclude compilation, FLIP is HDR-FLIP against the reference:",
            "", *table(["method", "storage", "precompute s", "render s", "compile s",
                        "field rel RMS", "PSNR dB", "FLIP"], rows), "", src]


# --------------------------------------------------------------------------------------
# Provenance of everything the blocks read


def block_provenance(_name) -> list[str]:
    rows = []
    for name in SOURCES:
        path, d = result(name)
        rel = str(path.relative_to(ROOT))
        if d is None:
            rows.append([f"`{rel}`", "absent", "-", "-", "-", "-"])
            continue
        p = provenance(d)
        rows.append([f"`{rel}`", f"`{p['commit'][:9]}`" if p["commit"] else "none recorded",
                     "-" if p["dirty"] is None else ("yes" if p["dirty"] else "no"),
                     f"`{p['command']}`" if p["command"] else "-",
                     f"{p['cpus'] or '?'}-core CPU" + (f" ({p['backend']})" if p["backend"]
                                                      else ""),
                     " / ".join(fnum(x, ".1f") for x in p["load"])])
    return [*table(["result", "commit", "dirty", "command", "device", "load start / end"],
                   rows, "llllll"), "",
            "Every absolute time is CPU wall seconds on that machine (no GPU was lent for "
            "these runs); `python experiments/report.py` also prints which results are "
            "stale (a `shfit/` module its script reaches by imports changed since its "
            "commit)."]


# --------------------------------------------------------------------------------------
# bench_bounces


#: The bounce counts the bounces block shows (those a run measured among them).
BOUNCE_COLUMNS = (1, 2, 3, 4, 8, 16)


def block_bounces(name) -> list[str]:
    """Per cloud and g: the truncation error of N bounces against the converged image,
    the fields' own error, the bounces a cloud needs, and what a bounce costs."""
    path, d = result("bench_bounces")
    if d is None:
        return missing("bench_bounces")
    clouds = [c for c in d.get("clouds", []) if "rows" in c]
    if not clouds:
        return ["(no cloud measured in `experiments/results/bench_bounces.json`.)"]
    ns = [n for n in BOUNCE_COLUMNS if any(r["N"] == n for c in clouds for r in c["rows"])]
    head = (["cloud", "g"] + [f"N = {n}" for n in ns]
            + ["dense / local own FLIP", "N needed (dense / global / local)",
               "one bounce s", "grid vs 2x grid FLIP"])
    rows = []
    for c in clouds:
        by_n = {r["N"]: r for r in c["rows"]}
        own, need = c.get("own_error", {}), c.get("bounces_needed", {})
        rg = c.get("reference_grid") or {}
        vs = (rg.get("methods_grid_vs_reference_grid") or {}).get("flip")
        rows.append([
            f"{c['scene']} ({'x'.join(map(str, c['shape']))}, grid "
            f"{'x'.join(map(str, c['grid']))})", f"{c['phase_g']:g}",
            *[fnum(by_n[n]["truncation"]["flip"], ".4f") if n in by_n else "-" for n in ns],
            " / ".join(fnum(own.get(m, {}).get("flip"), ".4f") for m in ("dense", "local")),
            " / ".join(fnum(need.get(m, {}).get("flip"), "d", "> " + str(max(by_n)))
                       for m in ("dense", "global", "local")),
            fnum(c["bounce"]["bounce_s"], ".2f"),
            fnum(vs, ".4f") + (f" (N = {rg['bounces']})" if vs is not None else "")])
    m = d.get("machine", {})
    return [f"HDR-FLIP of exact single scattering plus bounces 2..N against the converged "
            f"image (bench_bounces: albedo {d.get('albedo')}, sky and direct sun, "
            f"{clouds[0]['size'][0]}x{clouds[0]['size'][1]}); a field's own error is its "
            "single scattering against the reference's; *N needed*: the smallest N whose "
            "truncation FLIP is below the field's own:", "",
            *table(head, rows, "ll" + "r" * (len(head) - 2)), "",
            f"Source: `{path.relative_to(ROOT)}`; {m.get('cpus', '?')}-core CPU, "
            f"{m.get('dtype', '?')}; each cloud's commit and load in its own `machine`."]


#: The results the blocks read (the provenance table lists them in this order).
SOURCES = ("bench_paper", "bench_vs_mitsuba", "bench_render", "bench_speed_error",
           "bench_speed_error_wdas", "bench_speed_error_smoke", "bench_bounces",
           "default_metrics")

#: Block name -> (generator, the results it reads).
BLOCKS: dict[str, tuple[Callable[[str], list[str]], tuple[str, ...]]] = {
    "default_run": (block_default_run, ("default_metrics",)),
    "paper_table": (block_paper_table, ("bench_paper",)),
    "paper_targets": (block_paper_targets, ("bench_paper",)),
    "paper_fields": (block_paper_fields, ("bench_paper",)),
    "mitsuba": (block_mitsuba, ("bench_vs_mitsuba",)),
    "mitsuba_full": (block_mitsuba_full, ("bench_vs_mitsuba",)),
    "render": (block_render, ("bench_render",)),
    "speed_error": (block_speed_error, ("bench_speed_error",)),
    "speed_error_wdas": (block_speed_error, ("bench_speed_error_wdas",)),
    "speed_error_smoke": (block_speed_error, ("bench_speed_error_smoke",)),
    "bounces": (block_bounces, ("bench_bounces",)),
    "provenance": (block_provenance, SOURCES),
}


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
            path, d = result(name)
            for msg in flags(name, path, d):
                print(f"flag: {msg}")
    if a.check:
        if bad:
            print("report --check: these tables differ from the results (run `python "
                  "experiments/report.py`):\n  " + "\n  ".join(bad), file=sys.stderr)
            return 1
        print(f"report --check: every table matches its JSON ({len(used)} results read)")
    else:
        print(f"report: {len(bad)} block(s) rewritten" + (": " + ", ".join(bad) if bad
                                                        else ""))
    return 0


def record_default(out: Path) -> None:
    """``shfit run configs/default.toml --out out``, then ``docs/default_metrics.json``."""
    sys.path.insert(0, str(ROOT / "experiments"))
    from _common import finish_facts, machine_facts, write_json  # jax: only here

    facts = machine_facts()
    cmd = [sys.executable, "-m", "shfit.app.cli", "run", "configs/default.toml", "--out",
           str(out)]
    facts["command"] = "shfit run configs/default.toml --out " + str(out)
    r = subprocess.run(cmd, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"report: shfit run failed (exit {r.returncode})")
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["machine"] = {**metrics.get("machine", {}), **finish_facts(facts)}
    write_json(DEFAULT_METRICS, metrics)
    print(f"wrote {DEFAULT_METRICS}")


if __name__ == "__main__":
    sys.exit(main())
