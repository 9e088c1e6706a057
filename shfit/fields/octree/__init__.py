"""Octree-refined local polynomial fits: the local partition of unity with cells
refined where the weighted residual is (`fit_octree`, `OctreePoly`; docs/design.md,
"fields"; issue 11 item 2).

The model. A coarse lattice of root cells (``base`` cells on the long axis of the
occupancy box, others in proportion, as `shfit.fields.poly.fit_local`) is refined as an
octree: a leaf at level ``l`` is a box of size ``s_l = cell_size / 2^l`` at integer
position ``g`` of the level-``l`` lattice, centred at ``c = grid_lo + (g + 1/2) s_l``.
Each leaf carries one local polynomial (Legendre, the graded basis of
`shfit.fields.poly.poly_basis`, in ``u = (x - c) / s_l``) and one C1 bump, the tensor
product of the smooth hats ``b(x) = prod_i (1 - S(|x_i - c_i| / s_l))``, ``S(t) = 3t^2 -
2t^3``, whose support is the leaf's box enlarged by half its size on every side (the hat
of `shfit.fields.poly.LocalPoly`, two cells wide). The field is the normalised blend
``f(x) = sum_j b_j(x) p_j(x) / sum_j b_j(x)``: a partition of unity over leaves of any
mix of sizes. Where the leaves are of one size the bumps already sum to one, so a tree
that never split is `shfit.fields.poly.LocalPoly` on the same lattice. Inside the
leaves' union the denominator is at least ``(1 - S(1/2))^3 = 1/8`` (a point's own
leaf), so the blend is C1 wherever the bumps are, across level jumps included; a point
that no leaf's support reaches (empty space) gets the `background` global fit of degree
``<= 2``, as `shfit.fields.poly.LocalPoly` does.

The rooms:

- ``_field``: `OctreePoly`, its per-level candidate lookup, blend and storage facts
  (evaluation and rendering);
- ``_boxfit``: each box's windowed least squares and its held-out (leave-one-out)
  error and window mass, batched on device; the occupancy test;
- ``_build``: `fit_octree`, the root fits and the refinement rounds (the split rule),
  assembled into the tree tables; ``_checks``: its argument checks;
- ``_restriction``: `restriction`, a parent's polynomial in a child's coordinates (what
  a child too thin to fit inherits).

How the octree compares with the fixed lattice of `shfit.fields.poly.LocalPoly` in
image error, storage, precompute and render time: experiments/results/bench_speed_error.json
(the default scene), experiments/results/bench_speed_error_wdas.json (the Disney cloud)
and experiments/results/bench_paper.json (the paper's scenes), their ``octree`` and
``local`` rows. It renders
slower than the lattice: a sample looks up ``8 (depth + 1)`` candidate leaves, against
`shfit.fields.poly.LocalPoly`'s 8. The defaults (`DEFAULT_BASE_CELLS` 3,
`DEFAULT_MAX_CELLS` 512, `DEFAULT_MARGIN` 1.5, `DEFAULT_MAX_DEPTH` 3) were chosen on the
default scene (configs/default.toml) at about the lattice's storage (``margin`` 1.5: 15
samples for the 10 terms of degree 2; conditioning is checked on its own); before
children could inherit (a split then needed every child to fit), refinement stalled on
the cloud's fringe.
"""

from shfit.fields.octree._boxfit import BATCH_SLOTS as BATCH_SLOTS
from shfit.fields.octree._boxfit import LEVERAGE_MAX as LEVERAGE_MAX
from shfit.fields.octree._build import DEFAULT_BASE_CELLS as DEFAULT_BASE_CELLS
from shfit.fields.octree._build import DEFAULT_MARGIN as DEFAULT_MARGIN
from shfit.fields.octree._build import DEFAULT_MAX_CELLS as DEFAULT_MAX_CELLS
from shfit.fields.octree._build import DEFAULT_MAX_DEPTH as DEFAULT_MAX_DEPTH
from shfit.fields.octree._build import ERR_FLOOR as ERR_FLOOR
from shfit.fields.octree._build import SPLIT_FRACTION as SPLIT_FRACTION
from shfit.fields.octree._build import SPLIT_GAIN as SPLIT_GAIN
from shfit.fields.octree._build import fit_octree as fit_octree
from shfit.fields.octree._checks import MAX_DEPTH as MAX_DEPTH
from shfit.fields.octree._field import TOPK_FRACTION as TOPK_FRACTION
from shfit.fields.octree._field import OctreePoly as OctreePoly
from shfit.fields.octree._restriction import restriction as restriction

__all__ = [
    "OctreePoly",
    "fit_octree",
    "restriction",
    "DEFAULT_BASE_CELLS",
    "DEFAULT_MAX_DEPTH",
    "DEFAULT_MAX_CELLS",
    "DEFAULT_MARGIN",
    "SPLIT_FRACTION",
    "LEVERAGE_MAX",
    "TOPK_FRACTION",
    "SPLIT_GAIN",
    "ERR_FLOOR",
    "BATCH_SLOTS",
    "MAX_DEPTH",
]
