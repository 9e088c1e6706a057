"""Experiment configs: TOML files loaded into frozen, typed, validated dataclasses.

A config is a complete description of one experiment. Every section and key is listed
here (and in ``configs/README.md``); an unknown key, a wrong type, a value out of range
or a missing file is a `ConfigError` naming the file, the key and what was expected.

Sections and keys (defaults in brackets):

``[scene]``
    ``kind`` ["sphere_cloud"]: ``sphere_cloud``, ``cumulus``, ``gaussian_blob``,
    ``homogeneous_ball``, ``empty`` (procedural) or ``file`` (a volume on disk);
    ``path`` [""]: the volume file for ``kind = "file"`` (``.vdb``, ``.vol``, ``.npy``,
    ``.npz``), relative paths resolved against the config file's folder first, then the
    working directory; ``grid`` ["density"]: the OpenVDB grid name;
    ``resolution`` [64; 0 for files]: an int or ``[nx, ny, nz]`` (procedural kinds; a
    file keeps its own voxels by default, ``0``, and is resampled to this many voxels
    along its longest axis only when ``> 0`` is given); ``seed`` [0];
    ``sigma_scale`` [12.0]: extinction per unit density, in inverse *scene* units (the
    box's longest axis spans 2 units after normalisation, see ``normalize``);
    ``albedo`` [0.9]: scalar or RGB;
    ``n_spheres`` [40]: primitives of the procedural clouds; ``up`` ["z"]: the volume's
    up axis (``"y"`` for Houdini/Maya files, turned so that up becomes ``+z``);
    ``normalize`` [true]: rescale a file's box so that its longest axis spans [-1, 1];
    ``phase_g`` [0.0]: Henyey-Greenstein asymmetry in (-1, 1) (``> 0`` forward, as
    Mitsuba's ``hg``; 0 is isotropic).
``[light]``
    ``kind`` ["sky"]: ``sky``, ``envmap`` (an EXR lat-long map at ``path``) or ``constant``;
    ``path`` [""]; ``zenith`` [[0.25, 0.45, 0.95]], ``horizon`` [[0.9, 0.95, 1.0]],
    ``ground`` [[0.3, 0.25, 0.2]]: sky colours; ``sun_dir`` [[0.4, -0.3, 0.85]];
    ``sun_size_deg`` [0.0]: angular radius of the sun lobe, 0 for none;
    ``sun_strength`` [0.0]: the sun lobe's total power ``∫ L dω`` per channel (the sun
    is added only when both size and strength are positive);
    ``sun_mode`` ["map"]: ``"map"`` (the sun lobe is part of the environment and its
    SH) or ``"direct"`` (a directional light of irradiance ``sun_strength`` from
    ``sun_dir``, shaded with its own transmittance; the environment then holds the sky
    alone, and ``sun_size_deg`` is unused; needs ``sun_strength > 0``);
    ``color`` [[1, 1, 1]]: the constant environment; ``intensity`` [1.0]: overall
    scale; ``map_height`` [128]: rows of the rasterised procedural map (width twice that).
``[camera]``
    ``width`` [128], ``height`` [128], ``fov`` [40.0] (horizontal, degrees),
    ``origin`` [[0.0, -4.2, 0.6]], ``target`` [[0.0, 0.0, 0.0]].
``[sh]``
    ``bands`` [4].
``[visibility]``
    ``directions`` [256]: quadrature directions per SH sample; ``step`` [0.5]: march
    step in voxels.
``[dense]``
    ``resolution`` [32]: an int (along the longest axis) or ``[gx, gy, gz]``;
    ``method`` ["sweep"]: ``sweep`` (the fast grid method) or ``naive`` (march from every
    node, the paper's baseline); ``enabled`` [true]; ``storage_dtype`` ["float32"] or
    ``"float16"``: the baseline grid's (and its sun grid's) storage, evaluated in float32
    (its own key, so the baseline and the fits are measured in either dtype and the
    dense stage's cache follows it).
``[sampling]``
    ``strategy`` ["isosurface"]; ``count`` [400]; ``seed`` [0]; ``threshold`` [0.1];
    ``inside_fraction`` [0.3]; ``outside_fraction`` [0.15]; ``refine`` ["none"]: ``lm``,
    ``gauss_newton`` or ``bfgs`` move the placed samples before the fit
    (`shfit.sampling.refine.refine_samples`, global polynomial of ``[fit] degree``);
    ``refine_objective`` ["probes"]: minimise the field error at the run's probes, or
    ``"image"``: the in-scattered image error at the run's camera and light;
    ``refine_steps`` [20]: solver step limit.
``[fit]``
    ``model`` ["global"]: one of `FIT_MODELS` (the table `shfit.app.models.MODELS`), or a
    list of them;
    ``degree`` [3]: total degree of the global polynomial; ``basis`` ["legendre"] or
    ``"monomial"``; ``ridge`` [0.0] (relative Tikhonov weight, scaled to
    ``trace(A)/m``; 0 for the models' own defaults); ``local_degree`` [2] and ``cells``
    [8] (cells along the longest axis) of the local partition-of-unity model, and
    ``local_degree_high`` [-1]: its degree for SH bands >= 2 (0..4; -1: ``local_degree``;
    a lower one spends the capacity on bands 0-1, where a soft sky's image error is:
    measured in configs/default.toml's ``[fit]``);
    ``mls_degree`` [1] and ``neighbors`` [32] of moving least squares;
    ``model = "octree"`` (`shfit.fields.octree.fit_octree`): the local model's cells refined
    as an octree by the held-out weighted residual, from ``octree_cells`` [3] root
    cells on the long axis, at most ``octree_max_depth`` [3] levels deeper and
    ``octree_max_cells`` [512] leaves, a child fitted only where it holds
    ``octree_margin`` [1.5] samples per basis function (``local_degree``,
    ``local_degree_high`` as the local model's; a thinner child inherits its parent's
    polynomial);
    ``weights`` ["none"]: importance weights of the least-squares fits
    (`shfit.fields.weights.point_weights`): ``"none"``, ``"density"`` (sigma_t), ``"camera"``
    (sigma_t times the transmittance to the camera) or ``"views"`` (that averaged over
    ``weight_views`` [12] cameras around the volume); ``channel_weights`` ["uniform"]
    or ``"light"`` (each SH band weighted by the light's energy in it; changes only
    models whose channels share unknowns: Tucker); ``model = "tucker"``: the dense grid
    swept at ``grid_resolution`` [64] nodes on the long axis, Tucker-factorised at
    ``rank`` [[12, 12, 12, 8]] (``[r_x, r_y, r_z, r_sh]``, each at least 1, the spatial
    ranks at most ``grid_resolution``, ``r_sh`` at most ``bands**2``; measured on the
    default scene, configs/README.md) by HOSVD and weighted ALS; ``"tucker_samples"``:
    the same model fitted straight to the scattered samples (no dense grid);
    ``storage_dtype`` ["float32"] or ``"float16"``: what every fitted field stores
    (polynomial coefficients, MLS samples, local cells, Tucker factors, and the fitted
    sun transmittance) in, evaluated in float32 (`shfit.fields.base`).
``[render]``
    ``step`` [0.5]: camera-ray march step in voxels; ``reference_directions`` [512];
    ``methods`` [["reference", "exact_sh", "dense", "fitted"]]: what to render;
    ``bounces`` [1]: scattering events per light path (1 is single scattering; ``N > 1``
    adds bounces 2..N from a dense multiple-scattering grid, `shfit.fields.multiscatter`; with
    ``phase_g != 0`` by the similarity relation there; a scalar albedo only: an RGB
    albedo is refused), or ``"all"``: every bounce, the converged solution of
    ``(I − K) u = K t`` (`shfit.fields.msolve`) to the relative residual ``ms_tol``
    [1e-3] (in ``(0, 0.1]``) within ``ms_max_iter`` [200] sweeps (a solve that stops
    short warns with the residual reached and keeps its best iterate), by
    ``ms_solver`` ["gmres"]: ``"gmres"``, ``"bicgstab"``, ``"neumann"`` or
    ``"extrapolated"``; ``ms_resolution`` [32]: the methods' multiple-scattering grid
    (an int along the longest axis or ``[gx, gy, gz]``; its own key, so that sweeping
    ``[dense] resolution`` moves the dense method alone: the dense grid carries the
    bounces resampled at its nodes), the reference's grid twice as fine along each
    axis, at most the volume's own voxels.
``[probes]``
    ``count`` [2000]: probe points (drawn proportional to density) for the field error;
    ``seed`` [1].
``[output]``
    ``viewer`` [true]: ``shfit run`` also saves each method's transfer images
    (``transfer/<method>.npz``, one more render pass per method) and writes the
    relighting page ``images/viewer.html`` beside ``gallery.png`` (`shfit.app.viewer`);
    ablation runs never do.
``[inverse]`` (``shfit invert``, `shfit.app.invert`)
    ``target`` [""]: the target EXR image(s), a path or a list (relative to the config's
    folder first); ``what`` ["light"]: ``"light"`` (the SH light from one image) or
    ``"density"`` (a density grid from the targets); ``iterations`` [64],
    ``learning_rate`` [0.1] (Adam on ``softplus^-1(density)``), ``resolution`` [32]
    (the recovered grid's edge), ``init_density`` [0.05] (the constant start),
    ``checkpoint_every`` [1] (iterations between checkpoints): the density fit;
    ``origins`` [[]]: one camera origin per target (the ``[camera]`` settings otherwise;
    ``[camera] origin`` for a single target); ``pixel_weights`` ["all"]: ``"all"`` or
    ``"coverage"`` (the light fit's pixels weighted by ``(1 - T_far)^2``);
    ``fit_sun_dir`` [false]: (``what = "light"`` with ``[light] sun_mode = "direct"``)
    also recover the direct sun's direction (`shfit.inverse.light.fit_light`), starting from
    ``sun_init`` ["scan"]: ``"scan"`` (the best of a coarse scan of directions) or
    ``"config"`` (``[light] sun_dir``).
``[run]``
    ``max_memory_gb`` [0.0]: the memory a run may use, against which its estimated peak
    is checked before the first stage (`shfit.app.estimate`); 0: the memory available on
    this machine (`shfit.app.memory.available_bytes`).
``[parallel]`` (`shfit.app.parallel`)
    ``devices`` ["all"]: ``"all"`` or a count of ``jax.devices()`` that rays, sweep
    directions, samples and the least-squares assembly are sharded over;
    ``coordinator`` [""]: ``host:port`` of process 0 for a run over several hosts (with
    ``num_processes`` [1] and this host's ``process_id`` [0]; empty: one host, or the
    environment that ``jax.distributed.initialize`` reads).
``[ablate]``
    ``sweep``: a table of ``"section.key" = [values...]`` (the product is run by
    ``shfit ablate``), e.g. ``sweep = { "sampling.count" = [100, 400], "fit.degree" = [1, 3] }``.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from shfit.app.models import MODELS
from shfit.fields.msolve import SOLVERS as MS_SOLVERS
from shfit.scene.scenes import SCENE_KINDS

__all__ = [
    "ConfigError",
    "Config",
    "load_config",
    "config_from_dict",
    "apply_overrides",
    "parse_override",
    "config_to_toml",
    "config_to_dict",
    "sweep_product",
    "split_key",
    "FIT_MODELS",
]


#: The fitted models (``[fit] model`` values, the names of `shfit.app.models.MODELS`);
#: each is also the method name of its render.
FIT_MODELS = tuple(MODELS)


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message names file and key."""


