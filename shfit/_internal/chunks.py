"""The one chunked map: work over the leading (point or pixel) axis in fixed chunks
with padding, so one compile serves any size, memory stays bounded and results do not
depend on the chunk size (docs/design.md, "Pipeline"). No Python loop over points."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shfit._internal.parallel import map_chunks, sharded_chunks, shards, sum_chunks

__all__ = ["num_chunks", "pad_chunks", "chunked_map", "chunked_sum", "bucket", "pad_rows"]


def num_chunks(n: int, chunk: int) -> int:
    """How many chunks of ``chunk`` rows cover ``n`` rows (at least one)."""
    return max(1, -(-n // chunk))


def pad_chunks(a, chunk: int, fill=None):
    """``a`` ``(n, ...)`` as ``(num_chunks, chunk, ...)``: padded at the end with
    ``fill`` (a constant), or with copies of row 0 when ``fill`` is None (padding rows
    are then real inputs, so nothing in them can go NaN). Under a mesh of ``D > 1``
    devices (`shfit._internal.parallel`) the chunk count is rounded up to a multiple of
    ``D`` with the same padding."""
    n = a.shape[0]
    n_ch = num_chunks(n, chunk)
    if shards() > 1:
        n_ch = sharded_chunks(n_ch)
    pad = n_ch * chunk - n
    if pad:
        tail = (jnp.full((pad,) + a.shape[1:], fill, a.dtype) if fill is not None
                else jnp.broadcast_to(a[:1], (pad,) + a.shape[1:]))
        a = jnp.concatenate([a, tail], 0)
    return a.reshape((n_ch, chunk) + a.shape[1:])


def chunked_map(fn, points, chunk: int, *extra):
    """``fn(points_chunk, *extra_chunks)`` over padded chunks of the leading axis
    (`jax.lax.map`, padding repeats row 0), results (a PyTree of arrays with a leading
    chunk axis) concatenated and cut back to ``n`` rows. Under a mesh of ``D > 1``
    devices each device maps its own block of chunks
    (`shfit._internal.parallel.map_chunks`); the rows are independent, so the result is
    the one-device one."""
    n = points.shape[0]
    args = (pad_chunks(points, chunk),) + tuple(pad_chunks(e, chunk) for e in extra)
    n_ch = args[0].shape[0]
    out = map_chunks(lambda xs: fn(*xs), args)
    return jax.tree_util.tree_map(lambda o: o.reshape((n_ch * chunk,) + o.shape[2:])[:n], out)


def chunked_sum(body, init, chunked):
    """``jax.lax.scan`` of ``body(carry, chunk) -> carry`` over the chunk axis of
    ``chunked`` (a PyTree from `pad_chunks`, padding contributing nothing) from the zero
    ``init``: a sum over chunks (a Gram matrix and its right-hand side). Under a mesh of
    ``D > 1`` devices each device sums its own block and one ``psum`` adds the partial
    sums (`shfit._internal.parallel.sum_chunks`): equal to float32 round-off."""
    return sum_chunks(body, init, chunked)


#: Sizes per octave `bucket` rounds to (8: padding costs at most 1/8 of the work).
BUCKETS_PER_OCTAVE = 8


def bucket(n: int, quantum: int = 1) -> int:
    """The row count a jitted entry point compiles for when asked for ``n`` rows: ``n``
    rounded up to a multiple of ``q = max(quantum, 2**(bit_length(n) - 4))``, i.e. one of
    `BUCKETS_PER_OCTAVE` sizes per octave. Counts that differ a little (samples, probes,
    cells) then share one compiled program, for at most 1/8 more work plus less than one
    ``quantum`` of padding (docs/design.md, "Pipeline")."""
    n = max(int(n), 1)
    q = max(int(quantum), 1 << max(n.bit_length() - 4, 0))
    return -(-n // q) * q


def pad_rows(a, size: int, fill=None):
    """``a`` ``(n, ...)`` padded at the end to ``size`` rows, with ``fill`` (a constant)
    or copies of row 0 when ``fill`` is None; ``a`` itself when ``size == n``."""
    pad = int(size) - a.shape[0]
    if pad <= 0:
        return a
    tail = (jnp.full((pad,) + a.shape[1:], fill, a.dtype) if fill is not None
            else jnp.broadcast_to(a[:1], (pad,) + a.shape[1:]))
    return jnp.concatenate([a, tail], 0)
