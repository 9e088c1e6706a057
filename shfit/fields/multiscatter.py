"""Multiple scattering on a dense grid: the one-bounce operator iterated, for an
isotropic phase and, by the similarity relation, for Henyey-Greenstein (docs/design.md,
physics: ``[render] bounces``).

**Transfer after n bounces.** With ``σ_s = α σ_t`` and an isotropic phase, single
scattering is ``L_s^{(1)}(x) = σ_s(x)/(4π) Σ_k l_k t_k^{(1)}(x)`` with the visibility
transfer ``t^{(1)}`` (`shfit.fields.dense.dense_grid_sweep`). Light scattered once more reaches
``x`` from every direction ``ω`` after its own attenuation, so the next bounce's
transfer is

    t^{(n+1)}(x) = ∫ dω ∫_0^∞ e^{-τ(x, x + sω)} σ_s(x + sω) t^{(n)}(x + sω) / (4π) ds

and ``L_s = σ_s/(4π) Σ_k l_k Σ_{n<=N} t_k^{(n)}``: still linear in the light's SH, so a
render of ``Σ_n t^{(n)}`` is the usual one (a `shfit.fields.base.DenseGrid`) and relighting
keeps working. The sun's bounces use the same operator seeded by its direct term
``T(x → sun)`` (one more channel: its first bounce is ``E T / (4π)``).

**Anisotropic phase** (HG ``g != 0``, `bounces_transfer`): single scattering stays
exact (the HG phase against the true visibility, `shfit.scene.phase`); bounces ``2..N`` use
the *similarity relation* in its delta-Eddington form. HG is replaced, for the light
between the first and the last scattering event, by ``p ≈ f δ(forward) + (1 - f)/(4π)``
with ``f = g`` (same normalisation, same mean cosine ``g``). A forward delta event does
not change the light, so transport under that phase is exactly transport in the
*reduced medium* (`reduced_medium`) ``σ_t* = σ_t - f σ_s``, ``σ_s* = (1 - f) σ_s`` with
the isotropic phase: the operator above on ``σ_t*, σ_s*`` (``K*``). In that medium the
unscattered-or-forward-scattered ("direct") light has the transfer ``t*`` (the visibility
transfer of ``σ_t*``; ``T*`` for the sun) and the light that scattered ``m`` times
(isotropically) ``u^{(m+1)} = (K*)^m t*``. At the last event, at a camera-ray sample of
the *true* medium (true ``σ_t`` along the camera ray, true ``σ_s``):

- the direct part is still directional: ``t*`` is shaded with the exact HG phase like
  single scattering, and the first bounce ``t`` is exact, so bounces add the *forward*
  transfer ``t* - t >= 0`` (``T* - T`` for the sun) shaded with HG (`Bounces.forward`:
  folded into a single-scattering field, it shares its phase and its effective light);
- the rest is nearly isotropic (its fluence is what the similarity relation preserves:
  the diffusion equations of the true and reduced media coincide, ``D = 1/(3 σ_t*)``
  and the same ``σ_a``): ``Σ_{n=2..N} u^{(n)}`` shaded with the isotropic phase,
  ``σ_s/(4π) Σ_k l_k u_k`` (`Bounces.diffuse`).

Both are linear in the light (relighting keeps working); the diffuse part needs its own
isotropic render (`ms_image`) when ``g != 0``. The bounce count ``N`` counts the reduced
medium's isotropic events (the forward transfer, with any number of forward events, is
part of bounce 2), so a truncated ``N`` holds some paths with more than ``N`` true HG
events: against Mitsuba's ``max_depth = N + 1`` this is part of the approximation's
error (below). At ``g = 0``, ``f = 0``: the reduced medium is the medium,
``forward`` vanishes and the result is the isotropic one above exactly. For ``g < 0`` a
negative forward peak would make ``p`` negative, so ``f = max(g, 0) = 0``: bounces
``2..N`` with the isotropic phase in the medium as it is (a stated approximation,
its error below).

**The sweep** (`bounce`). For each direction of a sphere rule (the dense grid's
directions and weights), the inner integral ``I(x) = ∫_0^Δ e^{-τ(s)} σ_s t^{(n)}(x + sω)
/(4π) ds + e^{-τ(Δ)} I(x + Δω)`` is swept over the grid's node slices along the
direction's dominant axis, from the exit side, exactly as the dense transfer's
optical-depth sweep (`shfit.fields.dense`): ``τ(Δ)`` by the same midpoint substeps through the
density, the landing point ``x + Δω`` bilinear in the next slice (for ``I`` and for
``t^{(n)}`` alike). Over the segment the transfer ``t^{(n)}`` is taken linear in the
*optical depth* between its two ends (linear-in-τ short characteristics): with
``σ_s ds = α dτ`` the segment's source integral is exactly ``α/(4π) (t_0 (1 - e^{-τ(Δ)})
+ (t_1 - t_0) ∫_0^{τ(Δ)} e^{-τ} τ/τ(Δ) dτ)``. In an optically thick cloud the first
bounce's source ``σ_s t^{(1)}`` lives in a skin thinner than a cell (a node outside
the cloud has ``σ_s = 0``, one inside ``t^{(1)} ≈ 0``), which a source sampled at the
nodes and taken linear in distance misses; taken linear in ``τ``, ``t`` changes only
where the medium is and the skin's ``∫ σ_s e^{-τ} ds`` is exact. The interpolation
diffuses ``I`` across the direction by ``O(h)`` over the sweep, as the dense transfer
does.

**Every bounce** (``bounces = "all"``, `bounces_transfer`): ``Σ_{m>=1} K^m t`` is the
solution of ``(I − K) x = K t``, solved matrix-free by `shfit.fields.msolve` with one
application of `bounce_operator` (one sweep) per iteration. The operator keeps each
direction's segment optical depths (they depend on the medium, not on the transfer)
when they fit `OD_CACHE_BYTES`. The sweep's accuracy on a known answer (albedo 1 under
a uniform light: the radiance is the light's everywhere) is kept exactly (below); the
sweep's diffusion across the direction is first order at best in the grid spacing (a
second-order scheme would need a higher-order, monotone interpolation in each slice,
about four times the taps). experiments/bench_converged.py's order study measured,
before the interpolation below (at 4e63535), a loss of light at every bounce (order
0.4-0.75 in the grid spacing) that the converged sum compounded over every order.

**What is interpolated at the landing point.** Not the radiance ``I`` itself but the
mean source along the ray, ``J = I / (1 − T)`` (``T = e^{-τ}`` with ``τ`` swept
alongside exactly as the visibility sweep does, the optical depth bilinear in the next
slice), and ``I = seg + e^{-od} (1 − e^{-τ̃}) J̃`` with ``τ̃``, ``J̃`` the interpolated
values (where no medium lies ahead, ``1 − T < 1e-4``, ``J`` is the node's own source
``α t / (4π)``, its limit). A uniform source then gives ``I = c (1 − T)`` with the
visibility's own ``T`` at every node, so at albedo 1 ``t + K c = c`` holds to round-off
and no light is lost or made at any bounce. Interpolating ``I`` itself (the sweep
before) lost 0.58% of a uniform field at every application inside a ball of optical
radius 2.1 at 16^3 (0.39% at 32^3): bilinear in the transmittance, not in the
optical depth, it let more light through than the visibility blocks, and the converged
sum compounded that (-9.5% of the bounce light against Mitsuba on the 16^3 procedural
cloud, +0.5% now; N = 8 went from -4.1% to +4.9%).

Scalar albedo only (an RGB albedo would make every bounce's transfer a ``(K, 3)``
matrix per node, through every field and renderer that carries it).

**Cost and accuracy** (committed results, cited here rather than copied). With ``g > 0``
a run pays two dense sweeps (``t`` and ``t*``) before the bounces and one more render
pass (the diffuse part's isotropic one). The seed's and each bounce's time, and how the
image of ``N`` bounces approaches the converged count (albedo 0.99, sky and direct sun,
the default scene and the Disney cloud, ``g`` = 0 and 0.6):
experiments/results/bench_bounces.json (and .md), written by `experiments/bench_bounces.py`.

Against Mitsuba 3 ``volpath`` (``max_depth = N + 1``):
experiments/results/mitsuba_allowances.json, written by `experiments/mitsuba_allowances.py`
(16 seeds x 256 spp; 16^3 volumes, the Gaussian blob, sphere_cloud and the Disney cloud,
on a 16^3 grid of 64 directions, 16^2 pixels, albedo 0.99, sky and direct sun;
``global``: the summed difference over the covered pixels, ours minus Mitsuba, as a
fraction of our bounces' light, ``global_se`` its standard error), ``g`` = 0, 0.6 and
-0.3 at ``N`` = 2 and 8; the tests' allowances taken from it are `shfit.testing`'s
(tests/interop/test_mitsuba.py). In words:

- Isotropic: what remains is the grid's own error. With the source ``σ_s t`` sampled
  at the nodes and taken linear in distance (the sweep before b1a37be) the clouds' error
  at ``N = 2`` was first order in the grid spacing; with ``τ``-linear transfer it does
  not shrink with the spacing (the same rows at 24^3 and 32^3 grids:
  experiments/results/mitsuba_allowances_grid24.json, ``_grid32.json``, from
  ``--scenes sphere_cloud,wdas_cloud --g 0 --bounces 2 --grid N``). On the homogeneous
  ball (optically thin per cell, tests/fields/test_multiscatter.py) the ``τ``-linear
  form is a little worse than the distance-linear one at 16^3, both converging.
- HG ``g = 0.6`` by the similarity relation: too bright at small ``N`` (unchanged by the
  sweep's form: it is the approximation's), because ``N`` counts the reduced medium's
  isotropic events (the forward part and the reduced legs carry paths of more true
  events than ``max_depth`` allows); by ``N = 8`` that is gone and what remains is the
  similarity relation's own error.
- HG ``g = -0.3`` (bounces 2..N isotropic, single scattering exact HG): too bright at
  both ``N`` (the backward phase sends less light deeper than the isotropic one
  assumes).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from shfit._internal.constants import FOUR_PI
from shfit._internal.parallel import pad_to_shards, sharded, shards
from shfit.core.sh import sphere_rule
from shfit.core.volume import Volume, default_step, flat_lookup, padded_flat, ray_box, trilinear
from shfit.fields.base import DenseGrid
from shfit.fields.msolve import SolveInfo, solve_converged
from shfit.scene.phase import check_g
from shfit.transport.sun import SunGrid, SunTransmittance, sun_transmittance_grid
from shfit.transport.sweep import check_resolution, dense_grid_sweep, grid_points
from shfit.transport.visibility import DEFAULT_DIRECTIONS

__all__ = ["bounce", "bounce_operator", "check_bounces", "Bounces", "SunFittedBounces",
           "bounces_transfer", "reduced_medium", "multiple_scattering", "scalar_albedo",
           "ms_fields", "OD_CACHE_BYTES"]


class SunFittedBounces(SunTransmittance):
    """A fitted field ``field`` (``eval(points) -> (n, 1)``) of the sun's channel with
    bounces in it (``T`` plus bounce transfer, or the diffuse bounces alone), clamped at
    0 only: unlike ``T`` itself (`shfit.transport.sun.SunFitted`, clamped to ``[0, 1]``) the
    fluence of scattered sunlight per unit irradiance may exceed 1."""

    field: Any

    def eval(self, points):
        v = self.field.eval(points)
        return jnp.maximum(jnp.reshape(v, v.shape[:1]), 0.0)

    @property
    def storage_bytes(self) -> int:
        return int(self.field.storage_bytes)


def scalar_albedo(volume: Volume, who: str = "multiple_scattering") -> float:
    """The volume's albedo as one number (its RGB channels must be equal)."""
    a = np.broadcast_to(np.asarray(volume.albedo, np.float64), (3,))
    if not np.allclose(a, a[0], rtol=0, atol=1e-12):
        raise ValueError(f"{who}: multiple scattering needs a scalar albedo; got"
                         f" {a.tolist()}")
    return float(a[0])