def _choice(*values):
    return {"choices": values}


def _range(lo=None, hi=None):
    return {"range": (lo, hi)}


def F(default, **meta):
    """A dataclass field with a default and validation metadata."""
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    kind: str = F("sphere_cloud", **_choice(*SCENE_KINDS, "file"))
    path: str = F("")
    grid: str = F("density")
    #: 64 for procedural kinds; a file's default is 0 (its own voxels), set by
    #: `config_from_dict` when the key is absent
    resolution: int | tuple[int, int, int] = F(64, **_range(0, 4096))
    seed: int = F(0, **_range(0))
    sigma_scale: float = F(12.0, **_range(0.0))
    albedo: float | tuple[float, float, float] = F(0.9, **_range(0.0, 1.0))
    n_spheres: int = F(40, **_range(1, 10000))
    up: str = F("z", **_choice("z", "y"))
    normalize: bool = F(True)
    phase_g: float = F(0.0, **_range(-1.0, 1.0))


@dataclasses.dataclass(frozen=True)
class LightConfig:
    kind: str = F("sky", **_choice("sky", "envmap", "constant"))
    path: str = F("")
    zenith: tuple[float, float, float] = F((0.25, 0.45, 0.95), **_range(0.0))
    horizon: tuple[float, float, float] = F((0.9, 0.95, 1.0), **_range(0.0))
    ground: tuple[float, float, float] = F((0.3, 0.25, 0.2), **_range(0.0))
    sun_dir: tuple[float, float, float] = F((0.4, -0.3, 0.85))
    sun_size_deg: float = F(0.0, **_range(0.0, 90.0))
    sun_strength: float = F(0.0, **_range(0.0))
    color: tuple[float, float, float] = F((1.0, 1.0, 1.0), **_range(0.0))
    intensity: float = F(1.0, **_range(0.0))
    map_height: int = F(128, **_range(4, 4096))
    sun_mode: str = F("map", **_choice("map", "direct"))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    width: int = F(128, **_range(1, 8192))
    height: int = F(128, **_range(1, 8192))
    fov: float = F(40.0, **_range(1.0, 179.0))
    origin: tuple[float, float, float] = F((0.0, -4.2, 0.6))
    target: tuple[float, float, float] = F((0.0, 0.0, 0.0))


