"""The one harness that measures fields on a config's `shfit.app.run.RunSetup`: a
`BenchScene` with a timing camera and an error camera, the reference and exact-SH
images, the image error of a render, the smoke plume's config overrides, and the Tucker
fields' settings (bench_paper, bench_speed_error).
"""

from __future__ import annotations

import json

from shfit.app.run import RunSetup
from shfit.core import metrics as metrics
from shfit.fields.base import Exact
from shfit.render import image as render
from shfit.sampling import place_samples

from ._results import SMOKE
from ._timing import REPEATS, Timing, timed

#: Tucker fields (float16 storage): ranks ``[r_x, r_y, r_z, r_sh]`` and the swept grid
#: they factorise (nodes on the long axis); from samples, the grid of their factors.
TUCKER_DTYPE = "float16"
TUCKER_RANKS = ((8, 8, 8, 6), (12, 12, 12, 8))
TUCKER_RANKS_QUICK = ((6, 6, 6, 4),)
TUCKER_GRID, TUCKER_GRID_QUICK = 64, 16
TUCKER_SAMPLE_GRID, TUCKER_SAMPLE_GRID_QUICK = 32, 12


def image_error(img, ref) -> dict:
    """`shfit.core.metrics.image_error` of ``img`` against ``ref`` (without the FLIP map)."""
    return metrics.image_error(img, ref)[0]


class BenchScene:
    """A config's `RunSetup` (scene, light, steps, occupancy) with a timing camera of
    ``size`` and an error camera of ``error_size`` pixels square (same view)."""

    def __init__(self, cfg, size: int, error_size: int):
        self.setup = setup = RunSetup.from_config(cfg, probes=False)
        self.cfg = cfg
        self.scene = setup.scene
        self.name = setup.scene.name
        self.volume = setup.volume
        self.env = setup.env
        c = setup.camera
        self.cam = render.Camera(c.origin, c.target, fov=c.fov, width=size, height=size)
        self.cam_err = render.Camera(c.origin, c.target, fov=c.fov, width=error_size,
                                     height=error_size)
        self.bands = setup.bands
        self.light_sh = setup.light_sh
        self.vstep = setup.vis_step
        self.rstep = setup.render_step
        self.tkw = setup.transfer_kw
        self.occ = setup.occupancy
        self.rkw = setup.render_kw

    def facts(self) -> dict:
        v = self.volume
        return dict(name=self.name, shape=list(v.shape),
                    occupied_fraction=float(v.occupied_fraction()),
                    sigma_scale=float(v.sigma_scale), bands=self.bands,
                    directions=self.cfg.visibility.directions,
                    reference_directions=self.cfg.render.reference_directions,
                    size=[self.cam.width, self.cam.height],
                    error_size=[self.cam_err.width, self.cam_err.height],
                    lighting="the config's environment map, isotropic phase"
                    + ("; its direct sun and phase_g are not used (the paper's case)"
                       if self.setup.sun is not None or self.setup.phase_g else ""))

    def samples(self, count: int, seed: int = 0, strategy: str | None = None):
        sc = self.cfg.sampling
        strategy = strategy or sc.strategy
        kw = {}
        if strategy == "isosurface":
            kw = dict(threshold=sc.threshold, inside_fraction=sc.inside_fraction,
                      outside_fraction=sc.outside_fraction)
        return place_samples(strategy, self.volume, count, seed=seed, scene=self.scene, **kw)

    def render_timed(self, field, light_sh=None, env=None, repeats: int = REPEATS) -> Timing:
        """`render_image` at the timing size, `timed`."""
        l = self.light_sh if light_sh is None else light_sh
        bg = self.env if env is None else env
        return timed(lambda: render.render_image(self.volume, field, l, self.cam,
                                                 background=bg, **self.rkw), repeats)

    def error_images(self, field):
        """`TransferImages` at the error size (relight them for any light)."""
        return render.transfer_images(self.volume, field, self.cam_err, **self.rkw)


def smoke_overrides(resolution: int) -> list[str]:
    """Overrides of ``configs/wdas_cloud.toml`` (y-up file scene, normalised box, sky and
    direct sun, g = 0.6) that load `SMOKE` instead, resampled to ``resolution`` voxels on
    its long (vertical) axis. The plume's density runs to 5.7; ``sigma_scale`` 16 (the
    Disney cloud's) gives it an optical depth of about 0.4 through the median column seen
    from the front and 11 through the densest (measured at 64 voxels)."""
    return [f"scene.path={json.dumps(str(SMOKE.resolve()))}",
            f"scene.resolution={int(resolution)}", "scene.sigma_scale=16.0"]


def reference_at(sc: BenchScene, env=None, cam=None) -> Timing:
    """The reference render (run once: hundreds of shadow rays per sample)."""
    env = sc.env if env is None else env
    cam = sc.cam_err if cam is None else cam
    return timed(lambda: render.render_reference(
        sc.volume, env, cam, directions=sc.cfg.render.reference_directions,
        shadow_step=sc.vstep, **sc.rkw), repeats=0)


def exact_images(sc: BenchScene, bands: int | None = None, cam=None) -> Timing:
    """Exact-SH transfer images (run once, as `reference_at`)."""
    bands = sc.bands if bands is None else bands
    cam = sc.cam_err if cam is None else cam
    field = Exact(sc.volume, bands, sc.cfg.visibility.directions, sc.vstep)
    return timed(lambda: render.transfer_images(sc.volume, field, cam, **sc.rkw), repeats=0)
