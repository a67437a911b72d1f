"""The classical consistency tests of section 10.5.4, per local filter: time-averaged NIS
(Eq. 10.190), whiteness (10.191-10.192), normalised mean error (10.188-10.189) and the MSE
baseline (Table 10.5), against the reference's sums. Reported, not part of the alarm."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from ...core.consistency import (
    WHITENESS_LAGS,
    ConsistencySums,
    consistency_tests,
    step_totals,
)
from ...core.lsa import chi2_result
from ...core.surrogate import HISTORY
from ...schema import ConsistencyReport
from ..results import result
from ..rows import StepRows
from ..tracks import WLAG, TrackRings

__all__ = ["ConsistencyFamily"]

_LAGS = np.array(WHITENESS_LAGS)


class ConsistencyFamily:
    """The consistency sums of the reference and the tests of a window."""

    def __init__(self) -> None:
        self.reference: dict[int, ConsistencySums] = {}
        #: each filter's number of outputs (FleetMonitor sets them; default 3)
        self.dims: dict[int, int] = {}

    def clear(self) -> None:
        self.reference = {}

    def accumulate(self, r: StepRows, rings: TrackRings, sums: dict[int, ConsistencySums]) -> None:
        """Add step ``r``'s innovations to ``sums`` (the reference's or a window's)."""
        # (filter rows, ship slots, which samples count (None: all), filter ids)
        parts: list[tuple[slice, npt.NDArray[np.intp], npt.NDArray[np.bool_] | None, list[int]]]
        if r.dense:  # every filter in one pass
            parts = [(slice(None), r.ships, r.valid, list(range(r.valid.shape[0])))]
        else:  # filter by filter, the samples that count only
            parts = []
            for l in np.flatnonzero(r.valid.any(axis=1)).tolist():
                sel = np.nonzero(r.valid[l])[0]
                parts.append((slice(l, l + 1), r.ships[sel], None, [l]))
        for rows, ships, valid, filters in parts:
            hw = rings.hw[rows, ships]  # (G, m, WLAG + 1, 3)
            lagged = hw[:, :, WLAG - _LAGS]
            # a lag counts where the track ran that long and was measured then (a
            # predict-only cycle's whitened innovation is exactly zero)
            ok = (rings.run[rows, ships, None] > _LAGS) & np.any(lagged != 0.0, axis=-1)
            e = rings.he[rows, ships, HISTORY]
            t = step_totals(e, hw[:, :, WLAG], lagged, ok, valid)
            for g, l in enumerate(filters):
                if t.n[g]:
                    sums.setdefault(l, ConsistencySums(m=self.dims.get(l, 3))).add_totals(t, g)

    def test(self, sums: dict[int, ConsistencySums], alpha: float) -> list[ConsistencyReport]:
        out = []
        for l, s in sorted(sums.items()):
            r = consistency_tests(s, alpha, self.reference.get(l))
            out.append(
                ConsistencyReport(
                    filter_id=l,
                    n_samples=s.n,
                    nis_mean=r.nis_mean,
                    nis_bounds=r.nis_bounds,
                    nis_p_value=r.nis_pvalue,
                    whiteness=result(chi2_result(r.whiteness, r.whiteness_dof, alpha)),
                    nme=result(chi2_result(r.nme, s.m, alpha)),
                    mse=r.mse,
                    mse_reference=r.mse_reference,
                    mse_ratio=r.mse_ratio,
                    mse_threshold=r.mse_threshold,
                    mse_p_value=r.mse_pvalue,
                    failed=r.failed,
                )
            )
        return out

    def export(self) -> dict[str, Any]:
        return {"ref_consistency": self.reference}

    def restore(self, st: dict[str, Any]) -> None:
        self.reference = st["ref_consistency"]