@dataclasses.dataclass(frozen=True)
class SHConfig:
    bands: int = F(4, **_range(1, 16))


@dataclasses.dataclass(frozen=True)
class VisibilityConfig:
    directions: int = F(256, **_range(4, 65536))
    step: float = F(0.5, **_range(0.01, 16.0))


@dataclasses.dataclass(frozen=True)
class DenseConfig:
    resolution: int | tuple[int, int, int] = F(32, **_range(2, 1024))
    method: str = F("sweep", **_choice("sweep", "naive"))
    enabled: bool = F(True)
    storage_dtype: str = F("float32", **_choice("float32", "float16"))


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    strategy: str = F("isosurface", **_choice("isosurface", "primitives", "uniform",
                                              "density", "jittered_grid", "adaptive"))
    count: int = F(400, **_range(1, 10_000_000))
    seed: int = F(0, **_range(0))
    threshold: float = F(0.1, **_range(0.0))
    inside_fraction: float = F(0.3, **_range(0.0, 1.0))
    outside_fraction: float = F(0.15, **_range(0.0, 1.0))
    refine: str = F("none", **_choice("none", "lm", "gauss_newton", "bfgs"))
    refine_objective: str = F("probes", **_choice("probes", "image"))
    refine_steps: int = F(20, **_range(1, 10_000))


