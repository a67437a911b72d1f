"""The fused model's gradients and sums in each ship's own rules (large grids).

A ship's samples weigh only the rules of the filters that track it (the masked TS weights,
:func:`fdi_service.core.fusion.weights`): its gradient of the fused output (Eq. 10.216),
and its primary residual (Eq. 10.193), are exactly zero in the columns of every other rule.
So they are kept *compact*: per ship, its R active rules (``w > 0``, ascending, padded with
the rule index L) and each rule's k = 7 C + 2 local columns (consequents channel by
channel, then the centre), an (n, C, R, k) array instead of (n, C, p), p = 23 L on the
ship model's 3 channels. A :class:`RuleLayout` maps a rule's local columns to the tested
parameters, the untested ones (and the padding rule) to a sink column p that is dropped.

The step sums sum_k J_k^T J_k and sum_k H_k H_k^T are then block-sparse: rule l meets rule
l' only where some ship is weighed by both. :func:`compact_gram` adds them with one BLAS
product per set of rules that weigh some ships, over that set's R k columns: the sets are
few (the ships of one stretch of sea share one; 36 for 256 ships on an 8 x 8 grid) and R
does not grow with L, so a step costs O(n C (R k)^2), linear in the ships, where the dense
products cost O(n C p^2), and forming the dense gradient O(n C p). The result is the dense
product's, to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

__all__ = ["RuleLayout", "active_rules", "compact_gram", "compact_sum", "scatter"]

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


@dataclass(frozen=True)
class RuleLayout:
    """Where each rule's local columns sit among the p tested parameters.

    ``table[l, j]`` is the column of rule l's local column j, or p where that parameter is
    not tested (dropped consequents, the centre of a rule no reference ship crossed);
    ``table[L]`` is the padding rule's, all p. ``scale[l, j]`` divides the gradient there
    (the parameter's RMS scale; 1 at the sink).
    """

    table: IntArray  # (L + 1, k)
    scale: Array  # (L + 1, k)
    p: int

    @property
    def n_rules(self) -> int:
        return int(self.table.shape[0] - 1)

    @cached_property
    def dense_order(self) -> IntArray:
        """The local columns of all L rules, flattened (L k,), that give the p tested
        parameters in their order."""
        cols = self.table[:-1].ravel()
        live = np.flatnonzero(cols < self.p)
        return live[np.argsort(cols[live], kind="stable")]


def active_rules(w: Array) -> IntArray:
    """Each ship's rules with a positive weight, ascending, padded with L: (n, R), R the
    most any ship has (at least 1)."""
    n, nl = w.shape
    act = w > 0
    r = max(int(act.sum(axis=1).max(initial=0)), 1)
    # ascending rule index first, the padding (L) last: a stable sort of the keys
    keys = np.where(act, np.arange(nl), nl)
    return np.sort(keys, axis=1)[:, :r].astype(np.intp)


def scatter(values: Array, rules: IntArray, layout: RuleLayout) -> Array:
    """Compact values (n, ..., R, k) as dense rows (n, ..., p): zero outside the rules."""
    n, r = rules.shape
    lead = values.shape[1:-2]
    cols = layout.table[rules].reshape(n, 1, r * values.shape[-1])
    flat = values.reshape(n, -1, r * values.shape[-1])
    out = np.zeros((n, flat.shape[1], layout.p + 1))
    np.put_along_axis(out, np.broadcast_to(cols, flat.shape), flat, axis=2)
    return out[..., : layout.p].reshape(n, *lead, layout.p)


def compact_sum(values: Array, rules: IntArray, layout: RuleLayout) -> Array:
    """sum over ships of compact rows (n, R, k), as a dense (p,) vector."""
    cols = layout.table[rules].ravel()
    total = np.bincount(cols, weights=values.ravel(), minlength=layout.p + 1)
    return np.asarray(total[: layout.p], dtype=np.float64)


def compact_gram(g: Array, rules: IntArray, layout: RuleLayout, out: Array) -> Array:
    """Add sum over ships and channels of g^T g to ``out`` (p, p), in place, for compact
    gradients g (n, C, R, k) of the ships' ``rules`` (n, R): one BLAS product per set of
    rules that weigh some ships, added with one unbuffered ``np.add.at`` (on an 8 x 8 grid
    3x faster than a ``np.ix_`` assignment, whose scattered reads and writes dominated).
    ``out`` must be C-contiguous and writable. Returns ``out``."""
    if not (out.flags.c_contiguous and out.flags.writeable):
        raise ValueError("compact_gram adds in place: out must be C-contiguous and writable")
    n, c, r, k = g.shape
    if n == 0:
        return out
    flat = g.reshape(n, c, r * k)
    p = layout.p
    dest = out.reshape(-1)  # a view: out is contiguous
    sets = _sets(rules)
    if len(sets) == 1 and r == layout.n_rules:  # every ship has every rule: dense product
        sub = flat.reshape(n * c, r * k)[:, layout.dense_order]
        out += sub.T @ sub
        return out
    for rule_set, ships in sets:
        cols = layout.table[rule_set].ravel()
        live = cols < p
        if not live.any():
            continue
        sub = flat if ships is None else flat[ships]
        sub = (sub if live.all() else sub[:, :, live]).reshape(-1, int(live.sum()))
        at = cols[live]
        np.add.at(dest, (at[:, None] * p + at[None, :]).ravel(), (sub.T @ sub).ravel())
    return out


def _sets(rules: IntArray) -> list[tuple[IntArray, IntArray | None]]:
    """The ships by their set of rules: (the set, its ships; None: every ship)."""
    if (rules == rules[0]).all():  # one set (small grids: every ship takes every rule)
        return [(rules[0], None)]
    sets, inverse = np.unique(rules, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(sets.shape[0] + 1))
    return [(sets[i], order[bounds[i] : bounds[i + 1]]) for i in range(sets.shape[0])]