def _seg_weights(od):
    """``a = ∫_0^1 e^{-od u} du`` and ``b = ∫_0^1 e^{-od u} u du`` (series near 0)."""
    small = od < 1e-3
    o = jnp.where(small, 1.0, od)
    e = jnp.exp(-o)
    a = jnp.where(small, 1 - od / 2 + od * od / 6, -jnp.expm1(-o) / o)
    b = jnp.where(small, 0.5 - od / 3 + od * od / 8, (1 - e * (1 + o)) / (o * o))
    return a, b


def _axis_frame(volume, res, axis, dt):
    """The nodes of ``res`` in the frame of dominant axis ``axis``: ``(cell, perm, g, st)``
    (the cell size, the axis order, the nodes ``(ra, rb, rc, 3)`` and their voxel
    coordinates ``(3, n)``)."""
    lo = volume.bbox_min
    cell = (volume.bbox_max - lo) / jnp.asarray(res, dt)
    perm = (axis,) + tuple(a for a in range(3) if a != axis)
    g = grid_points(volume, res).astype(dt).transpose(perm + (3,))
    st = ((g - lo) / volume.voxel_size - 0.5).reshape(-1, 3).T
    return cell, perm, g, st


def _segment_od(volume, flat, res, axis, d, step, frame):
    """The optical depth of each node's segment towards ``d`` (to the next node slice
    along ``axis``, or the box's exit): ``(ra, rb, rc)``, by midpoint substeps through
    the density."""
    cell, perm, g, st = frame
    dt = d.dtype
    ra, rb, rc = (res[a] for a in perm)
    delta = cell[axis] / jnp.abs(d[axis])
    _, tf = ray_box(g, d, volume.bbox_min, volume.bbox_max)
    seg_len = jnp.clip(jnp.minimum(tf, delta), 0.0, None).reshape(-1)
    n_sub = jnp.ceil(delta / step).astype(jnp.int32)
    hs = seg_len / n_sub.astype(dt)
    dvs = jnp.broadcast_to((d / volume.voxel_size)[:, None], st.shape)

    def sub(j, acc_s):
        return acc_s + hs * flat_lookup(flat, volume.shape, st, dvs, (j + 0.5) * hs)

    od = volume.sigma_scale * jax.lax.fori_loop(0, n_sub, sub, jnp.zeros(ra * rb * rc, dt))
    return od.reshape(ra, rb, rc)