@dataclasses.dataclass(frozen=True)
class FitConfig:
    model: str | tuple[str, ...] = F("global", **_choice(*FIT_MODELS))
    degree: int = F(3, **_range(0, 8))
    basis: str = F("legendre", **_choice("legendre", "monomial"))
    ridge: float = F(0.0, **_range(0.0))
    local_degree: int = F(2, **_range(0, 4))
    local_degree_high: int = F(-1, **_range(-1, 4))
    cells: int = F(8, **_range(1, 64))
    octree_cells: int = F(3, **_range(1, 64))
    octree_max_depth: int = F(3, **_range(0, 8))
    octree_max_cells: int = F(512, **_range(1, 1_000_000))
    octree_margin: float = F(1.5, **_range(1.0, 1000.0))
    mls_degree: int = F(1, **_range(0, 2))
    neighbors: int = F(32, **_range(4, 256))
    weights: str = F("none", **_choice("none", "density", "camera", "views"))
    weight_views: int = F(12, **_range(1, 1000))
    channel_weights: str = F("uniform", **_choice("uniform", "light"))
    rank: tuple[int, int, int, int] = F((12, 12, 12, 8), **_range(1, 1024))
    grid_resolution: int = F(64, **_range(2, 1024))
    storage_dtype: str = F("float32", **_choice("float32", "float16"))

    @property
    def models(self) -> tuple[str, ...]:
        return (self.model,) if isinstance(self.model, str) else tuple(self.model)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    step: float = F(0.5, **_range(0.01, 16.0))
    reference_directions: int = F(512, **_range(4, 65536))
    methods: tuple[str, ...] = F(("reference", "exact_sh", "dense", "fitted"),
                                 **_choice("reference", "exact_sh", "dense", "fitted"))
    bounces: int | str = F(1, **_range(1, 64))
    ms_resolution: int | tuple[int, int, int] = F(32, **_range(2, 1024))
    ms_solver: str = F("gmres", **_choice(*MS_SOLVERS))
    ms_tol: float = F(1e-3)
    ms_max_iter: int = F(200, **_range(1, 100_000))

    @property
    def scatters(self) -> bool:
        """Whether bounces beyond the first are rendered (``bounces = "all"`` or > 1)."""
        return self.bounces == "all" or self.bounces > 1


