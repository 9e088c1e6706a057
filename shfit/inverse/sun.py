"""The sun's direction in `shfit.inverse.light.fit_light` (``fit_sun_dir=True``): its
shadow channel (`sun_channel_image`, `with_sun_channel`), the variable-projection problem
and its Levenberg-Marquardt solve (`SunDirFit`); `shfit.inverse.light`'s module docstring
has the method and its accuracy."""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from shfit._internal.optx import result_name
from shfit.core.sh import fibonacci_rule
from shfit.core.volume import Volume, default_step, is_concrete
from shfit.render.image import Camera, TransferImages
from shfit.scene.phase import hg
from shfit.transport.march import DEFAULT_RAY_CHUNK, check_chunk, march_record, segment, setup_rays
from shfit.transport.visibility import transmittance

from .columns import _design, _unit_sun_dir

__all__ = ["SunDirFit", "sun_channel_image", "with_sun_channel", "SUN_SCAN_DIRECTIONS",
           "SUN_MAX_STEPS", "SUN_TOL", "SUN_MARCH_CHUNK"]

#: The sun direction's starting guess when none is given: the best-fitting (smallest
#: variable-projection residual) of this many Fibonacci directions, ~sqrt(4π/32) = 36
#: degrees apart (the farthest point of the sphere is ~22 degrees from one of them).
SUN_SCAN_DIRECTIONS = 32
#: Levenberg-Marquardt steps on the sun direction (the steps taken: ``num_steps`` in
#: experiments/results/bench_inverse.json, ``light.sun.rows``).
SUN_MAX_STEPS = 40
#: Levenberg-Marquardt's rtol = atol on the chart coordinates (radians near the guess)
#: and on the relative residual: 1e-5 rad = 6e-4 degrees, above float32's resolution
#: of the residual (~eps32 / sigma_min, `SunDirFit.direction_sensitivity`).
SUN_TOL = 1e-5
#: Points per chunk of the sun's shadow march (`shfit.transport.visibility.transmittance`'s
#: ``chunk``): one direction per point, so a chunk is this many rays in flight.
SUN_MARCH_CHUNK = 1024


@dataclasses.dataclass(frozen=True)
class SunDirFit:
    """The sun-direction solve of `fit_light` (``fit_sun_dir=True``; module docstring).

    Attributes:
        init_dir: the starting guess (unit, towards the sun).
        init_rule: ``"given"`` (``sun_dir=``) or ``"scan"`` (the best of
            `SUN_SCAN_DIRECTIONS` Fibonacci directions).
        num_steps: Levenberg-Marquardt steps taken; result: optimistix's result name.
        residual_init, residual: relative weighted RMS residual of the variable-projection
            problem at the guess and at the solution.
        moved_deg: angle between the guess and the solution (degrees).
        sigma_min: smallest singular value of the projected residual's Jacobian in the
            chart at the solution (per radian).
        wall_s: seconds of the scan and the solve.
    """

    init_dir: tuple
    init_rule: str
    num_steps: int
    result: str
    residual_init: float
    residual: float
    moved_deg: float
    sigma_min: float
    wall_s: float

    def direction_sensitivity(self, rel_data_error: float) -> float:
        """First-order bound on the direction's error (radians) for a relative weighted
        data error ``||db|| / ||b||``: ``rel_data_error / sigma_min`` (the projected
        residual moves by at most the data error; Golub-Pereyra)."""
        return float(rel_data_error / self.sigma_min) if self.sigma_min > 0 else math.inf


# --------------------------------------------------------------------------------------
# The sun's direction (variable projection, Levenberg-Marquardt)