def _od_axis(volume, flat, res, axis, dirs, step):
    """`_segment_od` for each of the directions ``dirs (G, 3)``: ``(G, ra, rb, rc)``."""
    frame = _axis_frame(volume, res, axis, dirs.dtype)
    return jax.lax.map(lambda d: _segment_od(volume, flat, res, axis, d, step, frame), dirs)


def _bounce_axis(volume, flat, res, axis, dirs, signs, w, trans, step, alpha, ods=None):
    """``Σ_d w_d I_d`` for the directions ``dirs (G, 3)`` of dominant axis ``axis``
    (``trans (gx, gy, gz, C)`` the transfer ``t^{(n)}`` at the nodes, ``alpha`` the
    albedo; ``ods`` the segments' optical depths, `_od_axis`, or None to compute
    them here): ``(gx, gy, gz, C)``."""
    dt = dirs.dtype
    lo, hi = volume.bbox_min, volume.bbox_max
    frame = _axis_frame(volume, res, axis, dt)
    cell, perm, g, _ = frame
    inv = tuple(int(i) for i in np.argsort(perm))
    ra, rb, rc = (res[a] for a in perm)
    C = trans.shape[-1]
    b_ax, c_ax = perm[1], perm[2]
    S = trans.transpose(perm + (3,))  # (ra, rb, rc, C)
    pad = 2
    scale = jnp.asarray(alpha / FOUR_PI, dt)

    def one_dir(acc, xs):
        d, sign, wd, od = xs
        delta = cell[axis] / jnp.abs(d[axis])
        _, tf = ray_box(g, d, lo, hi)
        if ods is None:
            od = _segment_od(volume, flat, res, axis, d, step, frame)
        alive = (tf > delta).astype(dt)
        up = sign > 0

        def flip(a):
            return jnp.where(up, a[::-1], a)

        od, alive, Sd = flip(od), flip(alive), flip(S)
        ob = delta * d[b_ax] / cell[b_ax]
        oc = delta * d[c_ax] / cell[c_ax]
        ib, ic = jnp.floor(ob), jnp.floor(oc)
        fb, fc = ob - ib, oc - ic
        ib, ic = ib.astype(jnp.int32) + pad, ic.astype(jnp.int32) + pad

        def bilinear(prev):  # (rb, rc, C) at the landing points
            P = jnp.pad(prev, ((pad, pad + 1), (pad, pad + 1), (0, 0)), mode="edge")

            def sh(db, dc):
                # one index dtype (a literal 0 is int64 under jax_enable_x64)
                return jax.lax.dynamic_slice(P, (ib + db, ic + dc, jnp.zeros_like(ib)),
                                             (rb, rc, prev.shape[-1]))

            return ((1 - fb) * ((1 - fc) * sh(0, 0) + fc * sh(0, 1))
                    + fb * ((1 - fc) * sh(1, 0) + fc * sh(1, 1)))

        def slice_step(carry, xs):
            prev_I, prev_t, prev_tau = carry
            o, al, t0 = xs
            t1 = jnp.where(al[..., None] > 0, bilinear(prev_t), t0)
            a, b = _seg_weights(o)
            seg = scale * o[..., None] * (t0 * a[..., None] + (t1 - t0) * b[..., None])
            # J = I / (1 - T): the mean source along the ray (its limit where no medium
            # lies ahead: the node's own source), interpolated; 1 - T from the
            # interpolated optical depth, as the visibility sweep
            opac = -jnp.expm1(-prev_tau)
            thin = opac < 1e-4
            J = jnp.where(thin[..., None], scale * prev_t,
                          prev_I / jnp.where(thin, 1.0, opac)[..., None])
            tau_l = bilinear(prev_tau[..., None])[..., 0]
            I = seg + (al * jnp.exp(-o) * -jnp.expm1(-tau_l))[..., None] * bilinear(J)
            tau = o + al * tau_l
            return (I, t0, tau), I

        zero = jnp.zeros((rb, rc, C), dt)
        _, I = jax.lax.scan(slice_step, (zero, zero, zero[..., 0]), (od, alive, Sd))
        return acc + wd * flip(I), None

    acc, _ = jax.lax.scan(one_dir, jnp.zeros((ra, rb, rc, C), dt),
                          (dirs, signs, w, jnp.zeros(dirs.shape[:1], dt) if ods is None
                           else ods))
    return acc.transpose(inv + (3,))


