"""Work shared over the devices of a mesh: JAX's own SPMD (``jax.shard_map``), no
scheduler of ours (docs/design.md, "Scale and devices").

A run enters `use_mesh` with a one-axis ``jax.sharding.Mesh`` named `AXIS`
(`shfit.app.parallel.devices_for`); the chunked kernels read it at trace time
(`shards`). With no mesh, a mesh of one device, or inside a ``shard_map`` already (the
axis is manual there), `shards` is 1 and `map_chunks` / `sum_chunks` are exactly
``lax.map`` / ``lax.scan``: the same ops as before, bit for bit. With ``D > 1`` devices
the chunk axis (padded by the caller to a multiple of ``D``, `sharded_chunks`) is split
into ``D`` contiguous blocks, each device runs its block with the same ``lax.map`` /
``lax.scan`` under ``jax.shard_map``, and a sum is finished by one ``psum`` (only its
order of additions changes: float32 round-off).

Why not ``jax.set_mesh``: under it (JAX 0.10.2) every value traced inside a jit carries
the context mesh in its type, and indexing such a value closed over by a ``shard_map``
body fails ("Context mesh ... Manual ... should match the mesh of sharding ... Auto",
``jnp`` indexing's gather); the kernels close over their volume, grids and directions
everywhere. `use_mesh` instead enters the mesh's own context (``with mesh:``, JAX's
older form, its deprecation warning silenced here): part of the trace context, so a jit
traced for one device count is never reused for another, while values keep
mesh-free types; ``shard_map`` is given the mesh explicitly.
"""

from __future__ import annotations

import contextlib
import contextvars
import warnings

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

__all__ = ["AXIS", "use_mesh", "current_mesh", "shards", "sharded_chunks", "pad_to_shards",
           "map_chunks", "sum_chunks", "sharded"]

#: The name of the one mesh axis the work is sharded over.
AXIS = "devices"

_MESH: contextvars.ContextVar[Mesh | None] = contextvars.ContextVar("shfit_mesh", default=None)


@contextlib.contextmanager
def use_mesh(mesh: Mesh | None):
    """The block in which the chunked kernels shard over ``mesh`` (a ``Mesh`` with the
    axis `AXIS`; None: one device, nothing entered)."""
    if mesh is None:
        yield
        return
    if AXIS not in mesh.axis_names:
        raise ValueError(f"mesh axes {mesh.axis_names}: expected an axis named {AXIS!r}")
    token = _MESH.set(mesh)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        mesh.__enter__()  # the trace-context key (module docstring)
    try:
        yield
    finally:
        mesh.__exit__(None, None, None)
        _MESH.reset(token)


def current_mesh() -> Mesh | None:
    """The mesh of the enclosing `use_mesh`, or None."""
    return _MESH.get()


def shards() -> int:
    """Devices the chunked work is split over: the size of axis `AXIS` of the mesh in
    context (`use_mesh`), 1 without one or inside a ``shard_map`` over it."""
    mesh = _MESH.get()
    if mesh is None or AXIS in jax.sharding.get_abstract_mesh().manual_axes:
        return 1
    return int(mesh.shape[AXIS])


def sharded_chunks(n_chunks: int) -> int:
    """``n_chunks`` rounded up to a multiple of `shards` (itself with one device)."""
    d = shards()
    return -(-int(n_chunks) // d) * d


def pad_to_shards(a, fill=None):
    """``a`` ``(n, ...)`` padded at the end to a multiple of `shards` rows, with ``fill``
    (a constant: a zero weight) or copies of row 0 when ``fill`` is None."""
    pad = sharded_chunks(a.shape[0]) - a.shape[0]
    if not pad:
        return a
    tail = (jnp.full((pad,) + a.shape[1:], fill, a.dtype) if fill is not None
            else jnp.broadcast_to(a[:1], (pad,) + a.shape[1:]))
    return jnp.concatenate([a, tail], 0)


def sharded(fn, out_specs, *args):
    """``fn(*args)`` under ``jax.shard_map`` over `AXIS`, every leaf of ``args`` split
    along its leading axis (a multiple of `shards`); ``out_specs``: ``"split"`` (outputs
    concatenated along the leading axis) or ``"summed"`` (``fn`` returns per-device
    partial sums, added by one ``psum``; replicated). Over several processes a split
    result is gathered onto every device as well (each host can then read it whole).

    The floating-point values ``fn`` closes over (a volume's density, a grid, the
    directions) are passed in explicitly, replicated (``jax.closure_convert``): a value
    closed over by a ``shard_map`` body that carries a mesh in its type (the output of an
    earlier sharded step) cannot be indexed inside it in JAX 0.10.2."""
    mesh = _MESH.get()
    d = int(mesh.shape[AXIS])
    local = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((a.shape[0] // d,) + a.shape[1:], a.dtype), args)
    conv, consts = jax.closure_convert(lambda *a: fn(*a), *local)
    n = len(args)
    split = PartitionSpec(AXIS)
    if out_specs == "summed":
        def body(*a):
            return jax.lax.psum(conv(*a), AXIS)
        out = PartitionSpec()
    elif jax.process_count() > 1:
        # over several hosts a split result is gathered onto every device, so that each
        # process can read all of it (a host reads only its own devices' shards)
        def body(*a):
            return jax.tree_util.tree_map(
                lambda o: jax.lax.all_gather(o, AXIS, tiled=True), conv(*a))
        out = PartitionSpec()
    else:
        body, out = conv, split
    specs = (split,) * n + (PartitionSpec(),) * len(consts)
    return jax.shard_map(body, mesh=mesh, in_specs=specs, out_specs=out,
                         check_vma=False)(*args, *consts)


def map_chunks(fn, args):
    """``jax.lax.map(fn, args)`` over the leading (chunk) axis of the PyTree ``args``,
    each device mapping its own block of chunks when `shards` > 1 (the chunk count must
    then be a multiple of it: `sharded_chunks`)."""
    if shards() == 1:
        return jax.lax.map(fn, args)
    return sharded(lambda a: jax.lax.map(fn, a), "split", args)


def sum_chunks(body, init, xs):
    """``jax.lax.scan(body, init, xs)[0]`` for a ``body(carry, x) -> carry`` that adds
    chunk ``x``'s contribution to the carry, ``init`` the zero of that sum: with
    `shards` > 1 each device scans its own block of chunks from ``init`` and the partial
    sums are added by one ``psum`` (the chunk count a multiple of `shards`)."""
    def scan(a):
        carry, _ = jax.lax.scan(lambda c, x: (body(c, x), None), init, a)
        return carry

    if shards() == 1:
        return scan(xs)
    return sharded(scan, "summed", xs)