def _camera_samples(volume: Volume, camera: Camera):
    """The view's shading samples as `shfit.render.image.transfer_images` records them (the
    default step and occupancy; `shfit.transport.march.march_record`, the samples with
    ``w_n > 0``, padded to a multiple of `SUN_MARCH_CHUNK`): pixel index ``(M,)``,
    midpoint ``(M, 3)``, weight ``(M,)``."""
    h = default_step(volume, None)
    dt = volume.density.dtype
    chunk = check_chunk("chunk", DEFAULT_RAY_CHUNK, camera.width * camera.height)
    rays = setup_rays(volume, camera, h, None, chunk)
    h_arr = jnp.asarray(h, dt)
    pix, steps, ws = [], [], []
    for c0 in range(0, rays.o.shape[0], chunk):
        sl = slice(c0, c0 + chunk)
        _, w_buf, i_buf, count = march_record(volume, rays.o[sl], rays.d[sl],
                                              rays.t_start[sl], rays.t_end[sl], h_arr,
                                              rays.max_steps)
        w_np, cnt = np.asarray(w_buf), np.asarray(count)
        r, k = np.nonzero(np.arange(w_np.shape[1])[None, :] < cnt[:, None])
        pix.append(r + c0)
        steps.append(np.asarray(i_buf)[r, k])
        ws.append(w_np[r, k])
    pix, steps, ws = np.concatenate(pix), np.concatenate(steps), np.concatenate(ws)
    keep = pix < rays.n_pix
    pix, steps, ws = pix[keep], steps[keep], ws[keep]
    if pix.size == 0:
        raise ValueError("fit_sun_dir=True: the volume covers no pixel of the camera"
                         " (no sample to shade with the sun)")
    # Padded to whole march chunks (static shapes: views of one size share the
    # compiled solve); padded samples repeat the first one with weight 0.
    pad = (-pix.size) % SUN_MARCH_CHUNK
    pix = np.concatenate([pix, np.full(pad, pix[0])])
    steps = np.concatenate([steps, np.full(pad, steps[0])])
    ws = np.concatenate([ws, np.zeros(pad, ws.dtype)])
    pj = jnp.asarray(pix)
    x, _, _ = segment(rays.o[pj], rays.d[pj], rays.t_start[pj], rays.t_end[pj],
                      jnp.asarray(steps, dt), h_arr)
    return pj, x, jnp.asarray(ws, dt)


def sun_channel_image(volume: Volume, camera: Camera, sun_dir, *,
                      step: float | None = None) -> Float[Array, "H W"]:
    """The direct sun's transfer channel of a view, ``1/(4π) Σ_n w_n T(x_n → sun)``
    per pixel (what `shfit.render.image.transfer_images` appends with ``sun=`` and a
    `shfit.transport.sun.SunExact` of shadow-march step ``step``; the camera samples of the
    default step and occupancy): ``(H, W)``. With `with_sun_channel` it relights a
    view under a sun of another direction without re-rendering the SH channels."""
    s = _unit_sun_dir(sun_dir)
    pix, x, ws = _camera_samples(volume, camera)
    T = transmittance(volume, x, jnp.asarray(s[None], x.dtype), step=step,
                      chunk=SUN_MARCH_CHUNK)[:, 0]
    U = jax.ops.segment_sum(ws * T, pix, num_segments=camera.height * camera.width)
    return (U / (4 * math.pi)).reshape(camera.height, camera.width)


def with_sun_channel(ti: TransferImages, channel: Float[Array, "H W"]) -> TransferImages:
    """``ti`` with its sun channel (if any) replaced by ``channel`` (``has_sun``)."""
    c = jnp.asarray(channel, ti.transfer.dtype)
    if c.shape != ti.t_far.shape:
        raise ValueError(f"channel: shape {c.shape}; expected the images' {ti.t_far.shape}")
    base = ti.transfer[..., :-1] if ti.has_sun else ti.transfer
    return TransferImages(jnp.concatenate([base, c[..., None]], axis=-1), ti.t_far, ti.dirs,
                          ti.albedo, ti.samples, True)


def _tangent_frame(s0):
    """Two unit vectors orthogonal to the unit ``s0`` and to each other (numpy)."""
    a = np.eye(3)[int(np.argmin(np.abs(s0)))]
    e1 = a - (a @ s0) * s0
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(s0, e1)


