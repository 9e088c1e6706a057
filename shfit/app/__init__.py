"""Runs: configs, the model table, the results store, one run, ablations, plots, the viewer, the
`shfit` command.

The layer's public surface is `__all__`; docs/design.md has the module map.
"""

from .ablation import parse_sweeps as parse_sweeps
from .ablation import read_results as read_results
from .ablation import run_ablation as run_ablation
from .ablation import run_id as run_id
from .cache import Cache as Cache
from .cache import cache_key as cache_key
from .cache import format_bytes as format_bytes
from .cache import to_json as to_json
from .cli import build_parser as build_parser
from .cli import main as main
from .config import FIT_MODELS as FIT_MODELS
from .config import Config as Config
from .config import ConfigError as ConfigError
from .config import apply_overrides as apply_overrides
from .config import config_from_dict as config_from_dict
from .config import config_to_dict as config_to_dict
from .config import config_to_toml as config_to_toml
from .config import load_config as load_config
from .config import parse_override as parse_override
from .config import split_key as split_key
from .config import sweep_product as sweep_product
from .estimate import Estimate as Estimate
from .estimate import check_memory as check_memory
from .estimate import estimate_run as estimate_run
from .jaxcache import ENV as ENV
from .jaxcache import cache_dir as cache_dir
from .jaxcache import enable_compilation_cache as enable_compilation_cache
from .models import MODELS as MODELS
from .models import FitModel as FitModel
from .models import field_degree as field_degree
from .models import fit_model as fit_model
from .models import fit_weights as fit_weights
from .parallel import Devices as Devices
from .parallel import devices_for as devices_for
from .parallel import start_distributed as start_distributed
from .plots import DEGREE_KEYS as DEGREE_KEYS
from .plots import GALLERY_TARGET_PX as GALLERY_TARGET_PX
from .plots import ablation_plots as ablation_plots
from .plots import gallery as gallery
from .plots import pareto_front as pareto_front
from .run import FITTED as FITTED
from .run import ExperimentError as ExperimentError
from .run import MultipleScattering as MultipleScattering
from .run import RunSetup as RunSetup
from .run import Samples as Samples
from .run import Stages as Stages
from .run import build_camera as build_camera
from .run import build_light as build_light
from .run import build_scene as build_scene
from .run import build_sun as build_sun
from .run import dense_resolution as dense_resolution
from .run import run_experiment as run_experiment
from .run import scene_note as scene_note
from .run import stage_dense as stage_dense
from .run import stage_exact_sh as stage_exact_sh
from .run import stage_fit as stage_fit
from .run import stage_multiple_scattering as stage_multiple_scattering
from .run import stage_reference as stage_reference
from .run import stage_samples as stage_samples
from .run import stage_sun as stage_sun
from .run import stage_write as stage_write
from .run import summary_table as summary_table
from .viewer import ENV_MAX_HEIGHT as ENV_MAX_HEIGHT
from .viewer import LIGHT_FILE as LIGHT_FILE
from .viewer import REFERENCE as REFERENCE
from .viewer import TRANSFER_DIR as TRANSFER_DIR
from .viewer import VIEWER_FILE as VIEWER_FILE
from .viewer import RunLight as RunLight
from .viewer import ViewerError as ViewerError
from .viewer import best_method as best_method
from .viewer import light_basis as light_basis
from .viewer import load_light as load_light
from .viewer import load_transfer_images as load_transfer_images
from .viewer import page_background as page_background
from .viewer import page_light as page_light
from .viewer import rotate_sh_z as rotate_sh_z
from .viewer import run_methods as run_methods
from .viewer import run_transfer_images as run_transfer_images
from .viewer import save_light as save_light
from .viewer import save_run_transfer as save_run_transfer
from .viewer import save_transfer_images as save_transfer_images
from .viewer import sun_lobe_radiance as sun_lobe_radiance
from .viewer import sun_sh as sun_sh
from .viewer import tonemap as tonemap
from .viewer import viewer_html as viewer_html
from .viewer import vmf_legendre as vmf_legendre
from .viewer import write_run_viewer as write_run_viewer
from .viewer import write_viewer as write_viewer

__all__ = [
    "Devices",
    "devices_for",
    "start_distributed",
    "Estimate",
    "check_memory",
    "estimate_run",
    "parse_sweeps",
    "run_id",
    "read_results",
    "run_ablation",
    "Cache",
    "cache_key",
    "to_json",
    "format_bytes",
    "main",
    "build_parser",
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
    "ENV",
    "cache_dir",
    "enable_compilation_cache",
    "FitModel",
    "MODELS",
    "fit_model",
    "fit_weights",
    "field_degree",
    "ablation_plots",
    "gallery",
    "pareto_front",
    "GALLERY_TARGET_PX",
    "DEGREE_KEYS",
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
    "run_experiment",
    "summary_table",
    "scene_note",
    "Stages",
    "Samples",
    "stage_reference",
    "stage_exact_sh",
    "stage_dense",
    "stage_samples",
    "stage_fit",
    "stage_write",
    "FITTED",
    "TRANSFER_DIR",
    "LIGHT_FILE",
    "REFERENCE",
    "VIEWER_FILE",
    "ViewerError",
    "save_transfer_images",
    "load_transfer_images",
    "save_light",
    "save_run_transfer",
    "run_transfer_images",
    "write_run_viewer",
    "load_light",
    "RunLight",
    "light_basis",
    "run_methods",
    "best_method",
    "tonemap",
    "rotate_sh_z",
    "vmf_legendre",
    "sun_sh",
    "page_light",
    "page_background",
    "sun_lobe_radiance",
    "ENV_MAX_HEIGHT",
    "viewer_html",
    "write_viewer",
]
