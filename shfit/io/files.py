"""The base every reader and writer shares: the error type and atomic writes.

`ShfitIOError` is the one exception a file format raises for a file it cannot read or
write; its message names the file and the cause (the CLI prints it as one line and exits
2). `atomic_path` / `atomic_write` write a temporary file in the destination directory and
`os.replace` it into place, so a crash never leaves a half-written file under the final
name. The file that lands has the mode a plain ``open(path, "w")`` would give it: the
mode of the file it replaces, or for a new file ``0o666`` less the process's umask (the
temporary file's private ``0o600`` never reaches the final name).

Both are public as ``shfit.io.ShfitIOError``, ``shfit.io.atomic_path`` and
``shfit.io.atomic_write``; they live here, below every format module (`shfit.io.vol`,
`shfit.io.vdb`, `shfit.io.images`, and `shfit.io.volumes` above them), so the formats
can use them without an import cycle.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["ShfitIOError", "atomic_path", "atomic_write"]


class ShfitIOError(ValueError):
    """A file could not be read or written; the message names the file and the cause."""


def _umask() -> int:
    """The process's file-mode creation mask, read without changing it where the system
    says it (Linux ``/proc``), else by setting and restoring it."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _final_mode(path: Path) -> int:
    """The mode ``open(path, "w")`` leaves: an existing file's own, else 0o666 & ~umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, parents: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block succeeds, move it onto ``path``.

    The temporary file lives in the destination directory (so `os.replace` is atomic) and
    keeps ``path``'s suffix (so writers that look at the extension still work). On any
    exception it is deleted and ``path`` is left untouched. The final file gets the mode
    of the file it replaces, or ``0o666`` less the umask (module docstring).

    Args:
        path: the final file name.
        parents: create missing parent directories first; by default a missing directory
            is an error.

    Raises:
        ShfitIOError: the destination directory does not exist (and ``parents`` is false).
    """
    path = Path(path)
    if parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    if not path.parent.is_dir():
        raise ShfitIOError(f"{path}: cannot write, directory {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _final_mode(path))  # mkstemp's file is 0o600, private to its owner
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | os.PathLike, data: str | bytes, *, parents: bool = True) -> None:
    """Write ``data`` (``str`` as UTF-8, or ``bytes``) to ``path`` atomically.

    Temporary file beside ``path``, then `os.replace` (see `atomic_path`). Unlike
    `atomic_path`, missing parent directories are created by default (``parents=True``),
    as every caller writing run outputs wants; pass ``parents=False`` to make a missing
    directory an error.

    Raises:
        ShfitIOError: the destination directory does not exist and ``parents`` is false.
        TypeError: ``data`` is neither ``str`` nor ``bytes``.
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    elif not isinstance(data, bytes):
        raise TypeError(f"{path}: atomic_write needs data: str | bytes, got {type(data).__name__}")
    with atomic_path(path, parents=parents) as tmp:
        tmp.write_bytes(data)
