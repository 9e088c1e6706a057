"""The ``shfit`` command.

``shfit run CONFIG [--out DIR] [--set section.key=value ...]``
    One experiment: ``DIR/metrics.json``, ``DIR/config.toml`` (resolved),
    ``DIR/images/<method>.exr`` and ``.png`` (plus ``<method>_flip.png`` error maps), and
    a summary table on stdout, then the wall time and the run's peak resident memory.
    A run whose estimated peak memory (`shfit.app.estimate`) exceeds the memory
    available, or ``[run] max_memory_gb``, is refused before its work (exit 2, one line
    naming the estimate, the limit and the keys that lower it).
``shfit ablate CONFIG [--sweep section.key=v1,v2,... ...] [--out DIR] [--set ...]``
    The product of the sweeps (from the flags, else the config's ``[ablate] sweep``
    table), one ``DIR/results.jsonl`` line per finished run, resumable; then plots in
    ``DIR/plots/``. ``--shard I/N`` runs only the I-th of N interleaved slices (I from 1;
    default ``DIR`` ``runs/<config>_ablate_<I>of<N>``), ``--cache DIR`` puts the work
    the slices share (default ``DIR/cache``) in a folder they can all reach.
``shfit ablate --merge OUT DIR...``
    Join the slices' ``results.jsonl`` into ``OUT`` in the unsharded order (refusing
    slices of different ablations), then redraw the plots (`shfit.app.ablation`).

``shfit view RUN_DIR [--out FILE.html] [--method NAME]``
    The run's relighting page (`shfit.app.viewer.write_viewer`): one self-contained HTML
    file (WebGL2, opens from disk), default ``RUN_DIR/images/viewer.html``.
``shfit info FILE``
    A volume file's grids, shape, box, value range and non-zero fraction
    (`shfit.io.info`; OpenVDB, ``.vol``, ``.npy``, ``.npz``).
``shfit invert CONFIG [--out DIR] [--set section.key=value ...]``
    Recover the light (``what = "light"``) or the density (``"density"``) from the
    config's ``[inverse] target`` images (`shfit.app.invert`): ``light_sh.json`` and
    ``light.exr``, or ``density.npz`` / ``.vol`` and ``loss.png``; before/after renders
    in ``DIR/images/``; resumable from ``DIR/checkpoint.npz``.

Exit status: 0 on success, 2 on bad input (one line on stderr, no traceback), 1 on an
internal error (set ``SHFIT_DEBUG=1`` for the traceback). Bad input is what the
package raises for it: `shfit.app.config.ConfigError`, `shfit.app.run.ExperimentError`,
`shfit.io.volumes.ShfitIOError`, and a file that cannot be opened (``FileNotFoundError``,
``PermissionError``, ...); any other exception, a ``ValueError`` deep inside a run
included, is an internal error.

``run``, ``ablate`` and ``invert`` keep JAX's compiled programs in a persistent cache
(`shfit.app.jaxcache`: ``~/.cache/shfit/jax`` by default, ``SHFIT_JAX_CACHE=DIR`` moves
it, ``SHFIT_JAX_CACHE=""`` turns it off), so a second run skips most compilation.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

from shfit import __version__
from shfit.app.ablation import merge_ablations, parse_shard, parse_sweeps, run_ablation
from shfit.app.config import ConfigError, load_config
from shfit.app.jaxcache import enable_compilation_cache
from shfit.app.run import ExperimentError, run_experiment
from shfit.app.viewer import ViewerError, write_viewer
from shfit.io.info import format_info, volume_info
from shfit.io.volumes import ShfitIOError

__all__ = ["main", "build_parser"]

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (its default prints usage, also status 2)."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"shfit: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="shfit", description=(
        "Scattered spherical-harmonic approximation for environment-lit volumes: "
        "run experiments and ablations from TOML configs."))
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    r = sub.add_parser("run", help="run one experiment from a config file")
    r.add_argument("config", help="TOML config (e.g. configs/default.toml)")
    r.add_argument("--out", default=None,
                   help="output folder (default: runs/<config name>)")
    r.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a config key (repeatable)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")

    a = sub.add_parser("ablate", help="run the product of parameter sweeps, resumably")
    a.add_argument("config", nargs="?", default=None,
                   help="TOML config (none with --merge)")
    a.add_argument("--sweep", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                   help="a swept key and its values (repeatable; the product is run)")
    a.add_argument("--out", default=None, help="output folder (default: runs/<config>_ablate)")
    a.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a config key (repeatable)")
    a.add_argument("--quiet", action="store_true", help="no progress bars")
    a.add_argument("--shard", default=None, metavar="I/N",
                   help="run only the I-th of N interleaved slices of the sweep (I from 1)")
    a.add_argument("--cache", default=None, metavar="DIR",
                   help="cache of the work that no swept key changes, shareable by the"
                        " slices (default: OUT/cache)")
    a.add_argument("--merge", nargs="+", default=None, metavar=("OUT", "DIR"),
                   help="join the results.jsonl of the slice folders DIR... into OUT and"
                        " redraw the plots (no CONFIG)")
    inv = sub.add_parser("invert", help="recover the light or the density from target images")
    inv.add_argument("config", help="TOML config with an [inverse] section")
    inv.add_argument("--out", default=None, help="output folder (default: runs/<config>_invert)")
    inv.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="SECTION.KEY=VALUE", help="override a config key (repeatable)")
    v = sub.add_parser("view", help="write a run's relighting page (one HTML file, WebGL2)")
    v.add_argument("run_dir", help="a run folder written by shfit run")
    v.add_argument("--out", default=None,
                   help="the page to write (default: RUN_DIR/images/viewer.html)")
    v.add_argument("--method", default=None,
                   help="only this method and the reference (default: every method, the"
                        " best fitted one shown first)")

    i = sub.add_parser("info", help="describe a volume file (grids, shape, box, values)")
    i.add_argument("file", help="a .vdb, .vol, .npy or .npz volume")
    return p


def _default_out(config: str, suffix: str = "") -> str:
    stem = os.path.splitext(os.path.basename(config))[0]
    return os.path.join("runs", stem + suffix)


#: The exceptions that mean bad input (exit 2); anything else is internal (exit 1).
BAD_INPUT = (ConfigError, ExperimentError, ShfitIOError, ViewerError, FileNotFoundError,
             IsADirectoryError, NotADirectoryError, PermissionError)


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    text = msg[0] if msg else type(e).__name__
    if isinstance(e, OSError) and e.filename and str(e.filename) not in text:
        text = f"{e.filename}: {text}"
    return text


def _ablate(parser: argparse.ArgumentParser, args) -> None:
    """``shfit ablate``: a sweep or one slice of it, or ``--merge OUT DIR...``."""
    if args.merge is not None:
        given = [name for name, v in (("CONFIG", args.config), ("--sweep", args.sweep),
                                      ("--set", args.overrides), ("--out", args.out),
                                      ("--shard", args.shard), ("--cache", args.cache)) if v]
        if given:
            parser.error(f"ablate --merge OUT DIR... takes no {', '.join(given)}")
        merge_ablations(args.merge[0], args.merge[1:], echo=True)
        return
    if args.config is None:
        parser.error("the following arguments are required: config")
    shard = None if args.shard is None else parse_shard(args.shard)
    cfg = load_config(args.config, args.overrides)
    sweeps = parse_sweeps(args.sweep) if args.sweep else dict(cfg.ablate.sweep)
    suffix = "_ablate" if shard is None else f"_ablate_{shard[0]}of{shard[1]}"
    out = args.out or _default_out(args.config, suffix)
    run_ablation(cfg, sweeps, out, shard=shard, cache_dir=args.cache,
                 progress=not args.quiet, echo=True)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        print(f"shfit {__version__}")
        return EXIT_OK
    if args.command is None:
        parser.print_help()
        return EXIT_OK
    if args.command in ("run", "invert", "ablate"):
        enable_compilation_cache()  # docs/design.md; SHFIT_JAX_CACHE="" turns it off
    try:
        if args.command == "run":
            cfg = load_config(args.config, args.overrides)
            out = args.out or _default_out(args.config)
            run_experiment(cfg, out, progress=not args.quiet, echo=True)
        elif args.command == "invert":
            from shfit.app.invert import run_invert  # imports the inverse stack only when asked

            cfg = load_config(args.config, args.overrides)
            run_invert(cfg, args.out or _default_out(args.config, "_invert"), echo=True)
        elif args.command == "ablate":
            _ablate(parser, args)
        elif args.command == "view":
            print(f"wrote {write_viewer(args.run_dir, args.out, args.method)}")
        elif args.command == "info":
            print(format_info(volume_info(args.file)))
        return EXIT_OK
    except KeyboardInterrupt:
        print("shfit: interrupted", file=sys.stderr)
        return 130
    except BAD_INPUT as e:
        if os.environ.get("SHFIT_DEBUG"):
            traceback.print_exc()
        print(f"shfit: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as e:  # noqa: BLE001 - the last line of defence
        if os.environ.get("SHFIT_DEBUG"):
            traceback.print_exc()
        print(f"shfit: internal error: {type(e).__name__}: {_one_line(e)}"
              " (set SHFIT_DEBUG=1 for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
