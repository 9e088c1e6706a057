"""The targets of issues 7 (`TARGETS`) and 11 (`FIELD_TARGETS`) as measured ratios, and
each weighted fit beside its unweighted twin, for bench_paper and bench_speed_error.

One implementation over one shape, a *fit view* per fitted field and light: a dict
with ``name``, ``model``, ``flip``, ``storage_bytes``, ``precompute_s`` and the
field's equal-error ratios on its script's dense front, ``storage`` (dense / field) and
``precompute`` (field / dense), each ``dict(ratio=..., bracket=...)`` with ``bracket``
one of `_fronts.BRACKETS` (``inside``: interpolated; ``finer``: the field is better
than every grid, the ratio a bound; ``coarser``: no better than the cheapest grid).
Two small adapters map each script's rows onto it: `paper_fits` (bench_paper's rows
by name, its storage front, `_fronts.storage_front_matches`) and `speed_fits`
(bench_speed_error's list of rows, a light each, `_fronts.per_cost_equal_errors`).

`field_targets` is issue 11's rule on those views, `goal` one target's entry and
`weighted_twins` the pairing of weighted and unweighted fits; each script's wording of
its targets is its `Words` (`PAPER_WORDS`, `SPEED_WORDS`), and its issue-7 targets
(`paper_targets`, `speed_targets`) read what that script alone measures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ._fronts import FIELD_TARGETS, TARGETS, _flip
from ._results import ratio

# --------------------------------------------------------------------------------------
# One target, one pairing


def goal(key: str, target: str, op: str, threshold: float, measured, *, pair=None,
         also: bool = True, unit: str = "x") -> dict:
    """A target's entry: ``want`` is ``"<op> <threshold><unit>"`` (``op`` ``">="``,
    ``">"`` or ``"<="``), ``reached`` None without a measurement, else whether
    ``measured`` meets it and ``also`` holds."""
    if measured is None:
        reached = None
    else:
        meets = {">=": measured >= threshold, ">": measured > threshold,
                 "<=": measured <= threshold}[op]
        reached = bool(meets and also)
    return dict(key=key, target=target, want=f"{op} {threshold:g}{unit}",
                measured=measured, pair=pair, reached=reached)


def _bare(entries: list[dict]) -> list[dict]:
    """``entries`` without ``key`` and ``pair`` (bench_speed_error's targets carry
    neither)."""
    return [{k: v for k, v in e.items() if k not in ("key", "pair")} for e in entries]


#: What makes two fits twins (besides their weights): bench_speed_error's rows.
TWIN_KEYS = ("model", "samples", "degree", "strategy", "rank", "grid_nodes")


def weighted_twins(fits: list[dict], keys=TWIN_KEYS) -> list[tuple[dict, dict]]:
    """Each weighted fit (``weights`` not ``"none"``) of ``fits`` beside the first
    unweighted fit that agrees with it on ``keys``: ``[(unweighted, weighted), ...]``
    in the order of the weighted fits; a weighted fit without a twin is left out."""
    out = []
    for w in fits:
        if w.get("weights", "none") == "none":
            continue
        twin = [r for r in fits if r is not w and r.get("weights", "none") == "none"
                and all(r.get(k) == w.get(k) for k in keys)]
        if twin:
            out.append((twin[0], w))
    return out


# --------------------------------------------------------------------------------------
# Issue 11's targets on fit views


@dataclass(frozen=True)
class Words:
    """A script's wording of issue 11's targets: format strings over ``ln`` (the
    light), ``label`` (the field named), ``n_ok``, ``flip_at``, ``flip``, ``none`` and
    ``lower`` (the notes), ``bound`` (the precompute ratio's, by its bracket)."""

    flip_at: str
    storage: str
    lower: str
    precompute: str
    bound: dict = field(default_factory=dict)
    flip_exact: str = ""


PAPER_WORDS = Words(
    flip_at="best field FLIP ({n_ok} fields at <= {flip_at:g})",
    storage="storage: dense at equal FLIP / field (FLIP {flip:.4f}{none}{lower})",
    lower="; finer than every grid: a lower bound",
    precompute="precompute: that field / swept dense at equal FLIP{bound}",
    bound={"inside": "", "finer": " (an upper bound)"},
    flip_exact="best field FLIP / exact-SH FLIP")
SPEED_WORDS = Words(
    flip_at="{ln}: best field FLIP ({label}; {n_ok} fields at <= {flip_at:g})",
    storage="{ln}: storage, dense at equal FLIP / field ({label}, FLIP {flip:.4f}"
            "{none}{lower})",
    lower="; a lower bound: finer than every grid",
    precompute="{ln}: precompute, that field / swept dense at equal FLIP{bound}",
    bound={"inside": "", "coarser": " (a lower bound: coarser than every grid)",
           "finer": " (an upper bound: finer than every grid)"},
    flip_exact="{ln}: best field FLIP / exact-SH FLIP")


def field_targets(fits: list[dict], exact_flip, words: Words, ln: str = "") -> list[dict]:
    """Issue 11's targets (`FIELD_TARGETS`) over the fit views ``fits`` (one light,
    ``ln``): a field at FLIP <= ``flip_at``; the largest storage ratio at equal FLIP
    among the fields at that FLIP the dense front brackets or that are finer than every
    grid (a lower bound), else among the bracketed ones; that field's precompute
    against the swept dense build of equal FLIP (reached only at ``flip_at``, and not
    when the field is coarser than every grid on the precompute front); the best FLIP
    against ``exact_flip`` (left out when None). Nothing without fits."""
    T = FIELD_TARGETS
    if not fits:
        return []
    best = min(fits, key=lambda f: f["flip"])
    ok = [f for f in fits if f["flip"] <= T["flip_at"]]
    out = [goal("flip_at", words.flip_at.format(ln=ln, label=best["name"], n_ok=len(ok),
                                                flip_at=T["flip_at"]),
                "<=", T["flip_at"], best["flip"], pair=best["name"], unit="")]
    inside = [f for f in fits if f["storage"]["bracket"] in ("inside", "finer")]
    pool = [f for f in inside if f["flip"] <= T["flip_at"]] or \
        [f for f in inside if f["storage"]["bracket"] == "inside"]
    if pool:
        out += _storage_and_precompute(max(pool, key=lambda f: f["storage"]["ratio"]),
                                       words, ln)
    if exact_flip is not None:
        out.append(goal("flip_exact", words.flip_exact.format(ln=ln), "<=",
                        T["flip_vs_exact_max"], ratio(best["flip"], exact_flip),
                        pair=best["name"]))
    return out


def _storage_and_precompute(b: dict, words: Words, ln: str) -> list[dict]:
    """The storage and precompute targets of the chosen fit view ``b``."""
    T = FIELD_TARGETS
    at = b["flip"] <= T["flip_at"]
    lower = b["storage"]["bracket"] == "finer"
    text = words.storage.format(ln=ln, label=b["name"], flip=b["flip"],
                                none="" if at else f"; none at <= {T['flip_at']:g}",
                                lower=words.lower if lower else "")
    p = b["precompute"]
    out = [goal("storage", text, ">=", T["storage_ratio"], b["storage"]["ratio"],
                pair=b["name"], also=at),
           goal("precompute", words.precompute.format(ln=ln, bound=words.bound[
               p["bracket"]]), "<=", T["precompute_vs_dense_max"], p["ratio"],
                pair=b["name"], also=at and p["bracket"] != "coarser")]
    for e in out:  # not reached without a ratio
        e["reached"] = bool(e["reached"])
    return out


def render_bare_target(target: str, x_bare, pair=None) -> dict:
    """A Tucker field's render against the bare march (issue 11)."""
    return goal("render_bare", target, "<=", FIELD_TARGETS["render_vs_bare_max"], x_bare,
                pair=pair)


# --------------------------------------------------------------------------------------
# bench_paper: rows by name, one image each, the storage front


def paper_fits(rows: dict, eq: dict) -> list[dict]:
    """bench_paper's fitted rows with a FLIP as fit views, from its equal-FLIP matches
    ``eq`` (`_fronts.storage_front_matches`): bracketed on the storage front, every
    cost interpolated there; finer than every grid, the finest grid's storage and swept
    build (a bound); coarser, no ratio."""
    out = []
    for e in eq["dense_matching_fit"]:  # every fit with a FLIP, in the rows' order
        f, ip = rows[e["fit"]], e["interp"]
        if ip.get("bracketed"):
            d_bytes, d_s, bracket = ip["storage_bytes"], ip["sweep_s"], "inside"
        elif ip.get("side") == "below":  # finer than every grid: a lower bound
            g = rows[ip["front"][-1]]
            d_bytes, d_s, bracket = g["storage_bytes"], g["precompute_s"], "finer"
        else:
            d_bytes = d_s = None
            bracket = "coarser"
        out.append(dict(name=e["fit"], model=f["model"], flip=_flip(f),
                        storage_bytes=f["storage_bytes"], precompute_s=f["precompute_s"],
                        storage=dict(ratio=ratio(d_bytes, f["storage_bytes"]),
                                     bracket=bracket),
                        precompute=dict(ratio=ratio(f["precompute_s"], d_s),
                                        bracket=bracket)))
    return out


def paper_field_targets(rows: dict, eq: dict) -> list[dict]:
    """Issue 11's targets of one bench_paper scene (`field_targets` on `paper_fits`),
    and the fastest Tucker render against the bare march."""
    out = field_targets(paper_fits(rows, eq), _flip(rows["exact_sh"]), PAPER_WORDS)
    if not out:
        return out
    fits = {k: r for k, r in rows.items() if r["kind"] == "fitted" and _flip(r) is not None}
    tk = [k for k, r in fits.items() if r["model"] == "tucker" and r.get("render_vs_bare")]
    if tk:
        k = min(tk, key=lambda k: fits[k]["render_vs_bare"])
        out.append(render_bare_target("render: fastest Tucker field / bare march",
                                      fits[k]["render_vs_bare"], pair=k))
    return out


#: Issue 7's equal-FLIP targets of bench_paper: (ratio key, `TARGETS` key, short key,
#: what it is).
PAPER_EQUAL_FLIP = (
    ("storage_ratio", "storage_ratio", "storage", "storage: dense / fitted at equal FLIP"),
    ("precompute_ratio_naive", "precompute_vs_naive", "precompute_naive",
     "precompute: naive dense / fitted at equal FLIP"),
    ("precompute_ratio_sweep", "precompute_vs_sweep", "precompute_sweep",
     "precompute: swept (best) dense / fitted at equal FLIP"))


def paper_targets(rows: dict, eq: dict) -> list[dict]:
    """Each issue-7 target of one bench_paper scene as a measured ratio: at equal FLIP
    the dense front interpolated to each fit's FLIP (the best fit for the ratio; the
    best discrete match over both definitions beside it, a target reached only by the
    interpolated figure); the fastest fit's render against the baseline grid and the
    bare march; the best FLIP against exact SH's."""
    fits = {k: r for k, r in rows.items() if r["kind"] == "fitted"}
    both = [e for e in eq["fit_matching_dense"] if e.get("fit")] + \
        [e for e in eq["dense_matching_fit"] if e.get("dense")]

    def best(key):
        vals = [(e[key], e) for e in both if e.get(key) is not None]
        return max(vals, key=lambda t: t[0]) if vals else (None, None)

    out = []
    for key, tkey, short, what in PAPER_EQUAL_FLIP:
        v, e = best(key + "_interp")
        dv, de = best(key)
        g = goal(short, what + " (dense front interpolated log-log)", ">=", TARGETS[tkey],
                 v, pair=None if e is None else
                 f"{e['fit']} vs {' / '.join(e['interp']['between'])}")
        out.append(dict(g, discrete=dv, discrete_pair=None if de is None else
                        f"{de.get('fit')} vs {de.get('dense')}"))
    if fits:
        k = min(fits, key=lambda k: fits[k]["render_s"])
        out.append(goal("render_dense", "render: dense trilinear / fitted (baseline grid)",
                        ">=", TARGETS["render_vs_dense"], fits[k]["render_ratio"], pair=k))
        out.append(goal("render_bare", "render: fitted / bare march", "<=",
                        TARGETS["render_vs_bare_max"], fits[k]["render_vs_bare"], pair=k))
        kf = min(fits, key=lambda k: _flip(fits[k]))
        out.append(goal("flip_exact", "image error: best fitted FLIP / exact-SH FLIP", "<=",
                        TARGETS["flip_vs_exact_max"],
                        ratio(_flip(fits[kf]), _flip(rows["exact_sh"])), pair=kf))
    return out


def paper_weight_pairs(rows: dict, eq: dict) -> list[dict]:
    """Each weighted bench_paper fit beside its unweighted twin (`weighted_twins`: same
    model, count, placement, rank): FLIP, field rel RMS, precompute and the
    interpolated equal-FLIP storage ratio of both."""
    interp = {e["fit"]: e.get("storage_ratio_interp") for e in eq["dense_matching_fit"]}
    fits = [dict(r, name=k) for k, r in rows.items() if r["kind"] == "fitted"]
    out = []
    for u, w in weighted_twins(fits, ("model", "samples", "strategy", "rank")):
        out.append(dict(model=w["model"], samples=w["samples"], strategy=w["strategy"],
                        weights=w["weights"], unweighted=u["name"], weighted=w["name"],
                        flip=[_flip(u), _flip(w)],
                        field_rel_rms=[u.get("field_rel_rms"), w.get("field_rel_rms")],
                        precompute_s=[u.get("precompute_s"), w.get("precompute_s")],
                        storage_ratio_interp=[interp.get(u["name"]), interp.get(w["name"])],
                        flip_ratio=ratio(_flip(w), _flip(u))))
    return out


# --------------------------------------------------------------------------------------
# bench_speed_error: a list of rows, an image per light, each cost's own front


def _fits4(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["kind"] == "fitted" and r["bands"] == 4]


def _exact4(rows: list[dict]):
    return next((r for r in rows if r["kind"] == "exact_sh" and r["bands"] == 4), None)


def speed_fits(rows: list[dict], ln: str) -> list[dict]:
    """bench_speed_error's 4-band fits under light ``ln`` as fit views (their
    ``equal_error[ln]``, `_fronts.per_cost_equal_errors`)."""
    return [dict(name=r["label"], model=r["model"], flip=r["image"][ln]["flip"],
                 storage_bytes=r["storage_bytes"], precompute_s=r.get("precompute_s"),
                 storage=r["equal_error"][ln]["storage"],
                 precompute=r["equal_error"][ln]["precompute"]) for r in _fits4(rows)]


def speed_field_targets(res: dict) -> list[dict]:
    """Issue 11's targets of a bench_speed_error result under each light (`field_targets`
    on `speed_fits`, 4 bands), then each Tucker field's render against the bare march
    (the render floor)."""
    rows = res["rows"]
    ex = _exact4(rows)
    out = []
    if not _fits4(rows):
        return out
    for ln in res["lights"]:
        out += field_targets(speed_fits(rows, ln), None if ex is None else
                             ex["image"][ln]["flip"], SPEED_WORDS, ln)
    for k, v in res["render_floor"]["rows"].items():
        if k.startswith("tucker"):
            out.append(render_bare_target(f"render: {k} / bare march "
                                          f"({res['render_floor']['size']}^2)", v["x_bare"]))
    return _bare(out)


def speed_targets(res: dict) -> list[dict]:
    """Issue 7's targets of a bench_speed_error result: the render floor's fastest fit
    against the dense grid and the bare march, the best fit's FLIP against exact SH's
    under each light, and Mitsuba at equal FLIP against the relight and a fresh render
    (reached only when the Mitsuba images timed reach the FLIP)."""
    out = []
    fl = res["render_floor"]["rows"]
    fits = {k: v for k, v in fl.items() if k != "bare_march" and not k.startswith("dense")}
    dense = next((v for k, v in fl.items() if k.startswith("dense")), None)
    if fits and dense:
        k = min(fits, key=lambda k: fits[k]["render_s"])
        out.append(goal("", f"render: dense trilinear / fitted ({k})", ">=",
                        TARGETS["render_vs_dense"], ratio(dense["render_s"],
                                                          fits[k]["render_s"])))
        out.append(goal("", f"render: fitted ({k}) / bare march", "<=",
                        TARGETS["render_vs_bare_max"], fits[k]["x_bare"]))
    ex, fit4 = _exact4(res["rows"]), _fits4(res["rows"])
    if ex and fit4:
        for ln in res["lights"]:
            b = min(fit4, key=lambda r: r["image"][ln]["flip"])
            out.append(goal("", f"image error {ln}: best fit ({b['label']}) FLIP / "
                                "exact-SH FLIP", "<=", TARGETS["flip_vs_exact_max"],
                            ratio(b["image"][ln]["flip"], ex["image"][ln]["flip"])))
    mt = res["relighting"]["mitsuba"]
    if mt.get("available"):
        out.append(goal("", "relight: Mitsuba at equal FLIP / relight", ">=",
                        TARGETS["relight_vs_mitsuba"], mt["mitsuba_over_relight"],
                        also=mt["reached_flip"]))
        out.append(goal("", "new view: Mitsuba at equal FLIP / fresh render", ">", 1,
                        mt["mitsuba_over_fresh"], also=mt["reached_flip"]))
    else:
        out.append(dict(target="relight vs Mitsuba", want=">= 100x", measured=None,
                        reached=None))
    return _bare(out)


def speed_weight_pairs(rows: list[dict], light_names) -> list[dict]:
    """Each weighted 4-band bench_speed_error fit beside its unweighted twin
    (`weighted_twins` on `TWIN_KEYS`): FLIP, storage ratio at equal FLIP and precompute,
    per light."""
    out = []
    for u, w in weighted_twins([r for r in rows if r["bands"] == 4]):
        out.append(dict(unweighted=u["label"], weighted=w["label"], weights=w["weights"],
                        precompute_s=[u["precompute_s"], w["precompute_s"]],
                        flip={ln: [u["image"][ln]["flip"], w["image"][ln]["flip"]]
                              for ln in light_names},
                        storage_ratio={ln: [u["equal_error"][ln]["storage"]["ratio"],
                                            w["equal_error"][ln]["storage"]["ratio"]]
                                       for ln in light_names}))
    return out
