"""One experiment: a config's scene rendered by every method and measured.

`run_experiment(cfg, out_dir)` builds a `RunSetup` from a `Config` (the scene, light,
camera, SH light, march steps, occupancy and the probe points with their exact
transfer), then for each method renders an image and measures it:

- ``reference``: direct quadrature of ``∫ L_env V dω`` at every camera sample (truth);
- ``exact_sh``: exact SH transfer at every camera sample (the SH truncation floor);
- ``dense``: the paper's baseline, an SH grid with trilinear lookups;
- each fitted model of ``[fit] model`` (the table `shfit.app.models.MODELS`: ``global``,
  ``mls``, ``local``, ``octree``, ``tucker``, ``tucker_samples``): SH computed at
  scattered samples (``[sampling]``), fitted by least squares (`fit_model`).

It writes ``metrics.json`` (the schema in ``docs/design.md``), the resolved
``config.toml`` and ``images/<method>.exr``/``.png`` (plus ``<method>_flip.png``, FLIP
error maps) into the run folder. ``metrics.json`` is written last and atomically, so a
folder with one is a finished run and a folder without one is not. Image errors are
`shfit.core.metrics.image_error`.

Timing (`timed`): ``compile_s`` sums JAX's own compile events (tracing, lowering,
backend compile) during the method's first call (`jax.monitoring`); ``render_s`` is a
second, compiled call for the cheap methods and the first call less its compile time
for the expensive ones (``reference``, ``exact_sh``), which are run once.
``precompute_s`` is what building the field took (dense grid; or sampling + SH at the
samples + fit).

The stages (`stage_reference`, `stage_exact_sh`, `stage_dense`, `stage_samples`,
`stage_fit`, `stage_write`) each take the `RunSetup` and return what they measured;
`run_experiment` runs them in order under a progress bar (`Stages`: scene, probes,
multiple scattering, the baselines, samples, each fit, write, viewer). Each stage's time
and peak resident memory go to ``metrics.json`` ``stages``; the run is refused before
its work when `shfit.app.estimate`'s peak exceeds the memory available.

With a ``cache_dir`` (`shfit.app.cache.Cache`), the work that does not depend on the
sampling and fit keys (reference, exact SH, dense grid, probes) is read back when an
earlier run did it; `shfit.app.ablation` gives all its runs one cache.

The modules: ``setup`` (scene, light, sun, camera, `RunSetup`), ``stages`` (the
methods' stages), ``bounces`` (multiple scattering and the direct sun per method),
``output`` (the run folder, ``metrics.json``, the summary), ``progress`` (the bar),
``experiment`` (`run_experiment`); the compile clock is `shfit._internal.timing`.
"""

from shfit._internal.timing import timed as timed
from shfit.app.config import FIT_MODELS

from .bounces import MultipleScattering as MultipleScattering
from .bounces import stage_multiple_scattering as stage_multiple_scattering
from .bounces import stage_sun as stage_sun
from .experiment import run_experiment as run_experiment
from .output import loaded_note as loaded_note
from .output import scene_note as scene_note
from .output import stage_write as stage_write
from .output import summary_table as summary_table
from .progress import Stages as Stages
from .setup import ExperimentError as ExperimentError
from .setup import RunSetup as RunSetup
from .setup import build_camera as build_camera
from .setup import build_light as build_light
from .setup import build_scene as build_scene
from .setup import build_sun as build_sun
from .setup import dense_resolution as dense_resolution
from .stages import Samples as Samples
from .stages import fit_model as fit_model
from .stages import fit_weights as fit_weights
from .stages import stage_dense as stage_dense
from .stages import stage_exact_sh as stage_exact_sh
from .stages import stage_fit as stage_fit
from .stages import stage_reference as stage_reference
from .stages import stage_samples as stage_samples

__all__ = [
    "ExperimentError",
    "RunSetup",
    "build_scene",
    "build_light",
    "build_camera",
    "build_sun",
    "dense_resolution",
    "MultipleScattering",
    "stage_multiple_scattering",
    "stage_sun",
    "fit_model",
    "fit_weights",
    "timed",
    "run_experiment",
    "summary_table",
    "scene_note",
    "loaded_note",
    "Stages",
    "Samples",
    "stage_reference",
    "stage_exact_sh",
    "stage_dense",
    "stage_samples",
    "stage_fit",
    "stage_write",
    "FITTED",
]

#: Fitted-model names (the ``[fit] model`` values) are also their method names.
FITTED = FIT_MODELS