@dataclasses.dataclass(frozen=True)
class ProbesConfig:
    count: int = F(2000, **_range(1, 10_000_000))
    seed: int = F(1, **_range(0))


@dataclasses.dataclass(frozen=True)
class OutputConfig:
    viewer: bool = F(True)


@dataclasses.dataclass(frozen=True)
class InverseConfig:
    target: str | tuple[str, ...] = F("")
    what: str = F("light", **_choice("light", "density"))
    iterations: int = F(64, **_range(1, 1_000_000))
    learning_rate: float = F(0.1, **_range(0.0))
    resolution: int = F(32, **_range(2, 512))
    init_density: float = F(0.05, **_range(0.0))
    checkpoint_every: int = F(1, **_range(1))
    origins: tuple[tuple[float, float, float], ...] = F(())
    pixel_weights: str = F("all", **_choice("all", "coverage"))
    fit_sun_dir: bool = F(False)
    sun_init: str = F("scan", **_choice("scan", "config"))


@dataclasses.dataclass(frozen=True)
class RunConfig:
    max_memory_gb: float = F(0.0, **_range(0.0))


@dataclasses.dataclass(frozen=True)
class ParallelConfig:
    devices: int | str = F("all", **_range(1))
    coordinator: str = F("")
    num_processes: int = F(1, **_range(1, 65536))
    process_id: int = F(0, **_range(0, 65535))


@dataclasses.dataclass(frozen=True)
class AblateConfig:
    sweep: dict = F({})