@functools.partial(jax.jit, static_argnames=("res", "groups"))
def _bounce_jit(volume, trans, alpha, dirs, weights, step, res, groups, ods=None):
    flat = padded_flat(volume.density)
    axes = [axis for axis, _ in groups]
    parts = [(dirs[np.asarray(idx)], weights[np.asarray(idx)]) for _, idx in groups]
    if ods is not None:
        parts = [p + (o,) for p, o in zip(parts, ods, strict=True)]

    def total(parts):
        out = jnp.zeros_like(trans)
        for axis, (d, w, *od) in zip(axes, parts, strict=True):
            out = out + _bounce_axis(volume, flat, res, axis, d, jnp.sign(d[:, axis]), w,
                                     trans, jnp.asarray(step, dirs.dtype), alpha,
                                     od[0] if od else None)
        return out

    if shards() == 1 or dirs.shape[0] < shards():
        return total(parts)
    # Under a mesh: each device sweeps its share of the directions (padded with
    # zero-weight copies), one psum adds the devices' grids.
    return sharded(total, "summed",
                   [(pad_to_shards(d), pad_to_shards(w, 0.0), *(pad_to_shards(o, 0.0)
                                                                for o in od))
                    for d, w, *od in parts])


@functools.partial(jax.jit, static_argnames=("res", "groups"))
def _ods_jit(volume, dirs, step, res, groups):
    """`_od_axis` for each group of `_groups`: a tuple of ``(G_a, ra, rb, rc)``."""
    flat = padded_flat(volume.density)
    return tuple(_od_axis(volume, flat, res, axis, dirs[np.asarray(idx)],
                          jnp.asarray(step, dirs.dtype)) for axis, idx in groups)


