"""The run's progress bar: one tick per stage, on stderr (`Stages`)."""

from __future__ import annotations

import contextlib
import sys
import warnings

from tqdm.auto import tqdm

__all__ = ["Stages"]


class Stages:
    """A progress bar over a run's stages (tqdm, on stderr; ``enabled`` False: none).

    While it runs, warnings and `note` lines are printed above it with ``tqdm.write``
    (never into the bar's line). Use it as a context manager (or call `close`): on the
    way out, an exception included, the bar is cleared from its line and
    ``warnings.showwarning`` restored, so whatever is printed next (the CLI's one-line
    error) starts at column 0 of a clean line."""

    def __init__(self, names, enabled: bool):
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
        """One stage: the bar shows ``name`` while it runs and ticks when it ends."""
        self.bar.set_description_str(name)
        try:
            yield
        finally:
            self.bar.update(1)

    def close(self):
        """Clear the bar from its line and restore ``warnings.showwarning`` (idempotent)."""
        self.bar.close()
        if self._showwarning is not None:
            warnings.showwarning = self._showwarning
            self._showwarning = None
