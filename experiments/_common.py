"""The one door to what the benchmarks in ``experiments/`` share (each name re-exported
from the module of its one concept), imported as ``from . import _common as C`` or
``from ._common import name``:

- `_machine`: `machine_facts()` / `finish_facts(facts)` (platform, CPU, memory, versions,
  backend, dtype, git commit and ``dirty``, the command line, load average at the start
  and the end: every results JSON's ``machine`` object), `device_tag`;
- `_results`: `results_path(name, quick)` (``experiments/results/<name>.json``, or
  ``<name>_quick.json`` for a ``--quick`` run, git-ignored), atomic `write_json` /
  `write_text` / `save_figure`, `log`, `fnum`, `ratio`, `fmt_bytes`;
- `_timing`: `timed(fn, repeats)` and `interleaved(fns, repeats)` (a first call, compile
  time from JAX's compile events, then compiled calls: a `Timing` with their median and
  min-max spread; `REPEATS`);
- `_harness`: `BenchScene` (a config's `shfit.app.run.RunSetup` with a timing and an
  error camera), `reference_at`, `exact_images`, `image_error`, `smoke_overrides`, the
  Tucker fields' settings;
- `_throughput`: `gather_limit`, `bench_transfer`, `bench_dense` (density lookups per
  second against the machine's random-gather rate);
- `_fronts`: the targets of issues 7 and 11, `equal_error` (a dense front's cost at a
  field's FLIP, log-log, `BRACKETS`), `dense_front` / `dense_front_at`, `spearman`;
- `_mitsuba`: `mitsuba_sweep` / `mitsuba_match` (Mitsuba 3 at equal error);
- `_plots`: `front_panel` (error against a cost, one panel).
"""


from ._fronts import BRACKETS as BRACKETS
from ._fronts import FIELD_TARGETS as FIELD_TARGETS
from ._fronts import TARGETS as TARGETS
from ._fronts import dense_front as dense_front
from ._fronts import dense_front_at as dense_front_at
from ._fronts import equal_error as equal_error
from ._fronts import first_crossing as first_crossing
from ._fronts import loglog_at as loglog_at
from ._fronts import spearman as spearman
from ._harness import TUCKER_DTYPE as TUCKER_DTYPE
from ._harness import TUCKER_GRID as TUCKER_GRID
from ._harness import TUCKER_GRID_QUICK as TUCKER_GRID_QUICK
from ._harness import TUCKER_RANKS as TUCKER_RANKS
from ._harness import TUCKER_RANKS_QUICK as TUCKER_RANKS_QUICK
from ._harness import TUCKER_SAMPLE_GRID as TUCKER_SAMPLE_GRID
from ._harness import TUCKER_SAMPLE_GRID_QUICK as TUCKER_SAMPLE_GRID_QUICK
from ._harness import BenchScene as BenchScene
from ._harness import exact_images as exact_images
from ._harness import image_error as image_error
from ._harness import reference_at as reference_at
from ._harness import smoke_overrides as smoke_overrides
from ._machine import MEASURED_PATHS as MEASURED_PATHS
from ._machine import ROOT as ROOT
from ._machine import command_line as command_line
from ._machine import device_tag as device_tag
from ._machine import finish_facts as finish_facts
from ._machine import machine_facts as machine_facts
from ._mitsuba import MITSUBA_SAMPLERS as MITSUBA_SAMPLERS
from ._mitsuba import mitsuba_match as mitsuba_match
from ._mitsuba import mitsuba_sweep as mitsuba_sweep
from ._mitsuba import mitsuba_variant as mitsuba_variant
from ._mitsuba import pixel_reference as pixel_reference
from ._mitsuba import public_sweep as public_sweep
from ._plots import MODEL_COLORS as MODEL_COLORS
from ._plots import front_panel as front_panel
from ._plots import model_color as model_color
from ._results import RESULTS as RESULTS
from ._results import SMOKE as SMOKE
from ._results import WDAS as WDAS
from ._results import fmt_bytes as fmt_bytes
from ._results import fnum as fnum
from ._results import log as log
from ._results import ratio as ratio
from ._results import results_path as results_path
from ._results import save_figure as save_figure
from ._results import write_json as write_json
from ._results import write_text as write_text
from ._throughput import bench_dense as bench_dense
from ._throughput import bench_transfer as bench_transfer
from ._throughput import cloud_points as cloud_points
from ._throughput import gather_limit as gather_limit
from ._timing import REPEATS as REPEATS
from ._timing import Timing as Timing
from ._timing import interleaved as interleaved
from ._timing import timed as timed
