"""Ablation sweeps: the product of swept config keys, one experiment each, resumable.

`run_ablation(cfg, sweeps, out_dir)` runs the product of ``sweeps`` (each run in
``out_dir/runs/<id>/``, by `shfit.app.run.run_experiment`), appends one line per
finished run to ``results.jsonl`` (rewritten atomically), skips finished runs when
rerun, and shares the work that does not depend on the swept keys (reference, exact SH,
dense grid, probes) through a `shfit.app.cache.Cache` in ``out_dir/cache/``. Then it draws
the plots (`shfit.app.plots.ablation_plots`).

Across machines (a Slurm array or any other scheduler): ``shard=(i, n)`` runs only the
i-th of n interleaved slices of the sweep (``runs[i-1::n]`` of the product's order, i
from 1), into its own ``out_dir`` (its ``ablate.json`` records the config, the sweeps and
the shard; resumable as above; its plots drawn for the runs it has). ``cache_dir`` moves
the shared work's cache (default ``out_dir/cache/``): slices given one folder on a shared
filesystem compute each piece of it once, or, when two start together, once each (every
cache file is written atomically, so a reader never sees a partial one).
`merge_ablations(out_dir, dirs)` joins the slices' ``results.jsonl`` in the unsharded
order, refusing slices of different ablations, writes an ``out_dir`` that reads as the
unsharded ablation (its ``ablate.json``, ``results.jsonl``, ``runs/<id>`` linked to the
slices' run folders) and redraws the plots.

- `parse_sweeps(texts)`: ``--sweep section.key=v1,v2`` flags to a sweeps table.
- `parse_shard(text)`: ``--shard I/N`` to ``(i, n)``.
- `run_id(params)`: the folder name of one combination (readable keys, plus a hash).
- `sweep_run_ids(sweeps, shard)`: the run ids of a sweep, or of one slice, in run order.
- `read_results(path)`: the finished runs of a ``results.jsonl``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import sys
import tomllib
from pathlib import Path

from tqdm.auto import tqdm

from shfit.app.cache import to_json
from shfit.app.config import (
    Config,
    ConfigError,
    config_from_dict,
    config_to_dict,
    split_key,
    sweep_product,
)
from shfit.app.plots import ablation_plots
from shfit.app.run import FITTED, ExperimentError, run_experiment
from shfit.io.volumes import atomic_write

__all__ = ["parse_sweeps", "parse_shard", "run_id", "sweep_run_ids", "read_results",
           "run_ablation", "merge_ablations"]

#: Longest readable part of a run id (the hash keeps ids unique past it).
RUN_ID_READABLE_CHARS = 80


def parse_sweeps(texts) -> dict[str, list]:
    """``["sampling.count=100,200", "fit.degree=1,3"]`` to ``{"sampling.count": [100, 200],
    ...}``; each value is parsed as TOML (numbers, strings, booleans), else kept as text."""
    sweeps = {}
    for text in texts:
        if "=" not in text:
            raise ConfigError(f"--sweep {text!r}: expected section.key=v1,v2,...")
        key, raw = text.split("=", 1)
        key = key.strip()
        split_key(key, f"--sweep {text!r}")
        vals = []
        for tok in raw.split(","):
            tok = tok.strip()
            if not tok:
                raise ConfigError(f"--sweep {text!r}: empty value")
            try:
                vals.append(tomllib.loads(f"v = {tok}")["v"])
            except tomllib.TOMLDecodeError:
                vals.append(tok)
        sweeps[key] = vals
    return sweeps


def _check_shard(shard, text: str) -> tuple[int, int]:
    """``shard`` as ``(i, n)``, else a `ConfigError` naming ``text``."""
    i, n = shard
    if n < 1:
        raise ConfigError(f"--shard {text!r}: N (the number of slices) must be at least 1")
    if not 1 <= i <= n:
        raise ConfigError(f"--shard {text!r}: I must be between 1 and N={n}"
                          " (I counts from 1)")
    return int(i), int(n)


def parse_shard(text: str) -> tuple[int, int]:
    """``"2/5"`` to ``(2, 5)``: the 2nd of 5 interleaved slices of a sweep (I from 1)."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if m is None:
        raise ConfigError(f"--shard {text!r}: expected I/N, two whole numbers with"
                          " 1 <= I <= N (the I-th of N slices)")
    return _check_shard((int(m[1]), int(m[2])), text)