class _SunProblem(eqx.Module):
    """The sun direction's variable-projection residuals (module docstring) as a PyTree
    for optimistix: for a direction ``s(u)`` (the gnomonic chart at the guess ``s0``,
    ``s = normalise(s0 + u_0 e_1 + u_1 e_2)``) the sun's channel ``U(s)`` is marched, the
    SH light and the sun's strength are the weighted least-squares solution with that
    column (one QR per channel), and the residuals
    are ``sqrt(w) (X l - b) / ||sqrt(w) b||`` (`residual_of`)."""

    volume: Volume
    pix: Array  # (M,) samples' pixels
    x: Array  # (M, 3) sample midpoints
    ws: Array  # (M,) sample weights
    P: Array  # (N, K) transfer images (SH channels)
    t_far: Array
    Y: Array  # (N, K) background basis
    dirs: Array  # (N, 3)
    albedo: Array  # (3,)
    b: Array  # (N, 3)
    bg: Array
    w: Array  # (N,) pixel weights
    s0: Array
    e1: Array
    e2: Array
    scale: Array  # residual scale (1 / the Jacobian's largest singular value at s0)
    g: float = eqx.field(static=True)
    step: float = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)

    def direction(self, u):
        v = self.s0 + u[0] * self.e1 + u[1] * self.e2
        return v / jnp.linalg.norm(v)

    def sun_channel(self, T):
        """``U = 1/(4π) Σ_n w_n T(x_n → sun)`` per pixel from ``T (M, ...)``."""
        ws = self.ws.reshape(self.ws.shape + (1,) * (T.ndim - 1))
        return jax.ops.segment_sum(ws * T, self.pix, num_segments=self.P.shape[0]) \
            / (4 * math.pi)

    def march(self, dirs):
        return transmittance(self.volume, self.x, dirs, step=self.step,
                             max_steps=self.n_steps, chunk=SUN_MARCH_CHUNK)

    def residual_of(self, U, s):
        """The projected residual ``(I - Q Q^T) b_w / ||b_w||`` of each channel (``Q``
        from a QR of the weighted design ``X_w``): the weighted least-squares residual
        for that sun column, with round-off ``~eps ||b||``. (The normal equations'
        solution would leave ``~cond(G) eps`` in it, which in float32 stalls the solve
        short of the truth; a ridge's rows would add its penalty, which depends on the
        direction through the column's norm, and bias it. The final solve at the
        recovered direction is `fit_light`'s own, ridge included.)"""
        dt = self.P.dtype
        col = U * 4 * math.pi * hg(self.dirs @ s, self.g)
        P = jnp.concatenate([self.P, col[:, None]], axis=1)
        Y = jnp.concatenate([self.Y, jnp.zeros((self.Y.shape[0], 1), dt)], axis=1)
        sw = jnp.sqrt(self.w)
        hi = jax.lax.Precision.HIGHEST

        def one(a, bc):
            q, _ = jnp.linalg.qr(sw[:, None] * (a * P + self.bg * self.t_far[:, None] * Y))
            bw = sw * bc
            return bw - jnp.matmul(q, jnp.matmul(q.T, bw, precision=hi), precision=hi)

        r = jax.vmap(one, in_axes=(0, 1), out_axes=1)(self.albedo, self.b)
        den = jnp.linalg.norm(sw[:, None] * self.b)
        return (r / jnp.where(den > 0, den, 1.0)).reshape(-1)

    def __call__(self, u, args=None):
        s = self.direction(u)
        return self.scale * self.residual_of(self.sun_channel(self.march(s[None])[:, 0]), s)


@eqx.filter_jit
def _scan_residuals(problem: _SunProblem, cands):
    """Relative residual norm of each candidate direction ``cands (D, 3)``: ``(D,)``."""
    U = problem.sun_channel(problem.march(cands))  # (N, D)
    return jax.vmap(lambda u, s: jnp.linalg.norm(problem.residual_of(u, s)),
                    in_axes=(1, 0))(U, cands)


@eqx.filter_jit
def _sun_solve(problem: _SunProblem):
    solver = optx.LevenbergMarquardt(rtol=SUN_TOL, atol=SUN_TOL)
    u0 = jnp.zeros(2, problem.P.dtype)
    return optx.least_squares(problem, solver, u0, max_steps=SUN_MAX_STEPS, throw=False)


