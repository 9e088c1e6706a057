"""Ablation sweeps: the product of swept config keys, one experiment each, resumable.

`run_ablation(cfg, sweeps, out_dir)` runs the product of ``sweeps`` (each run in
``out_dir/runs/<id>/``, by `shfit.app.run.run_experiment`), appends one line per
finished run to ``results.jsonl`` (rewritten atomically), skips finished runs when
rerun, and shares the work that does not depend on the swept keys (reference, exact SH,
dense grid, probes) through a `shfit.app.cache.Cache` in ``out_dir/cache/``. Then it draws
the plots (`shfit.app.plots.ablation_plots`).

- `parse_sweeps(texts)`: ``--sweep section.key=v1,v2`` flags to a sweeps table.
- `run_id(params)`: the folder name of one combination (readable keys, plus a hash).
- `read_results(path)`: the finished runs of a ``results.jsonl``.
"""

from __future__ import annotations

import hashlib
import json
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

__all__ = ["parse_sweeps", "run_id", "read_results", "run_ablation"]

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


def run_id(params: dict) -> str:
    """``"count=100_degree=3_<hash>"`` for ``{"sampling.count": 100, "fit.degree": 3}``."""
    parts = [f"{k.split('.')[-1]}={v}" for k, v in params.items()]
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]
    safe = "_".join(parts).replace("/", "-").replace(" ", "")
    return (safe[:RUN_ID_READABLE_CHARS] + "_" + h) if safe else h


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


def run_ablation(cfg: Config, sweeps: dict[str, list], out_dir, *, progress: bool = False,
                 echo: bool = False, plots: bool = True) -> list[dict]:
    """Run the product of ``sweeps`` over ``cfg``; resumable (see the module docstring)."""
    if not sweeps:
        raise ConfigError(f"{cfg.source}: nothing to sweep; give --sweep section.key=v1,v2"
                          " or an [ablate] sweep table in the config")
    out = Path(out_dir)
    base_doc = config_to_dict(cfg)
    base_doc["ablate"] = {"sweep": sweeps}
    plan_text = to_json({"base": base_doc, "sweeps": sweeps})
    _check_plan(out, plan_text)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "ablate.json", plan_text)
    combos = sweep_product(sweeps)
    configs = _run_configs(cfg, combos)
    results_path = out / "results.jsonl"
    done = {r["run_id"] for r in read_results(results_path)}
    bar = tqdm(total=len(combos), disable=not progress, file=sys.stderr, desc="ablation",
               initial=sum(run_id(p) in done for p in combos))
    try:
        for params, rcfg in zip(combos, configs, strict=True):
            rid = run_id(params)
            if rid in done:
                continue
            m = run_experiment(rcfg, out / "runs" / rid, progress=False,
                               cache_dir=out / "cache", viewer=False)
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