def run_id(params: dict) -> str:
    """``"count=100_degree=3_<hash>"`` for ``{"sampling.count": 100, "fit.degree": 3}``."""
    parts = [f"{k.split('.')[-1]}={v}" for k, v in params.items()]
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]
    safe = "_".join(parts).replace("/", "-").replace(" ", "")
    return (safe[:RUN_ID_READABLE_CHARS] + "_" + h) if safe else h


def _slice(items: list, shard: tuple[int, int] | None) -> list:
    """The ``shard=(i, n)`` slice of ``items`` (``items[i-1::n]``); all for None."""
    return items if shard is None else items[shard[0] - 1::shard[1]]


def sweep_run_ids(sweeps: dict[str, list], shard: tuple[int, int] | None = None) -> list[str]:
    """The run ids of the product of ``sweeps`` in the order they run, or those of the
    ``shard=(i, n)`` slice (the i-th of n interleaved slices, i from 1)."""
    if shard is not None:
        shard = _check_shard(shard, f"{shard[0]}/{shard[1]}")
    return _slice([run_id(p) for p in sweep_product(sweeps)], shard)


def read_results(path) -> list[dict]:
    """The finished runs in a ``results.jsonl`` (a torn last line is ignored)."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _check_plan(out: Path, plan_text: str) -> None:
    """Refuse a folder that holds another ablation (or anything else)."""
    plan = out / "ablate.json"
    if not out.exists():
        return
    if plan.is_file():
        if json.loads(plan.read_text()) != json.loads(plan_text):
            raise ExperimentError(f"--out {out}: holds another ablation (its ablate.json"
                                  " differs); choose another folder or remove it")
    elif any(p for p in out.iterdir() if not p.name.startswith(".")):
        raise ExperimentError(f"--out {out}: folder is not empty and holds no shfit"
                              " ablation; choose another folder")


def _run_configs(cfg: Config, combos: list[dict]) -> list[Config]:
    """One validated config per combination (all before any run starts)."""
    configs = []
    for params in combos:
        doc = config_to_dict(cfg)
        doc.pop("ablate")
        for k, v in params.items():
            sec, key = k.split(".")
            doc[sec][key] = v
        configs.append(config_from_dict(doc, source=f"{cfg.source} ({run_id(params)})",
                                        base_dir=cfg.base_dir))
    return configs


def _append_line(results_path: Path, line: str) -> None:
    """Rewrite ``results.jsonl`` atomically with ``line`` appended (a torn last line,
    from a kill during an older non-atomic write, is dropped)."""
    previous = results_path.read_text() if results_path.is_file() else ""
    if previous and not previous.endswith("\n"):
        previous = "\n".join(previous.splitlines()[:-1]) + "\n" if "\n" in previous else ""
    atomic_write(results_path, previous + line + "\n")


def _describe(rid: str, metrics: dict) -> str:
    fm = {k: v for k, v in metrics["methods"].items() if k in FITTED}
    desc = ", ".join(f"{k}: field {v['field_rel_rms']:.3g} FLIP {v['image']['flip']:.3g}"
                     for k, v in fm.items())
    return f"{rid}: {desc}"


def _plan_text(cfg: Config, sweeps: dict[str, list], shard) -> str:
    """``ablate.json``: the base config, the sweeps and (for a slice) the shard."""
    base_doc = config_to_dict(cfg)
    base_doc["ablate"] = {"sweep": sweeps}
    plan = {"base": base_doc, "sweeps": sweeps}
    if shard is not None:
        plan["shard"] = list(shard)
    return to_json(plan)


def run_ablation(cfg: Config, sweeps: dict[str, list], out_dir, *,
                 shard: tuple[int, int] | None = None, cache_dir=None,
                 progress: bool = False, echo: bool = False, plots: bool = True) -> list[dict]:
    """Run the product of ``sweeps`` over ``cfg`` (or its ``shard=(i, n)`` slice, with the
    shared work cached in ``cache_dir``, default ``out_dir/cache``); resumable (see the
    module docstring)."""
    if not sweeps:
        raise ConfigError(f"{cfg.source}: nothing to sweep; give --sweep section.key=v1,v2"
                          " or an [ablate] sweep table in the config")
    if shard is not None:
        shard = _check_shard(shard, f"{shard[0]}/{shard[1]}")
    out = Path(out_dir)
    plan_text = _plan_text(cfg, sweeps, shard)
    _check_plan(out, plan_text)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "ablate.json", plan_text)
    combos = sweep_product(sweeps)
    configs = _run_configs(cfg, combos)
    combos, configs = _slice(combos, shard), _slice(configs, shard)
    cache = out / "cache" if cache_dir is None else Path(cache_dir)
    results_path = out / "results.jsonl"
    done = {r["run_id"] for r in read_results(results_path)}
    bar = tqdm(total=len(combos), disable=not progress, file=sys.stderr,
               desc="ablation" if shard is None else f"ablation {shard[0]}/{shard[1]}",
               initial=sum(run_id(p) in done for p in combos))
    try:
        for params, rcfg in zip(combos, configs, strict=True):
            rid = run_id(params)
            if rid in done:
                continue
            m = run_experiment(rcfg, out / "runs" / rid, progress=False,
                               cache_dir=cache, viewer=False)
            _append_line(results_path, to_json({"run_id": rid, "params": params,
                                                "metrics": m}, indent=None, sort_keys=True))
            done.add(rid)
            bar.update(1)
            if echo:
                tqdm.write(_describe(rid, m), file=sys.stderr)
    finally:
        bar.close()
    rows = read_results(results_path)
    if plots:
        ablation_plots(rows, out / "plots", runs_dir=out / "runs")
    if echo:
        print(f"{len(rows)} runs in {results_path}; plots in {out / 'plots'}")
    return rows


# --------------------------------------------------------------------------------------
# Merging slices


def _read_plan(d: Path) -> dict:
    """A slice folder's ``ablate.json``, else a `ConfigError` naming the folder."""
    try:
        return json.loads((d / "ablate.json").read_text())
    except (OSError, json.JSONDecodeError):
        raise ConfigError(f"--merge {d}: no readable ablate.json; not a folder written"
                          " by shfit ablate") from None