#: The most bytes a `bounce_operator` keeps its segments' optical depths in (one
#: float32 per node and direction); a larger grid recomputes them in every sweep.
#: Kept, they make every sweep after the first about 1.5-2x cheaper (they depend on the
#: medium, not on the transfer swept).
OD_CACHE_BYTES = 600_000_000


def _groups(volume, res, dirs):
    d = np.asarray(dirs, np.float64)
    cell = (np.asarray(volume.bbox_max, np.float64) - np.asarray(volume.bbox_min, np.float64)) \
        / np.asarray(res)
    dom = np.argmax(np.abs(d) / cell, axis=1)
    return tuple((a, tuple(int(i) for i in np.nonzero(dom == a)[0]))
                 for a in range(3) if np.any(dom == a))


def bounce_operator(volume: Volume, resolution, *, directions: int = DEFAULT_DIRECTIONS,
                    step: float | None = None, rule: str = "fibonacci", dtype=jnp.float32,
                    cache: bool = True):
    """The bounce operator ``K`` (module docstring) on the cell-centred grid of
    ``resolution`` as a function ``t^{(n)} -> t^{(n+1)}`` of ``(gx, gy, gz, C)`` arrays:
    the sphere rule, its split by dominant axis and the albedo fixed once, so that a
    solver (`shfit.fields.msolve`) can apply it under a trace. With ``cache`` (and at
    most `OD_CACHE_BYTES` of them) the segments' optical depths are computed once here
    and reused by every application."""
    res = check_resolution(resolution)
    alpha = scalar_albedo(volume, "bounce")
    step = default_step(volume, step)
    dirs, w = sphere_rule(int(directions), rule, dtype)
    groups = _groups(volume, res, np.asarray(dirs))
    ods = None
    if cache and int(directions) * int(np.prod(res)) * 4 <= OD_CACHE_BYTES:
        ods = _ods_jit(volume, dirs, step, res, groups)

    def apply(transfer):
        if tuple(transfer.shape[:3]) != res:
            raise ValueError(f"bounce: the transfer's grid {tuple(transfer.shape[:3])} is"
                             f" not the operator's {res}")
        return _bounce_jit(volume, transfer, jnp.asarray(alpha, transfer.dtype),
                           dirs.astype(transfer.dtype), w.astype(transfer.dtype), step,
                           res, groups, ods)

    return apply


