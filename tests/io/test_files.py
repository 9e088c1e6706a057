"""Atomic writes land with the mode a plain ``open(path, "w")`` gives (shfit.io.files):
the replaced file's own mode, or ``0o666`` less the umask for a new file, never the
temporary file's private ``0o600`` (a run's outputs must be readable by a colleague or a
web server when the umask allows it)."""

from __future__ import annotations

import os
import stat

import pytest

from shfit.io import atomic_path, atomic_write


@pytest.fixture
def umask():
    """Set the process umask for one test, restoring it after."""
    saved = os.umask(0o022)
    os.umask(saved)

    def set_mask(mask):
        os.umask(mask)

    yield set_mask
    os.umask(saved)


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask, want", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_new_file_follows_umask(tmp_path, umask, mask, want):
    umask(mask)
    atomic_write(tmp_path / "a.json", "{}")
    with atomic_path(tmp_path / "b.bin") as tmp:
        tmp.write_bytes(b"x")
    assert _mode(tmp_path / "a.json") == want
    assert _mode(tmp_path / "b.bin") == want


def test_replaced_file_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    p = tmp_path / "metrics.json"
    p.write_text("old")
    os.chmod(p, 0o640)
    atomic_write(p, "new")
    assert p.read_text() == "new"
    assert _mode(p) == 0o640