def _difference(a: dict, b: dict) -> str:
    """What first differs between two plans, as ``"[fit] degree (2 vs 3)"``."""
    if a["sweeps"] != b["sweeps"]:
        for k in sorted(set(a["sweeps"]) | set(b["sweeps"])):
            if a["sweeps"].get(k) != b["sweeps"].get(k):
                return f"sweep {k} ({a['sweeps'].get(k)} vs {b['sweeps'].get(k)})"
    for sec in sorted(set(a["base"]) | set(b["base"])):
        sa, sb = a["base"].get(sec, {}), b["base"].get(sec, {})
        for k in sorted(set(sa) | set(sb)):
            if sa.get(k) != sb.get(k):
                return f"[{sec}] {k} ({sa.get(k)!r} vs {sb.get(k)!r})"
    return "plan"


def _unsharded(plan: dict) -> dict:
    return {k: v for k, v in plan.items() if k != "shard"}


def _check_plans(dirs: list[Path]) -> list[dict]:
    """The slices' plans, else a `ConfigError` naming the first folder that belongs to
    another ablation (another config or sweep) and what differs."""
    plans = [_read_plan(d) for d in dirs]
    first = _unsharded(plans[0])
    for d, plan in zip(dirs[1:], plans[1:], strict=True):
        if _unsharded(plan) != first:
            raise ConfigError(f"--merge {d}: a slice of another ablation than {dirs[0]}"
                              f" (its {_difference(_unsharded(plan), first)} differs)")
    return plans


