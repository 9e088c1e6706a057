"""float16 storage of a Tucker field (``storage_dtype="float16"``, `shfit.fields.base`'
one mechanism: the stored attributes are named in ``_stored``, cast by
`shfit.fields.base.TransferField.astype`) and the bound on its error.

Core (scaled by ``s``) and factors are stored in float16 and evaluated in float32
(``s`` and the box stay float32). Each stored value ``x`` becomes ``x~`` with
``|x~ - x| <= FP16_UNIT_ROUNDOFF |x| + FP16_SUBNORMAL_ERROR`` (round to nearest: relative
``2^-11`` for normal numbers, absolute ``2^-25`` below ``2^-14``). A decompressed value
is a sum of products of five stored values, so its error is at most the same
contraction over ``|x| + δ(x)`` minus that over ``|x|`` (about ``5 * 2^-11`` times the
contraction of absolute values): `float16_error_bound`, checked in
tests/fields/test_tucker.py.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from shfit.fields.base import FP16_SUBNORMAL_ERROR, FP16_UNIT_ROUNDOFF

if TYPE_CHECKING:
    from shfit.fields.tucker._field import TuckerField


def float16_error_bound(field: TuckerField) -> np.ndarray:
    """Elementwise bound ``(g_x, g_y, g_z, C)`` (float64 numpy) on
    ``|field.astype("float16").decompress() - field.decompress()|`` in exact arithmetic:
    each stored value moves by at most ``δ(x) = FP16_UNIT_ROUNDOFF |x| +
    FP16_SUBNORMAL_ERROR``, so a sum of products of five stored values moves by at most
    the contraction of ``|x| + δ(x)`` minus that of ``|x|`` (times ``|scale|``)."""
    arrs = [np.asarray(a, np.float64) for a in (field.core, field.U_x, field.U_y, field.U_z,
                                                field.U_sh)]
    absd = [np.abs(a) for a in arrs]
    infl = [a + FP16_UNIT_ROUNDOFF * a + FP16_SUBNORMAL_ERROR for a in absd]

    def contract(c, ux, uy, uz, us):
        return np.einsum("abde,ia,jb,kd,ce->ijkc", c, ux, uy, uz, us, optimize=True)

    s = abs(float(field.scale))
    return s * (contract(*infl) - contract(*absd))