def bounce(volume: Volume, transfer: Float[Array, "gx gy gz C"], *,
           directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
           rule: str = "fibonacci") -> Float[Array, "gx gy gz C"]:
    """One application of the bounce operator (module docstring): ``t^{(n+1)}`` from
    ``t^{(n)}`` on the same cell-centred grid over the volume's box (any number of
    channels ``C``: SH coefficients, a sun channel)."""
    transfer = jnp.asarray(transfer)
    return bounce_operator(volume, transfer.shape[:3], directions=directions, step=step,
                           rule=rule, dtype=transfer.dtype, cache=False)(transfer)


def reduced_medium(volume: Volume, phase_g: float) -> Volume:
    """The similarity relation's reduced medium (module docstring, anisotropic phase):
    forward fraction ``f = max(g, 0)``, ``σ_t* = σ_t - f σ_s`` (``sigma_scale`` times
    ``1 - f α``) and ``σ_s* = (1 - f) σ_s`` (albedo ``α (1 - f) / (1 - f α)``), with the
    isotropic phase; the volume itself when ``f = 0``."""
    f = max(check_g(phase_g, "reduced_medium(phase_g)"), 0.0)
    if f == 0.0:
        return volume
    a = scalar_albedo(volume, "reduced_medium")
    return volume.replace(sigma_scale=float(volume.sigma_scale) * (1.0 - f * a),
                          albedo=a * (1.0 - f) / (1.0 - f * a))