def _merged_rows(dirs: list[Path], plans: list[dict], ids: list[str]
                 ) -> tuple[list[dict], dict[str, Path]]:
    """Every slice's finished runs, once each, in the unsharded order ``ids``, and the
    folder each came from."""
    found: dict[str, tuple[dict, Path]] = {}
    known = set(ids)
    for d, plan in zip(dirs, plans, strict=True):
        rows = read_results(d / "results.jsonl")
        if not rows and _slice(ids, tuple(plan.get("shard", (1, 1)))):
            raise ConfigError(f"--merge {d}: no finished runs in {d / 'results.jsonl'}")
        for row in rows:
            rid = row["run_id"]
            if rid not in known:
                raise ConfigError(f"--merge {d}: run {rid} is not in the sweep")
            if rid in found and found[rid][0] != row:
                raise ConfigError(f"--merge {d}: run {rid} is also in {found[rid][1]}"
                                  " with different results")
            found.setdefault(rid, (row, d))
    return ([found[rid][0] for rid in ids if rid in found],
            {rid: d for rid, (_, d) in found.items()})


def _link_runs(out: Path, sources: dict[str, Path]) -> None:
    """``out/runs/<id>`` as a relative link to the slice's run folder, where that exists
    (the gallery draws from it); a real folder there is left as it is."""
    runs = out / "runs"
    for rid, d in sources.items():
        target = d / "runs" / rid
        link = runs / rid
        if not target.is_dir() or (link.exists() and not link.is_symlink()):
            continue
        runs.mkdir(exist_ok=True)
        with contextlib.suppress(OSError):  # no links on this filesystem: no gallery
            if link.is_symlink():
                link.unlink()
            link.symlink_to(os.path.relpath(target.resolve(), runs.resolve()))


def merge_ablations(out_dir, dirs, *, plots: bool = True, echo: bool = False) -> list[dict]:
    """Join the ``results.jsonl`` of an ablation's slices (``dirs``, written by
    `run_ablation` with ``shard``) into ``out_dir`` in the unsharded order, and redraw
    the plots; returns the rows. Slices of different ablations, and a run found twice
    with different results, are refused; missing runs are allowed (with ``echo``, a
    warning counts them): merge again once their slice has run."""
    dirs = [Path(d) for d in dirs]
    out = Path(out_dir)
    if not dirs:
        raise ConfigError(f"--merge {out}: no slice folders to merge; give them after OUT")
    plans = _check_plans(dirs)
    plan = _unsharded(plans[0])
    ids = sweep_run_ids(plan["sweeps"])
    rows, sources = _merged_rows(dirs, plans, ids)
    plan_text = to_json(plan)
    _check_plan(out, plan_text)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "ablate.json", plan_text)
    atomic_write(out / "results.jsonl", "".join(
        to_json(r, indent=None, sort_keys=True) + "\n" for r in rows))
    _link_runs(out, sources)
    if plots:
        ablation_plots(rows, out / "plots", runs_dir=out / "runs")
    if echo:
        if len(rows) < len(ids):
            print(f"shfit: warning: {len(ids) - len(rows)} of the sweep's {len(ids)} runs"
                  " are missing from the slices; merge again once they have run",
                  file=sys.stderr)
        print(f"{len(rows)} runs from {len(dirs)} slices in {out / 'results.jsonl'};"
              f" plots in {out / 'plots'}")
    return rows
