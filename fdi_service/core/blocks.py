"""The fused model's sums of gradient products, block by block (large grids).

A ship's samples weigh only the rules of the filters that track it (the masked TS weights,
:func:`fdi_service.core.fusion.weights`): its gradient of the fused output, and its primary
residual, are exactly zero in the columns of every other rule. So sum_k J_k^T J_k and
sum_k H_k H_k^T are block-sparse: rule l meets rule l' only where some ship is weighed by
both. The dense products cost O(n C p^2) per step, p = 23 L on the ship model's 3 channels
(p = 1,472 on an 8 x 8 grid: 650 MFlop for 100 ships); these cost one BLAS product per set of rules
that weigh some ships, over that set's r k columns (r the rules, k a rule's columns): the
sets are few (the ships of one stretch of sea share one) and r does not grow with L. The
result is the dense product's, to rounding.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["BLOCK_SUMS_FROM", "block_gram", "block_outer", "rule_table"]

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
#: fused parameters from which the sums are made block by block; below, the dense BLAS
#: products are faster: measured so up to 8 x 8 (p = 1,104: 1.41 s against 0.91 s per
#: window, benchmarks.large_grids), where a ship of the simulator is weighed by about half
#: the rules of its neighbourhood. Read at each call (a benchmark or test sets it).
BLOCK_SUMS_FROM = 2000


def rule_table(columns: list[IntArray], p: int) -> IntArray:
    """Each rule's columns, (L, k_max), padded with ``p`` (a zero column appended)."""
    k = max((c.size for c in columns), default=0)
    out = np.full((len(columns), k), p, dtype=np.intp)
    for l, c in enumerate(columns):
        out[l, : c.size] = c
    return out


def _groups(w: Array, table: IntArray) -> list[tuple[IntArray, IntArray]]:
    """The ships by the set of rules that weigh them: (ships, the set's columns)."""
    act = w > 0
    sets, inverse = np.unique(act, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    out = []
    for i, rules in enumerate(sets):
        if not rules.any():
            continue
        out.append((np.flatnonzero(inverse == i), table[rules].ravel()))  # padded with p
    return out


def block_gram(g: Array, w: Array, table: IntArray) -> Array:
    """sum over ships and channels of g^T g, (p, p), for gradients g (m, C, p) that vanish
    outside the columns of each ship's rules (``w`` (m, L) > 0; ``table`` from
    :func:`rule_table`): one BLAS product per set of rules that weigh some ships."""
    m, c, p = g.shape
    out = np.zeros((p, p))
    for idx, cols in _groups(w, table):
        cols = cols[cols < p]
        sub = g[idx][:, :, cols].reshape(-1, cols.size)
        out[np.ix_(cols, cols)] += sub.T @ sub
    return out


def block_outer(h: Array, w: Array, table: IntArray) -> Array:
    """sum over ships of h h^T, (p, p), for rows h (m, p) with the sparsity of
    :func:`block_gram` (which it is, with one channel)."""
    return block_gram(h[:, None, :], w, table)