@dataclasses.dataclass(frozen=True)
class Config:
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    light: LightConfig = dataclasses.field(default_factory=LightConfig)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    sh: SHConfig = dataclasses.field(default_factory=SHConfig)
    visibility: VisibilityConfig = dataclasses.field(default_factory=VisibilityConfig)
    dense: DenseConfig = dataclasses.field(default_factory=DenseConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    fit: FitConfig = dataclasses.field(default_factory=FitConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    probes: ProbesConfig = dataclasses.field(default_factory=ProbesConfig)
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)
    ablate: AblateConfig = dataclasses.field(default_factory=AblateConfig)
    inverse: InverseConfig = dataclasses.field(default_factory=InverseConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    parallel: ParallelConfig = dataclasses.field(default_factory=ParallelConfig)
    #: the folder relative paths are resolved against (the config file's folder)
    base_dir: str = dataclasses.field(default=".", compare=False)
    source: str = dataclasses.field(default="<config>", compare=False)

    def resolve_path(self, p: str) -> Path:
        path = Path(p).expanduser()
        if path.is_absolute():
            return path
        first = Path(self.base_dir) / path
        return first if first.exists() or not path.exists() else path


_SECTION_TYPES = {
    "scene": SceneConfig, "light": LightConfig, "camera": CameraConfig, "sh": SHConfig,
    "visibility": VisibilityConfig, "dense": DenseConfig, "sampling": SamplingConfig,
    "fit": FitConfig, "render": RenderConfig, "probes": ProbesConfig,
    "output": OutputConfig, "ablate": AblateConfig, "inverse": InverseConfig,
    "run": RunConfig, "parallel": ParallelConfig,
}


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        plural = {int: "integers", float: "numbers", str: "strings"}.get(args[0], "values")
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {plural}"
        return f"a list of {len(args)} {plural}"
    return {int: "an integer", float: "a number", str: "a string", bool: "true/false",
            dict: "a table"}.get(tp, str(tp))


def _coerce(value, tp, where):
    """Check ``value`` against type ``tp``; return the normalised value or raise."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for alt in typing.get_args(tp):
            try:
                return _coerce(value, alt, where)
            except ConfigError as e:
                errors.append(e)
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args, strict=True))
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is dict:
        if isinstance(value, dict):
            return dict(value)
    raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")


def _check_meta(value, meta, where):
    vals = value if isinstance(value, tuple) else (value,)
    if "choices" in meta:
        for v in vals:
            if v not in meta["choices"]:
                raise ConfigError(
                    f"{where}: {v!r} is not one of {', '.join(map(repr, meta['choices']))}")
    if "range" in meta:
        lo, hi = meta["range"]
        for v in vals:
            if isinstance(v, int | float) and not isinstance(v, bool):
                if lo is not None and v < lo:
                    raise ConfigError(f"{where}: {v!r} is below the minimum {lo}")
                if hi is not None and v > hi:
                    raise ConfigError(f"{where}: {v!r} is above the maximum {hi}")


def _build_section(name, cls, table, source):
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        where = f"{source}: [{name}] {key}"
        if key not in known:
            raise ConfigError(
                f"{source}: unknown key [{name}] {key!r}; expected one of {', '.join(known)}")
        v = _coerce(value, hints[key], where)
        _check_meta(v, known[key].metadata, where)
        kwargs[key] = v
    return cls(**kwargs)


def _validate_sweep(sweep: dict, source: str):
    for key, values in sweep.items():
        where = f"{source}: [ablate] sweep {key!r}"
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}: expected a non-empty list of values")
        split_key(key, where)


def split_key(key: str, where: str) -> tuple[str, str]:
    """``"section.key"`` to ``(section, key)``; a `ConfigError` starting with ``where``
    when the section or key is unknown (``[ablate]`` cannot be swept or overridden)."""
    parts = key.split(".")
    if len(parts) != 2 or parts[0] not in _SECTION_TYPES or parts[0] == "ablate":
        raise ConfigError(
            f"{where}: expected section.key with section one of "
            f"{', '.join(s for s in _SECTION_TYPES if s != 'ablate')}")
    section, k = parts
    names = {f.name for f in dataclasses.fields(_SECTION_TYPES[section])}
    if k not in names:
        raise ConfigError(f"{where}: unknown key {k!r} in [{section}]; expected one of "
                          f"{', '.join(sorted(names))}")
    return section, k


def config_from_dict(data: dict, *, source: str = "<config>", base_dir: str = ".") -> Config:
    """Validate a parsed TOML document into a `Config`."""
    kwargs = {}
    scene = data.get("scene")
    if (isinstance(scene, dict) and scene.get("kind") == "file"
            and "resolution" not in scene):
        data = dict(data, scene=dict(scene, resolution=0))  # a file keeps its voxels
    for name, table in data.items():
        if name not in _SECTION_TYPES:
            raise ConfigError(
                f"{source}: unknown section [{name}]; expected one of {', '.join(_SECTION_TYPES)}")
        kwargs[name] = _build_section(name, _SECTION_TYPES[name], table, source)
    cfg = Config(**kwargs, base_dir=str(base_dir), source=source)
    _validate_sweep(cfg.ablate.sweep, source)
    if cfg.scene.kind == "file" and not cfg.scene.path:
        raise ConfigError(f"{source}: [scene] path is required when kind = 'file'")
    if cfg.light.kind == "envmap" and not cfg.light.path:
        raise ConfigError(f"{source}: [light] path is required when kind = 'envmap'")
    _validate_lighting(cfg, source)
    _validate_fit(cfg, source)
    _validate_parallel(cfg, source)
    return cfg


def _validate_parallel(cfg: Config, source: str):
    """``[parallel]``: ``devices`` is ``"all"`` or a count; ``process_id`` below
    ``num_processes`` (the visible devices and the coordinator are checked when a run
    starts, `shfit.app.parallel`)."""
    pc = cfg.parallel
    if isinstance(pc.devices, str) and pc.devices != "all":
        raise ConfigError(f"{source}: [parallel] devices: expected \"all\" or a device"
                          f" count >= 1, got {pc.devices!r}")
    if pc.process_id >= pc.num_processes:
        raise ConfigError(f"{source}: [parallel] process_id: {pc.process_id} must be below"
                          f" num_processes = {pc.num_processes}")


def _validate_fit(cfg: Config, source: str):
    """The Tucker rank against the grid and the SH size (only when a Tucker model runs;
    the exact per-axis check, against the grid's node counts, is the experiment's)."""
    fc = cfg.fit
    if not any(m.startswith("tucker") for m in fc.models):
        return
    K = cfg.sh.bands ** 2
    names = ("r_x", "r_y", "r_z")
    for name, r in zip(names, fc.rank[:3], strict=True):
        if r > fc.grid_resolution:
            raise ConfigError(f"{source}: [fit] rank: {name} = {r} exceeds [fit]"
                              f" grid_resolution = {fc.grid_resolution}")
    if fc.rank[3] > K:
        raise ConfigError(f"{source}: [fit] rank: r_sh = {fc.rank[3]} exceeds the {K} SH"
                          f" coefficients of [sh] bands = {cfg.sh.bands}")


def _validate_lighting(cfg: Config, source: str):
    """The phase, direct-sun and bounce rules that span keys (docs/design.md)."""
    g = cfg.scene.phase_g
    if not -1.0 < g < 1.0:
        raise ConfigError(f"{source}: [scene] phase_g: {g!r} is outside (-1, 1)"
                          " (Henyey-Greenstein asymmetry; 0 is isotropic)")
    lc = cfg.light
    if lc.sun_mode == "direct":
        if lc.sun_strength <= 0:
            raise ConfigError(f"{source}: [light] sun_strength: must be > 0 when sun_mode ="
                              " 'direct' (the sun's irradiance)")
        if not any(v != 0 for v in lc.sun_dir):
            raise ConfigError(f"{source}: [light] sun_dir: must be a non-zero direction"
                              " (towards the sun) when sun_mode = 'direct'")
    rc = cfg.render
    if isinstance(rc.bounces, str) and rc.bounces != "all":
        raise ConfigError(f"{source}: [render] bounces: expected an integer 1..64 or"
                          f" \"all\", got {rc.bounces!r}")
    if not 0.0 < rc.ms_tol <= 0.1:
        raise ConfigError(f"{source}: [render] ms_tol: {rc.ms_tol!r} is outside (0, 0.1]"
                          " (the converged bounces' relative residual)")
    if rc.scatters:
        a = cfg.scene.albedo
        if isinstance(a, tuple) and len(set(a)) > 1:
            raise ConfigError(f"{source}: [scene] albedo: bounces > 1 needs one albedo for"
                              f" all channels; got {list(a)}")


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Read, validate and override a TOML config.

    Raises:
        ConfigError: the file is missing or malformed, or a key is unknown, mistyped
            or out of range (the message names the file and key).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    data = apply_overrides(data, overrides)
    return config_from_dict(data, source=str(path), base_dir=str(path.resolve().parent))


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"section.key=value"`` to ``(section, key, value)``; the value is parsed as a TOML
    value (``3``, ``0.5``, ``"sky"``, ``[1, 2]``, ``true``), or taken as a bare string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    key, raw = text.split("=", 1)
    section, k = split_key(key.strip(), f"--set {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, k, value


def apply_overrides(data: dict, overrides) -> dict:
    """A copy of the TOML document ``data`` with ``section.key=value`` overrides applied."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for text in overrides:
        section, key, value = parse_override(text)
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"--set {text!r}: [{section}] is not a table")
        table[key] = value
    return data


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_value(str(k))} = {_toml_value(x)}"
                                for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def config_to_dict(cfg: Config) -> dict:
    out = {}
    for name in _SECTION_TYPES:
        sec = getattr(cfg, name)
        out[name] = {f.name: getattr(sec, f.name) for f in dataclasses.fields(sec)}
    return out


def config_to_toml(cfg: Config) -> str:
    """The resolved config (every key, defaults included) as TOML text that
    `load_config` reads back to an equal `Config`."""
    lines = [f"# resolved from {cfg.source}"]
    for name, table in config_to_dict(cfg).items():
        lines.append(f"\n[{name}]")
        for k, v in table.items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def sweep_product(sweeps: dict[str, list]) -> list[dict[str, Any]]:
    """The product of sweeps ``{"section.key": [v1, v2], ...}`` as a list of
    ``{"section.key": value}`` dicts, in a deterministic order."""
    keys = list(sweeps)
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(sweeps[k] for k in keys))]