class Bounces(NamedTuple):
    """The transfer of bounces ``2..N`` on a dense grid (`bounces_transfer`), each
    ``(gx, gy, gz, K[+1])`` (the last channel the direct sun's, when asked).

    ``diffuse``: ``Σ_{n=2..N} u^{(n)}``, rendered with the *isotropic* phase
    (`ms_image`); ``forward``: ``t* - t`` (and ``T* - T`` for the sun), the light
    carried forward by the phase's forward peak, rendered with the *HG* phase like
    single scattering (`ms_image` with ``phase_g``), or None when ``f = 0`` (``g <= 0``)
    or ``N = 1``; ``per_bounce``: each ``u^{(n)}``, ``n = 2..N``.
    """

    diffuse: Array
    forward: Array | None
    per_bounce: list
    solve: SolveInfo | None = None


def check_bounces(bounces, who: str = "bounces_transfer"):
    """``bounces`` as ``N >= 1`` or ``"all"``; a `ValueError` naming ``who`` else."""
    if bounces == "all":
        return "all"
    if isinstance(bounces, bool) or not isinstance(bounces, int | np.integer) \
            or bounces < 1:
        raise ValueError(f"{who}(bounces={bounces!r}): expected an integer >= 1 or"
                         " \"all\"")
    return int(bounces)


def bounces_transfer(volume: Volume, resolution, bands: int, bounces, *,
                     phase_g: float = 0.0, sun_dir=None,
                     directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                     rule: str = "fibonacci", first=None, solver: str = "gmres",
                     tol: float = 1e-3, max_iter: int = 200, start=None) -> Bounces:
    """The transfer of bounces ``2..N`` for any HG ``phase_g`` (module docstring), or
    of every bounce (``bounces = "all"``: ``(I − K*) x = K* t*`` solved to ``tol``,
    `shfit.fields.msolve`).

    Args:
        volume: the medium (scalar albedo).
        resolution: an int or ``(gx, gy, gz)`` (cell-centred nodes over the box).
        bands: SH bands; bounces: ``N >= 1`` (1 gives zeros: single scattering only)
            or ``"all"``.
        phase_g: the HG asymmetry in ``(-1, 1)``; ``g > 0`` uses the similarity
            relation (the reduced medium, `reduced_medium`), ``g <= 0`` the medium as it
            is with the isotropic phase for bounces ``2..N``.
        sun_dir: optional ``(3,)`` towards a direct sun: its bounces become one more
            channel (seeded by `shfit.transport.sun.sun_transmittance_grid` of the reduced
            medium; ``forward`` then holds ``T* - T`` too).
        directions, step, rule: the sphere rule and substep, as the dense grid's.
        first: the reduced medium's single-scattering transfer ``t*`` at the nodes
            (default `shfit.fields.dense.dense_grid_sweep` with the same rule and step).
        solver, tol, max_iter: for ``"all"``, `shfit.fields.msolve.solve_converged`'s.
        start: for ``"all"``, a coarser grid's `Bounces` (its ``diffuse``, trilinear at
            these nodes, starts the solve), or None.

    Returns:
        `Bounces`.
    """
    res = check_resolution(resolution)
    bounces = check_bounces(bounces)
    g = check_g(phase_g, "bounces_transfer(phase_g)")
    red = reduced_medium(volume, g)
    kw = dict(directions=directions, step=step, rule=rule)

    def seed(vol):
        t = dense_grid_sweep(vol, res, bands, **kw)
        if sun_dir is None:
            return t
        T = sun_transmittance_grid(vol, res, sun_dir, step=step)
        return jnp.concatenate([t, T.astype(t.dtype)[..., None]], axis=-1)

    if first is None:
        u = seed(red)
    else:
        u = jnp.asarray(first)
        if sun_dir is not None:
            T = sun_transmittance_grid(red, res, sun_dir, step=step)
            u = jnp.concatenate([u, T.astype(u.dtype)[..., None]], axis=-1)
    forward = None
    if red is not volume and bounces != 1:
        forward = u - seed(volume)
    K = bounce_operator(red, res, dtype=u.dtype, **kw)
    if bounces == "all":
        b = K(u)
        x0 = None
        if start is not None:
            pts = grid_points(volume, res).reshape(-1, 3)
            x0 = trilinear(start.diffuse, volume.bbox_min, volume.bbox_max,
                           pts.astype(u.dtype)).reshape(b.shape)
        x, info = solve_converged(K, b, x0=x0, solver=solver, tol=tol, max_iter=max_iter)
        return Bounces(x, forward, [b], info)
    total = jnp.zeros_like(u)
    per = []
    for _ in range(bounces - 1):
        u = K(u)
        per.append(u)
        total = total + u
    return Bounces(total, forward, per)


