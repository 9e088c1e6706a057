"""Multiple scattering on a dense grid (shfit.fields.multiscatter).

Invariants: one bounce of a constant source in a homogeneous box (with empty borders)
equals an independent fine march of ``∫ e^{-τ} S ds`` over the sphere rule, up to the
sweep's interpolation error; ``N = 1`` adds nothing; each bounce is smaller
than the last by about the albedo times the chance to scatter again; an RGB albedo is
refused. Bounces of a homogeneous ball under a constant light equal an independent
radial (1D) transport solve bounce by bounce; the HG similarity relation's reduced
medium, the split into forward and diffuse parts, its limit ``g = 0`` and its thin-medium
limit (the second order's fluence does not depend on the phase). The comparison with
Mitsuba 3 (``volpath`` with ``max_depth = N + 1``) is in tests/interop/test_mitsuba.py.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial.legendre import leggauss

from shfit.core.sh import sphere_rule
from shfit.core.volume import Volume
from shfit.fields import multiscatter as ms
from shfit.fields.dense import grid_points
from shfit.scene.scenes import gaussian_blob


def _padded_box(sigma, albedo, n=16, margin=3):
    """A box of density one with ``margin`` empty voxels all round (a cloud's box has
    empty borders: the sweeps clamp landing points to the outermost nodes, exact only
    where the density there is zero, as for the dense transfer)."""
    d = np.zeros((n, n, n), np.float32)
    d[margin:-margin, margin:-margin, margin:-margin] = 1.0
    return Volume(d, (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), sigma, albedo)


def _march_reference(vol, x, dirs, source, n=240):
    """``I(x, ω) = ∫ e^{-τ} S ds`` by a fine midpoint rule in numpy float64, with the
    independent trilinear lookup of tests/helpers.py (``S = source * ρ``)."""
    from helpers import np_trilinear

    lo, hi = np.asarray(vol.bbox_min, float), np.asarray(vol.bbox_max, float)
    rho = np.asarray(vol.density, np.float64)
    out = np.zeros((x.shape[0], dirs.shape[0]))
    L = float(np.linalg.norm(hi - lo))
    h = L / n
    s = (np.arange(n) + 0.5) * h
    for j, d in enumerate(dirs):
        p = x[:, None, :] + s[None, :, None] * d  # (m, n, 3)
        r = np_trilinear(rho, lo, hi, p.reshape(-1, 3)).reshape(p.shape[:2])
        sig = float(vol.sigma_scale) * r
        tau = np.cumsum(sig, axis=1) * h - 0.5 * sig * h  # optical depth to the midpoint
        out[:, j] = np.sum(np.exp(-tau) * source * r, axis=1) * h
    return out


#: Short characteristics on a 16^3 grid: the source linear and the transmittance exact
#: along each segment, the landing point bilinear in the next slice (numerical
#: diffusion across the direction, O(h) over the sweep, largest at the medium's edges).
#: Measured relative to the largest value: max 5.2e-2, RMS 1.5e-2 (16 directions).
TOL_MAX, TOL_RMS = 8e-2, 2e-2


def test_one_bounce_of_a_constant_source_in_a_homogeneous_box():
    sigma, albedo, D = 2.0, 0.8, 16
    vol = _padded_box(sigma, albedo)
    t = jnp.full((16, 16, 16, 1), 4 * math.pi, jnp.float32)  # S = σ_s t / 4π = σ_s ρ
    got = np.asarray(ms.bounce(vol, t, directions=D))[..., 0].reshape(-1)
    x = np.asarray(grid_points(vol, 16), np.float64).reshape(-1, 3)
    dirs, w = (np.asarray(a, np.float64) for a in sphere_rule(D))
    expect = _march_reference(vol, x, dirs, albedo * sigma) @ w
    err = (got - expect) / expect.max()
    assert np.abs(err).max() <= TOL_MAX and np.sqrt(np.mean(err**2)) <= TOL_RMS


def test_bounces_shrink_and_one_bounce_adds_nothing():
    vol = gaussian_blob(16, sigma_scale=8.0, albedo=0.99).volume
    total1, per1 = ms.multiple_scattering(vol, 16, 1, 1, directions=32)
    assert per1 == [] and float(jnp.abs(total1).max()) == 0.0
    total, per = ms.multiple_scattering(vol, 16, 1, 4, directions=32)
    m = [float(jnp.mean(p[..., 0])) for p in per]
    assert len(per) == 3 and all(v > 0 for v in m)
    # each bounce keeps at most the albedo of the last one's light
    assert m[1] < 0.99 * m[0] and m[2] < 0.99 * m[1]
    np.testing.assert_allclose(np.asarray(total), np.asarray(sum(per)), rtol=1e-6)


def test_rgb_albedo_is_refused():
    vol = gaussian_blob(8, albedo=(0.9, 0.8, 0.7)).volume
    with pytest.raises(ValueError, match="scalar albedo"):
        ms.multiple_scattering(vol, 8, 1, 2, directions=8)


def test_reduced_medium():
    vol = gaussian_blob(8, sigma_scale=8.0, albedo=0.99).volume
    assert ms.reduced_medium(vol, 0.0) is vol and ms.reduced_medium(vol, -0.3) is vol
    red = ms.reduced_medium(vol, 0.6)
    a, g = 0.99, 0.6
    # sigma_t* = sigma_t - g sigma_s, sigma_s* = (1 - g) sigma_s
    assert math.isclose(float(red.sigma_scale), 8.0 * (1 - g * a), rel_tol=1e-6)  # float32 storage
    sig_s_red = float(red.sigma_scale) * ms.scalar_albedo(red)
    assert math.isclose(sig_s_red, 8.0 * a * (1 - g), rel_tol=1e-6)  # float32 storage
    with pytest.raises(ValueError, match="phase_g"):
        ms.reduced_medium(vol, 1.0)


def test_bounces_at_g0_are_the_isotropic_ones_and_g_splits():
    # 16^3, 32 directions: the bounce kernel compiled for test_bounces_shrink_... (1 + 1
    # channels here)
    n = 16
    vol = gaussian_blob(n, sigma_scale=8.0, albedo=0.99).volume
    sun = (0.3, -0.5, 0.6)
    from shfit.transport.sun import sun_transmittance_grid

    T = sun_transmittance_grid(vol, n, sun)
    total, per = ms.multiple_scattering(vol, n, 1, 3, directions=32, sun_T=T)
    b0 = ms.bounces_transfer(vol, n, 1, 3, directions=32, sun_dir=sun)
    assert b0.forward is None and len(b0.per_bounce) == 2
    np.testing.assert_allclose(np.asarray(b0.diffuse), np.asarray(total), rtol=1e-6,
                               atol=1e-7)
    b = ms.bounces_transfer(vol, n, 1, 3, phase_g=0.6, directions=32, sun_dir=sun)
    red = ms.reduced_medium(vol, 0.6)
    t_red = ms.dense_grid_sweep(red, n, 1, directions=32)
    t = ms.dense_grid_sweep(vol, n, 1, directions=32)
    # forward = t* - t (SH and sun), >= 0 (sigma_t* <= sigma_t)
    np.testing.assert_allclose(np.asarray(b.forward[..., :1]), np.asarray(t_red - t),
                               atol=1e-6)
    T_red = sun_transmittance_grid(red, n, sun)
    np.testing.assert_allclose(np.asarray(b.forward[..., 1]), np.asarray(T_red - T),
                               atol=1e-6)
    assert float(b.forward.min()) >= -1e-6
    # the diffuse bounces: K* iterated on t*, the reduced medium's own bounces
    u2 = ms.bounce(red, jnp.concatenate([t_red, T_red[..., None]], -1), directions=32)
    np.testing.assert_allclose(np.asarray(b.per_bounce[0]), np.asarray(u2), rtol=1e-5,
                               atol=1e-7)
    # g < 0: the isotropic bounces of the medium as it is, no forward part
    bn = ms.bounces_transfer(vol, n, 1, 3, phase_g=-0.3, directions=32, sun_dir=sun)
    assert bn.forward is None
    np.testing.assert_allclose(np.asarray(bn.diffuse), np.asarray(total), rtol=1e-6,
                               atol=1e-7)
    # one bounce: nothing, whatever g
    b1 = ms.bounces_transfer(vol, n, 1, 1, phase_g=0.6, directions=32)
    assert b1.forward is None and float(jnp.abs(b1.diffuse).max()) == 0.0


#: Thin medium (a cube of optical half-width 0.05): the second order's fluence is
#: ``∫dω ∫ds σ_s ∫ L p dω'`` with ``∫ p dω' = 1`` for every phase, so bounce 2 under the
#: similarity relation (forward + diffuse) equals the isotropic one up to ``O(τ)``
#: relative terms, the forward part carries ``f = g`` of it, and bounce 2 over single
#: scattering at the centre is ``σ_s ⟨ℓ⟩`` (``ℓ`` the distance to the cube's surface,
#: averaged over directions) up to ``O(τ)``: one bounce dominates. Measured (16^3, 32
#: directions): HG against isotropic 4e-3 relative, forward share 0.596, ratio against
#: ``σ_s ⟨ℓ⟩`` 0.96 (the box's trilinear edge and ``O(τ)``).
THIN_TAU = 0.05
THIN_REL = 3 * THIN_TAU


def test_thin_medium_one_bounce_dominates_and_phase_drops_out():
    n, a = 16, 5 / 8  # density one on 10 of 16 voxels: half-width 5/8
    sigma = THIN_TAU / a
    vol = _padded_box(sigma, 1.0, n=n, margin=3)
    c = (slice(7, 9),) * 3
    iso = ms.bounces_transfer(vol, n, 1, 2, directions=32)
    hg = ms.bounces_transfer(vol, n, 1, 2, phase_g=0.6, directions=32)
    single = ms.dense_grid_sweep(vol, n, 1, directions=32)
    b_iso = float(jnp.mean(iso.diffuse[c][..., 0]))
    b_hg = float(jnp.mean(hg.diffuse[c][..., 0] + hg.forward[c][..., 0]))
    s1 = float(jnp.mean(single[c][..., 0]))
    rng = np.random.default_rng(0)
    w = rng.normal(size=(200000, 3))
    mean_len = float(np.mean(a / np.abs(w / np.linalg.norm(w, axis=1, keepdims=True)).max(1)))
    assert abs(b_iso / s1 - sigma * mean_len) <= THIN_REL * sigma * mean_len, (
        b_iso / s1, sigma * mean_len)
    assert abs(b_hg - b_iso) <= THIN_REL * b_iso, (b_hg, b_iso)
    share = float(jnp.mean(hg.forward[c][..., 0])) / b_hg
    assert abs(share - 0.6) <= THIN_REL, share


def _radial_solve(R, sigma, albedo, radii, bounces, n_mu=48, n_s=400, n_r=200):
    """Fluence per bounce ``φ^{(n)}(r)`` of a homogeneous ball (radius ``R``, ``σ_t =
    sigma``) under a constant unit light, by a 1D radial transport solve independent of
    the grid code: ``φ^{(1)}(r) = ∫ dω e^{-σ s_exit}``, ``φ^{(n+1)}(r) = ∫ dω ∫_0^{s_exit}
    e^{-σ s} σ_s φ^{(n)}(|x + sω|) / (4π) ds`` with ``dω = 2π dμ`` (azimuthal symmetry),
    Gauss-Legendre in ``μ``, midpoint in ``s``, ``φ`` linear on ``n_r`` radii, numpy
    float64."""
    mu, wmu = leggauss(n_mu)
    rg = np.linspace(0.0, R, n_r)

    def exit_len(r):
        return -r[:, None] * mu + np.sqrt(np.maximum(R * R - (r[:, None] ** 2) * (1 - mu ** 2), 0))

    def direct(r):
        return 2 * np.pi * (np.exp(-sigma * exit_len(r)) @ wmu)

    def apply(phi_grid, r):
        L = exit_len(r)  # (nr, nmu)
        u = (np.arange(n_s) + 0.5) / n_s
        s = L[..., None] * u  # (nr, nmu, ns)
        rr = np.sqrt(r[:, None, None] ** 2 + s ** 2 + 2 * r[:, None, None] * s * mu[None, :, None])
        f = np.exp(-sigma * s) * albedo * sigma * np.interp(rr, rg, phi_grid) / (4 * np.pi)
        return 2 * np.pi * ((f.mean(-1) * L) @ wmu)

    phi_g, out = direct(rg), []
    for _ in range(bounces - 1):
        phi_g = apply(phi_g, rg)
        out.append(np.interp(radii, rg, phi_g))
    return out


#: The ball's bounces against the radial solve: interior nodes (radius <= R - 2 voxels,
#: away from the voxelised, trilinear edge), relative to the largest value of each bounce.
#: The sweep's diffusion and the staircase ball (its volume is the voxels', the solve's
#: the sphere's: a bias upwards) give measured max 9.6e-2, 7.7e-2, 5.0e-2 for bounces 2,
#: 3, 4 (mean +9.1%, +6.6%, +2.7%; 32 directions, 16^3 grid; 3.7e-2, 2.9e-2, 2.0e-2 at
#: 32^3). The bounce sweep interpolates the mean source along the ray, ``I / (1 − T)``
#: (`shfit.fields.multiscatter`), which conserves a uniform field exactly; interpolating
#: the radiance itself measured 7.3e-2, 5.8e-2, 2.6e-2 here (mean +6.8%, +4.0%, +0.1%)
#: but lost 0.6% of the light at every bounce, which the staircase's bias hid here and
#: the converged sum compounded (-9.5% of the bounce light against Mitsuba on the
#: procedural cloud, +0.5% now). The tolerance is the largest measured error plus 25%.
#: Sensitivity: this grid (albedo 0.8) against the radial solve at albedo 0.7 is off by
#: 23%, 37%, 53%.
BALL_TOL = 1.2e-1


def test_homogeneous_ball_bounces_match_radial_solve():
    n, R, sigma, albedo = 16, 0.7, 3.0, 0.8
    x = np.asarray(grid_points(Volume(np.zeros((n, n, n), np.float32), (-1.0,) * 3,
                                      (1.0,) * 3), n), np.float64)
    r = np.linalg.norm(x, axis=-1)
    vol = Volume((r <= R).astype(np.float32), (-1.0,) * 3, (1.0,) * 3, sigma, albedo)
    b = ms.bounces_transfer(vol, n, 1, 4, directions=32)
    inner = r <= R - 2 * (2.0 / n)
    ref = _radial_solve(R, sigma, albedo, r[inner], 4)
    for ours, theirs in zip(b.per_bounce, ref, strict=True):
        phi = math.sqrt(4 * math.pi) * np.asarray(ours[..., 0], np.float64)[inner]
        err = np.abs(phi - theirs).max() / theirs.max()
        assert err <= BALL_TOL, err


#: A medium of albedo 1 in a uniform, isotropic light stays in equilibrium with it: the
#: radiance is the light's everywhere, inside the medium and out, whatever its shape
#: and density (nothing is absorbed, and a uniform radiance field is a solution of the
#: transport equation with that boundary condition). With a constant light of
#: radiance 1 the converged transfer ``t + Σ u`` then has the DC coefficient
#: ``∫ Y_0 dω = √(4π)`` at every node: an analytic answer that does not come from our
#: sweep. The bounce sweep is built to keep it (it interpolates the mean source
#: ``I / (1 − T)`` with the visibility sweep's own optical depth, so ``t + K c = c``
#: node by node to float32 round-off), so what is left is the solve's: residual 1e-5,
#: measured max |1 - L| 6.7e-6 (16^3, 32 directions). The tolerance: 10x the residual.
#: Sensitivity: interpolating the radiance instead (the sweep before this check) is
#: 2.6e-2 off, albedo 0.99 5.0e-2, N = 8 bounces 0.12.
EQUILIBRIUM_TOL = 1e-4


def _ball(n, R, sigma, albedo):
    x = np.asarray(grid_points(Volume(np.zeros((n, n, n), np.float32), (-1.0,) * 3,
                                      (1.0,) * 3), n), np.float64)
    r = np.linalg.norm(x, axis=-1)
    return Volume((r <= R).astype(np.float32), (-1.0,) * 3, (1.0,) * 3, sigma, albedo), r


def test_albedo_one_stays_in_equilibrium_with_a_uniform_light():
    n = 16
    vol, _ = _ball(n, 0.7, 3.0, 1.0)
    t = ms.dense_grid_sweep(vol, n, 1, directions=32)
    b = ms.bounces_transfer(vol, n, 1, "all", directions=32, first=t, tol=1e-5)
    assert b.solve.converged and b.solve.residual <= 1e-5
    L = np.asarray(t[..., 0] + b.diffuse[..., 0], np.float64) / math.sqrt(4 * math.pi)
    assert np.abs(L - 1).max() <= EQUILIBRIUM_TOL, np.abs(L - 1).max()


#: Krylov and Neumann sums of the same operator agree to their tolerance: both solve
#: ``(I − K) x = b`` to the relative residual ``tol``, so each is within ``tol / (1 − ρ)``
#: of the solution (``ρ`` the spectral radius; at albedo 0.99 on this blob the bounces
#: shrink by 0.7 or less, so ``1/(1 − ρ) <= 3.4``); relative to the largest value, on the
#: channel-normalised residual, 1e-3 x 3.4 x 2 (the two solves) plus float32 round-off.
KRYLOV_NEUMANN_TOL = 7e-3


def test_krylov_and_neumann_sums_agree():
    vol = gaussian_blob(16, sigma_scale=8.0, albedo=0.99).volume
    sun = (0.3, -0.5, 0.6)
    out = {s: ms.bounces_transfer(vol, 16, 1, "all", directions=32, sun_dir=sun, solver=s)
           for s in ("gmres", "neumann", "extrapolated")}
    ref = np.asarray(out["neumann"].diffuse)
    for s, b in out.items():
        assert b.solve.converged and b.solve.residual <= 1e-3, (s, b.solve)
        got = np.asarray(b.diffuse)
        for c in range(ref.shape[-1]):  # each SH channel and the sun's
            err = np.abs(got[..., c] - ref[..., c]).max() / np.abs(ref[..., c]).max()
            assert err <= KRYLOV_NEUMANN_TOL, (s, c, err)
    # Krylov needs fewer sweeps than the plain sum
    assert out["gmres"].solve.sweeps < out["neumann"].solve.sweeps
    # "all" is the limit of N bounces: 24 leave ρ^23 / (1 − ρ) <= 1e-3 of it
    n24 = ms.bounces_transfer(vol, 16, 1, 24, directions=32, sun_dir=sun)
    err = np.abs(np.asarray(n24.diffuse) - ref).max() / np.abs(ref).max()
    assert err <= KRYLOV_NEUMANN_TOL, err


def test_relighting_a_converged_transfer_equals_resolving_under_the_light():
    """The converged transfer is linear in the light: ``Σ_k l_k x_k`` (the transfer
    solved once, relit) equals the solve of ``(I − K) y = K (Σ_k l_k t_k)`` (one channel,
    the light's own), to the solves' tolerance (Krylov iterates are not linear in the
    right-hand side, so the two agree to ``tol / (1 − ρ)``, not to round-off)."""
    vol = gaussian_blob(16, sigma_scale=8.0, albedo=0.99).volume
    t = ms.dense_grid_sweep(vol, 16, 2, directions=32)
    b = ms.bounces_transfer(vol, 16, 2, "all", directions=32, first=t, tol=1e-4)
    rng = np.random.default_rng(3)
    for _ in range(2):
        light = jnp.asarray(rng.normal(size=4), jnp.float32).at[0].set(3.0)
        relit = np.asarray(b.diffuse @ light)
        direct = ms.bounces_transfer(vol, 16, 1, "all", directions=32,
                                     first=(t @ light)[..., None], tol=1e-4)
        err = np.abs(relit - np.asarray(direct.diffuse[..., 0])).max() / np.abs(relit).max()
        assert err <= 2 * 1e-4 * 3.4 + 1e-5, err


def test_an_unconverged_solve_keeps_its_best_iterate():
    vol = gaussian_blob(16, sigma_scale=8.0, albedo=0.99).volume
    b = ms.bounces_transfer(vol, 16, 1, "all", directions=32, tol=1e-6, max_iter=3,
                            solver="gmres")
    info = b.solve
    assert not info.converged and info.sweeps <= 3
    assert info.residual == pytest.approx(min(info.history), rel=1e-6)
    assert 1e-6 < info.residual < 1.0
    with pytest.raises(ValueError, match="bounces='some'"):
        ms.bounces_transfer(vol, 16, 1, "some", directions=32)
