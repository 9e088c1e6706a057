"""Tests for `shfit.app.plots`, through its public functions: `pareto_front` against a
brute-force front, and `gallery` / `ablation_plots` writing real PNG files from a tiny
fixture (read back: decodable, non-blank, the input renders visible in the gallery)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from shfit.app.plots import ablation_plots, gallery, pareto_front

#: A figure smaller than this (pixels a side) would be an empty or failed savefig; the
#: smallest figure here is a one-row gallery, 6 x 3 inches at 110 dpi (about 600 x 300
#: after ``bbox_inches="tight"`` trims the margins).
MIN_FIGURE_SIDE = 150

#: Distinct pure colours, one per method image, so the gallery can be checked for each.
COLOURS = {
    "reference": (255, 0, 0),
    "exact_sh": (0, 200, 0),
    "dense": (0, 0, 255),
    "global": (255, 200, 0),
    "global_flip": (200, 0, 200),
}

#: A pure-colour input image (16 x 16) shown with ``interpolation="nearest"`` fills its
#: axes, about 220 x 220 output pixels (measured: 48 841 in each gallery panel); asking
#: for 10 000 exact matches rules out stray anti-aliased pixels of another colour while
#: leaving room for a different layout.
MIN_COLOUR_PIXELS = 10_000


# ---------------------------------------------------------------------------------------
# pareto_front
# ---------------------------------------------------------------------------------------


def _brute_front(x, y) -> list[int]:
    """Non-dominated points (no other point is <= in both and < in one), exact
    duplicates counted once (the lowest index), ordered by x."""
    n = len(x)
    keep = []
    for i in range(n):
        dominated = any(
            (x[j] <= x[i] and y[j] <= y[i] and (x[j] < x[i] or y[j] < y[i]))
            or (x[j] == x[i] and y[j] == y[i] and j < i)
            for j in range(n) if j != i
        )
        if not dominated:
            keep.append(i)
    return sorted(keep, key=lambda i: (x[i], y[i]))


@pytest.mark.parametrize("n", [0, 1, 2, 7, 40])
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("ties", [False, True], ids=["continuous", "integer-ties"])
def test_pareto_front_matches_brute_force(n, seed, ties):
    rng = np.random.default_rng(seed)
    if ties:  # few distinct values: equal x, equal y and exact duplicates all occur
        x, y = rng.integers(0, 5, n).astype(float), rng.integers(0, 5, n).astype(float)
    else:
        x, y = rng.lognormal(size=n), rng.lognormal(size=n)
    front = pareto_front(x, y)
    assert front == _brute_front(x, y)
    assert all(isinstance(i, int) for i in front)
    # along the front x increases and y strictly decreases
    assert np.all(np.diff(x[front]) >= 0) and np.all(np.diff(y[front]) < 0)


def test_pareto_front_takes_lists():
    assert pareto_front([3, 1, 2, 4], [1, 3, 2, 0.5]) == [1, 2, 0, 3]
    assert pareto_front([1, 2, 3], [1, 2, 3]) == [0]


# ---------------------------------------------------------------------------------------
# gallery / ablation_plots
# ---------------------------------------------------------------------------------------


def _write_png(path: Path, rgb, size=16):
    Image.fromarray(np.full((size, size, 3), rgb, np.uint8), mode="RGB").save(path)


def _images_dir(path: Path, colours=COLOURS) -> Path:
    path.mkdir(parents=True)
    for name, rgb in colours.items():
        _write_png(path / f"{name}.png", rgb)
    _write_png(path / "gallery.png", (1, 2, 3))  # an old gallery is not a method
    return path


def _read_png(path: Path) -> np.ndarray:
    """The RGB pixels of a PNG, after checking it is a plausible, non-blank figure."""
    with Image.open(path) as im:
        assert im.format == "PNG"
        rgb = np.asarray(im.convert("RGB"))
    h, w, _ = rgb.shape
    assert min(h, w) >= MIN_FIGURE_SIDE, (path, rgb.shape)
    assert rgb.reshape(-1, 3).std(axis=0).max() > 10, f"{path} is blank"
    return rgb


def _count(rgb: np.ndarray, colour) -> int:
    return int(np.all(rgb == np.asarray(colour, np.uint8), axis=-1).sum())


def test_gallery_shows_every_method_and_flip_map(tmp_path):
    images = _images_dir(tmp_path / "images")
    out = tmp_path / "out" / "gallery.png"
    assert gallery(images, out, title="tiny") == out
    rgb = _read_png(out)
    for name, colour in COLOURS.items():
        assert _count(rgb, colour) >= MIN_COLOUR_PIXELS, name
    assert _count(rgb, (1, 2, 3)) == 0  # the old gallery.png was not drawn
    assert sorted(p.name for p in out.parent.iterdir()) == ["gallery.png"]  # no temp file


def test_gallery_rows_per_method(tmp_path):
    one = gallery(_images_dir(tmp_path / "a", {"reference": (255, 0, 0)}), tmp_path / "1.png")
    four = gallery(_images_dir(tmp_path / "b"), tmp_path / "4.png")
    h1, w1, _ = _read_png(one).shape
    h4, w4, _ = _read_png(four).shape
    # one row per method (3 inches each), the same two columns: 4 rows are ~4x as tall
    assert 3.0 < h4 / h1 < 5.0 and abs(w4 - w1) < 0.2 * w1


def test_gallery_of_an_empty_folder_writes_nothing(tmp_path):
    (tmp_path / "images").mkdir()
    assert gallery(tmp_path / "images", tmp_path / "g.png") is None
    assert not (tmp_path / "g.png").exists()


def _method(samples, degree, rel, flip, storage, pre, render):
    return dict(samples=samples, degree=degree, field_rel_rms=rel, image=dict(flip=flip),
                storage_bytes=storage, precompute_s=pre, render_s=render)


def _rows():
    """Two ablation runs (results.jsonl rows) of two fitted models plus the baselines."""
    rows = []
    for rid, samples, scale in (("run-a", 64, 1.0), ("run-b", 256, 0.5)):
        methods = {
            "global": _method(samples, 2, 0.2 * scale, 0.30 * scale, 1e3, 0.5, 0.01),
            "mls": _method(samples, 2, 0.1 * scale, 0.20 * scale, 4e4, 2.0, 0.03),
            "dense": dict(storage_bytes=1e6, precompute_s=0.0, render_s=0.02,
                          image=dict(flip=0.01)),
            "exact_sh": dict(storage_bytes=0, precompute_s=0.0, render_s=0.5,
                             image=dict(flip=0.005)),
            "reference": dict(render_s=5.0, image=None),
        }
        rows.append({"run_id": rid, "params": {"sampling.count": samples},
                     "metrics": {"methods": methods}})
    return rows


PLOTS = ["error_vs_samples.png", "error_vs_degree.png", "speed_vs_error.png"]


def test_ablation_plots_write_the_figures(tmp_path):
    written = ablation_plots(_rows(), tmp_path / "plots")
    assert written == [tmp_path / "plots" / name for name in PLOTS]
    for path in written:
        _read_png(path)
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == sorted(PLOTS)


def test_ablation_gallery_is_the_best_fitted_run(tmp_path):
    runs = tmp_path / "runs"
    # run-b has the lower fitted FLIP (0.10 against 0.20): its renders are in the gallery
    _images_dir(runs / "run-a" / "images", {"reference": (255, 0, 0), "global": (0, 0, 255)})
    _images_dir(runs / "run-b" / "images", {"reference": (255, 0, 0), "global": (0, 200, 0)})
    written = ablation_plots(_rows(), tmp_path / "plots", runs_dir=runs)
    assert written == [tmp_path / "plots" / n for n in [*PLOTS, "gallery.png"]]
    rgb = _read_png(tmp_path / "plots" / "gallery.png")
    assert _count(rgb, (0, 200, 0)) >= MIN_COLOUR_PIXELS
    assert _count(rgb, (0, 0, 255)) == 0


# ---------------------------------------------------------------------------------------
# layout: the gallery at the run's resolution, the ablation figures readable
# ---------------------------------------------------------------------------------------


def _two_tone(path: Path, a, b, h=20, w=28):
    img = np.empty((h, w, 3), np.uint8)
    img[:, : w // 2] = a
    img[:, w // 2:] = b
    Image.fromarray(img, mode="RGB").save(path)


def test_gallery_at_the_run_resolution(tmp_path):
    """Each render and FLIP map appears whole, scaled by one integer factor (pixels
    repeated, nothing drawn over them); no blank band; the reference row's error cell
    holds the FLIP colour scale; the figures column has text in every row."""
    from matplotlib import colormaps

    from shfit.app.plots import GALLERY_TARGET_PX

    d = tmp_path / "images"
    d.mkdir()
    tones = {"reference": ((250, 0, 0), (0, 250, 0)), "dense": ((0, 0, 250), (250, 250, 0)),
             "dense_flip": ((0, 250, 250), (250, 0, 250)),
             "global": ((120, 0, 0), (0, 120, 0)), "global_flip": ((0, 0, 120), (120, 120, 0))}
    for name, (a, b) in tones.items():
        _two_tone(d / f"{name}.png", a, b)
    methods = {"reference": {"render_s": 2.0, "storage_bytes": 1000},
               "dense": {"storage_bytes": 2_000_000, "precompute_s": 0.2, "render_s": 0.05,
                         "image": {"flip": 0.0123, "psnr_db": 40.0}},
               "global": {"storage_bytes": 1300, "precompute_s": 0.3, "render_s": 0.01,
                          "model": "global", "degree": 3, "samples": 600,
                          "image": {"flip": 0.0687, "psnr_db": 29.5}}}
    out = gallery(d, tmp_path / "g.png", title="a tiny run", methods=methods)
    rgb = _read_png(out)
    s = GALLERY_TARGET_PX // 28
    for name, (a, b) in tones.items():
        assert _count(rgb, a) == _count(rgb, b) == 20 * 14 * s * s, name
    white = np.all(rgb == 255, axis=(1, 2))
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, white.astype(int), 0])))[::2]
    assert runs.size == 0 or runs.max() <= 16, "a blank band across the gallery"
    bar = (colormaps["magma"](np.linspace(0, 1, 256))[:, :3] * 255 + 0.5).astype(np.uint8)
    ref_rows = rgb[: rgb.shape[0] // 3]
    assert np.isin(ref_rows.reshape(-1, 3) @ [65536, 256, 1],
                   bar.astype(np.int64) @ [65536, 256, 1]).sum() > 20 * s * 5
    assert rgb.shape[1] > 2 * 28 * s + 150  # a figures column beside the two images


def _drawn_texts(fig):
    """(text, window box) of every text a reader sees: tick labels of the ticks in
    view, axis labels, titles, legend entries, annotations."""
    import matplotlib

    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    ticks, out = set(), []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                for lab in (tick.label1, tick.label2):
                    ticks.add(id(lab))
                    loc = tick.get_loc()
                    if lab.get_visible() and lab.get_text().strip() and loc is not None \
                            and lo <= loc <= hi:
                        out.append((lab, ax, lab.get_window_extent(r)))
    for t in fig.findobj(matplotlib.text.Text):
        if id(t) not in ticks and t.get_visible() and t.get_text().strip():
            out.append((t, t.axes, t.get_window_extent(r)))
    return out


def _collisions(fig):
    """Pairs of texts that overlap, and texts that run into an axes not their own."""
    texts = _drawn_texts(fig)
    bad = [(a[0].get_text(), b[0].get_text()) for i, a in enumerate(texts)
           for b in texts[i + 1:] if a[2].overlaps(b[2])]
    for t, owner, box in texts:
        for ax in fig.axes:
            if ax is not owner and box.overlaps(ax.bbox):
                bad.append((t.get_text(), f"axes {fig.axes.index(ax)}"))
    return bad


def _ablation_rows():
    """Nine runs: 3 sample counts x 3 global degrees, the local model at its fixed
    degree, two dense resolutions and exact SH."""
    rows = []
    for i, (n, deg) in enumerate((n, d) for n in (100, 200, 400) for d in (1, 2, 3)):
        res = 12 if i % 2 else 24
        methods = {
            "global": _method(n, deg, 1.5 / deg * (1 + 0.1 * i), 0.07 / deg ** 0.3, 300 * deg,
                              0.05 * n / 100, 0.015),
            "local": _method(n, 2, 0.7 + 0.01 * i, 0.065 * (100 / n) ** 0.4, 2.5e5,
                             0.2 * n / 100, 0.12),
            "dense": dict(storage_bytes=8 * 16 * res ** 3, precompute_s=0.01 * res,
                          render_s=0.02 + 0.001 * res, resolution=[res] * 3,
                          image=dict(flip=0.3 / res)),
            "exact_sh": dict(storage_bytes=131072, precompute_s=0.0, render_s=1.3,
                             image=dict(flip=0.0086)),
        }
        rows.append({"run_id": f"run-{i}", "params": {"sampling.count": n, "fit.degree": deg,
                                                      "dense.resolution": res},
                     "metrics": {"methods": methods}})
    return rows


def test_ablation_figures_have_no_colliding_text(tmp_path, monkeypatch):
    import shfit.app.plots as plots

    figs = []  # kept open (the real _save closes them), checked as drawn
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig))
    ablation_plots(_ablation_rows(), tmp_path / "plots")
    assert len(figs) == 3
    for fig in figs:
        assert _collisions(fig) == [], fig.texts[0].get_text()


def test_degree_plot_says_which_model_ignores_the_sweep(tmp_path, monkeypatch):
    import shfit.app.plots as plots

    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig))
    ablation_plots(_ablation_rows(), tmp_path / "plots")
    deg = figs[1]
    text = " ".join(t.get_text() for t in deg.findobj(__import__("matplotlib").text.Text))
    assert "local: degree fixed at 2 (fit.local_degree not swept)" in text
    labels = [t.get_text() for leg in deg.legends for t in leg.get_texts()]
    assert labels and all(lab.startswith("global") for lab in labels)


def test_speed_plot_draws_dense_front_and_exact_floor(tmp_path, monkeypatch):
    import shfit.app.plots as plots

    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig))
    ablation_plots(_ablation_rows(), tmp_path / "plots")
    speed = figs[2]
    labels = [t.get_text() for leg in speed.legends for t in leg.get_texts()]
    assert "dense front (over its resolution)" in labels
    assert "exact SH: the SH truncation floor" in labels
    for ax in speed.axes:
        floor = [ln for ln in ax.get_lines() if ln.get_label().startswith("exact SH")]
        assert floor and np.allclose(floor[0].get_ydata(), 0.0086)