@eqx.filter_jit
def _sun_jacobian(problem: _SunProblem, u):
    return jax.jacfwd(problem)(u)


@eqx.filter_jit
def _sun_residual_norm(problem: _SunProblem, u):
    return jnp.linalg.norm(problem(u))


def _fit_sun_direction(volume, camera, ti, bands, b, w, background, g, init, step):
    """Recover the sun's direction (module docstring): returns the unit direction
    (numpy), the `SunDirFit` and ``ti`` with the sun's channel at that direction."""
    t0 = time.perf_counter()
    if not is_concrete(volume.density):
        raise ValueError("fit_sun_dir=True needs a concrete volume")
    dt = ti.transfer.dtype
    vol = Volume(jnp.asarray(volume.density, dt), jnp.asarray(volume.bbox_min, dt),
                 jnp.asarray(volume.bbox_max, dt), volume.sigma_scale, volume.albedo)
    pix, x, ws = _camera_samples(vol, camera)
    P, t_far, Y, albedo, bg = _design(ti, bands, background, None, g)
    diag = float(np.linalg.norm(np.asarray(vol.extent, np.float64)))
    n_steps = max(1, int(math.ceil(diag / step)))

    def problem_at(s0, scale=1.0):
        e1, e2 = _tangent_frame(s0)
        return _SunProblem(vol, pix, x, ws, P, t_far, Y, ti.dirs.reshape(-1, 3).astype(dt),
                           albedo, b, bg, w, jnp.asarray(s0, dt), jnp.asarray(e1, dt),
                           jnp.asarray(e2, dt), jnp.asarray(scale, dt), g, float(step),
                           n_steps)

    def sigma(problem, u):
        J = np.asarray(_sun_jacobian(problem, u), np.float64)
        return np.linalg.svd(J, compute_uv=False) if np.all(np.isfinite(J)) \
            else np.array([math.nan])

    if init is None:
        cands = fibonacci_rule(SUN_SCAN_DIRECTIONS, dt)[0]
        probe = problem_at(np.array([0.0, 0.0, 1.0]))
        r = np.asarray(_scan_residuals(probe, cands), np.float64)
        s0, rule = np.asarray(cands[int(np.nanargmin(r))], np.float64), "scan"
    else:
        s0, rule = np.asarray(init, np.float64), "given"
    s0 = s0 / np.linalg.norm(s0)
    u0 = jnp.zeros(2, dt)
    # Scaled so the Jacobian is O(1) at the guess: the relative residual moves by only
    # ~1e-3-1e-2 per radian, and Levenberg-Marquardt's first damping (1) would
    # otherwise take a step below its tolerance and stop there.
    s_max = float(sigma(problem_at(s0), u0)[0])
    scale = 1.0 / s_max if np.isfinite(s_max) and s_max > 0 else 1.0
    problem = problem_at(s0, scale)
    r0 = float(_sun_residual_norm(problem, u0)) / scale
    sol = _sun_solve(problem)
    u = jax.block_until_ready(sol.value)
    s = problem.direction(u)
    r1 = float(_sun_residual_norm(problem, u)) / scale
    if not (np.isfinite(r1) and r1 <= r0):  # never worse than the guess
        u, s, r1 = u0, jnp.asarray(s0, dt), r0
    s_np = np.asarray(s, np.float64)
    s_np = s_np / np.linalg.norm(s_np)
    # Sensitivity in the solution's own chart (at u = 0 the chart's coordinates are
    # radians on the sphere to first order), unscaled.
    sig = sigma(problem_at(s_np), u0)
    U = problem.sun_channel(problem.march(jnp.asarray(s_np[None], dt))[:, 0])
    ti_sun = with_sun_channel(ti, U.reshape(ti.t_far.shape))
    moved = math.degrees(math.acos(float(np.clip(s_np @ s0, -1.0, 1.0))))
    info = SunDirFit(tuple(float(v) for v in s0), rule, int(sol.stats["num_steps"]),
                     result_name(sol.result), r0, r1, moved, float(sig[-1]),
                     time.perf_counter() - t0)
    return s_np, info, ti_sun
