"""The run's progress bar: one tick per stage, on stderr (`Stages`), and each stage's
wall time and peak resident memory (`Stages.records`, ``metrics.json`` ``stages``)."""

from __future__ import annotations

import contextlib
import sys
import time
import warnings

from tqdm.auto import tqdm

from shfit.app.memory import peak_during, rss_bytes

__all__ = ["Stages"]


class Stages:
    """A progress bar over a run's stages (tqdm, on stderr; ``enabled`` False: none).

    While it runs, warnings and `note` lines are printed above it with ``tqdm.write``
    (never into the bar's line). Use it as a context manager (or call `close`): on the
    way out, an exception included, the bar is cleared from its line and
    ``warnings.showwarning`` restored, so whatever is printed next (the CLI's one-line
    error) starts at column 0 of a clean line.

    Every `stage` is measured, bar or not: ``records[name]`` is ``{"seconds",
    "peak_rss_bytes", "peak_exact", "rss_start_bytes"}`` (wall time; the stage's peak
    RSS by `shfit.app.memory.peak_during`, exact where the kernel's high-water mark could
    be reset; the RSS when it began, so the peak less it is what the stage added), and
    `so_far` gives the open stage's figures until now."""

    def __init__(self, names, enabled: bool):
        self.records: dict[str, dict] = {}
        self._open: tuple[str, float, peak_during, int | None] | None = None
        self.bar = tqdm(total=len(names), disable=not enabled, file=sys.stderr,
                        bar_format="{desc:<32} {bar:20} {n_fmt}/{total_fmt} [{elapsed}]",
                        leave=False)
        self._showwarning = None
        if enabled:
            self._showwarning = warnings.showwarning

            def show(message, category, filename, lineno, file=None, line=None):
                self.note(warnings.formatwarning(message, category, filename, lineno,
                                                 line).rstrip("\n"))

            warnings.showwarning = show

    def __enter__(self) -> Stages:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def note(self, text: str):
        """A line for the terminal: above the bar while it runs, else on stderr."""
        if self.bar.disable:
            print(text, file=sys.stderr)
        else:
            tqdm.write(text, file=sys.stderr)

    @contextlib.contextmanager
    def stage(self, name):
        """One stage: the bar shows ``name`` while it runs and ticks when it ends; its
        time and peak memory go to ``records[name]`` (an error included)."""
        self.bar.set_description_str(name)
        meter = peak_during()
        start = rss_bytes()
        t0 = time.perf_counter()
        peak = meter.__enter__()
        self._open = (name, t0, meter, start)
        try:
            yield
        finally:
            meter.__exit__(None, None, None)
            self._open = None
            self.records[name] = dict(seconds=time.perf_counter() - t0,
                                      peak_rss_bytes=int(peak.bytes),
                                      peak_exact=bool(peak.exact), rss_start_bytes=start)
            self.bar.update(1)

    def so_far(self) -> dict:
        """``records`` with the open stage's figures until now added (its seconds and
        peak so far): what a record written inside a stage can hold."""
        out = dict(self.records)
        if self._open is not None:
            name, t0, meter, start = self._open
            out[name] = dict(seconds=time.perf_counter() - t0,
                             peak_rss_bytes=int(meter.so_far()),
                             peak_exact=bool(meter.peak.exact), rss_start_bytes=start)
        return out

    def close(self):
        """Clear the bar from its line and restore ``warnings.showwarning`` (idempotent)."""
        self.bar.close()
        if self._showwarning is not None:
            warnings.showwarning = self._showwarning
            self._showwarning = None