def multiple_scattering(volume: Volume, resolution, bands: int, bounces: int, *,
                        directions: int = DEFAULT_DIRECTIONS, step: float | None = None,
                        rule: str = "fibonacci", sun_T=None,
                        first=None) -> tuple[Array, list[Array]]:
    """The transfer of bounces ``2..N`` on a dense grid for the isotropic phase
    (`bounces_transfer` at ``g = 0``, whose ``forward`` is None).

    Args:
        volume: the medium (scalar albedo).
        resolution: an int or ``(gx, gy, gz)`` (cell-centred nodes over the box).
        bands: SH bands; bounces: ``N >= 1`` (1 gives zeros: single scattering only).
        directions, step, rule: the sphere rule and substep, as the dense grid's.
        sun_T: optional ``(gx, gy, gz)`` transmittance towards a direct sun at the nodes
            (`shfit.transport.sun.sun_transmittance_grid`): its bounces become one more channel.
        first: the single-scattering transfer at the nodes (default
            `shfit.fields.dense.dense_grid_sweep` with the same rule and step).

    Returns:
        ``(total, per_bounce)``: ``Σ_{n=2..N} t^{(n)}`` ``(gx, gy, gz, K[+1])`` and the
        list of each ``t^{(n)}`` (for the error each bounce removes).
    """
    res = check_resolution(resolution)
    bounces = check_bounces(bounces, "multiple_scattering")
    t = dense_grid_sweep(volume, res, bands, directions=directions, step=step, rule=rule) \
        if first is None else jnp.asarray(first)
    if sun_T is not None:
        t = jnp.concatenate([t, jnp.asarray(sun_T, t.dtype)[..., None]], axis=-1)
    out = bounces_transfer(volume, res, bands, bounces, directions=directions, step=step,
                           rule=rule, first=t)
    return out.diffuse, out.per_bounce


def ms_fields(volume: Volume, grid: Array, bands: int, *, sun=None):
    """A grid of bounce transfer (`Bounces`' ``diffuse`` or ``forward``,
    `multiple_scattering`'s ``total``) as fields: a `shfit.fields.base.DenseGrid` of its
    ``K`` SH channels and, with a direct ``sun``, a `shfit.transport.sun.SunGrid` of its sun
    channel (the renderer's sun term ``σ_s E p T``: with ``p = 1/(4π)`` the sun's
    diffuse bounces, with the HG ``p`` its forward part)."""

    K = bands * bands
    sky = DenseGrid(grid[..., :K], volume.bbox_min, volume.bbox_max)
    if sun is None:
        return sky, None
    if grid.shape[-1] != K + 1:
        raise ValueError(f"ms_fields: a sun needs the grid's sun channel ({K + 1} channels);"
                         f" got {grid.shape[-1]}")
    return sky, SunGrid(grid[..., K], volume.bbox_min, volume.bbox_max)
