"""Lag products of primary residuals within tracks, and the choice of the lag depth I.

The covariance S of Eq. 10.199 (docs/corrections.md, corrections §6) sums lag products
H_k H_{k+m}^T; here they are taken only within one track (one filter and ship, samples exactly
m steps apart), normalised by their count. :func:`lag_products` gives Gamma_0..I (direct
products for few lags, FFT beyond), :func:`lagged_covariance` the truncated sum,
:func:`window_covariance` its form for a window of T steps (weights 1 - m/T), and
:func:`choose_lag_depth` the I where the residuals' autocorrelation dies out.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
from scipy.fft import irfft, next_fast_len, rfft

__all__ = [
    "autocorrelation",
    "choose_lag_depth",
    "lag_products",
    "lagged_covariance",
    "window_covariance",
]

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
_DIRECT_LAGS = 8  # lag_products: direct products up to this many lags, FFT beyond
#: size of one block of the dense time axis (see _dense_blocks) [bytes]
_BLOCK_BYTES = 8 << 20


def _dense_blocks(
    h: Array, track: IntArray, step: IntArray, max_lag: int, max_rows: int | None = None
) -> Iterator[tuple[Array, Array]]:
    """H on a dense time axis, in blocks of whole tracks: each track's samples at their steps,
    tracks ``max_lag`` + 1 zeros apart, so that products of rows m <= max_lag apart pair
    samples of one track exactly m steps apart. Yields (rows, p) arrays and their occupancy.

    Tracks never share a lag pair, so any sum over pairs is the sum of the blocks' sums;
    cutting the axis into blocks of about ``max_rows`` rows (default: 8 MB of rows) bounds
    the memory of the FFTs by the block instead of the reference period (1,000 ships x 100
    steps with p = 92 made one 240 MB axis and ~1 GB of transforms).
    """
    if max_rows is None:
        max_rows = max(1024, _BLOCK_BYTES // (8 * max(h.shape[1], 1)))
    order = np.lexsort((step, track))  # H itself is gathered block by block, not sorted whole
    track, step = track[order], step[order]
    first = np.r_[True, track[1:] != track[:-1]]
    heads = np.nonzero(first)[0]
    tid = np.cumsum(first) - 1  # track index of every sample
    offset = step - step[heads[tid]]  # steps since the track's first sample
    ends = np.r_[heads[1:], track.size] - 1
    track_len = offset[ends] + 1 + max_lag + 1  # rows of each track, its gap included
    base = np.cumsum(track_len) - track_len  # first row of each track
    row = base[tid] + offset  # row of every sample on the whole axis
    block = base // max_rows  # a track belongs to the block its first row falls in
    cuts = np.r_[0, np.nonzero(np.diff(block))[0] + 1, heads.size]
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        lo, hi = heads[a], (heads[b] if b < heads.size else track.size)
        row0 = base[a]
        pos = row[lo:hi] - row0
        dense = np.zeros((int(base[b - 1] + track_len[b - 1] - row0), h.shape[1]))
        dense[pos] = h[order[lo:hi]]
        occ = np.zeros(dense.shape[0])
        occ[pos] = 1.0
        yield dense, occ


def _lag_sums(a: Array, max_lag: int) -> Array:
    """sum_t a[t] * a[t + m] per column, m = 0..max_lag (FFT autocorrelation):
    (max_lag + 1, p)."""
    n = next_fast_len(a.shape[0] + max_lag + 1, real=True)
    fa = rfft(a, n, axis=0)
    return np.asarray(irfft(fa.real**2 + fa.imag**2, n, axis=0)[: max_lag + 1])


def _lag_filter(a: Array, w: Array) -> Array:
    """c[t] = sum_{m=1..I} w[m-1] a[t + m] along axis 0 (zeros beyond the end): (T, p)."""
    lag = w.size
    n = next_fast_len(a.shape[0] + lag + 1, real=True)
    k = np.zeros(lag + 1)
    k[1:] = w
    fk = np.conj(rfft(k, n))
    return np.asarray(irfft(rfft(a, n, axis=0) * fk[:, None], n, axis=0)[: a.shape[0]])


def _pair_counts(occ: Array, max_lag: int) -> Array:
    """Number of same-track sample pairs m steps apart, m = 0..max_lag."""
    return np.rint(_lag_sums(occ[:, None], max_lag)[:, 0])


def autocorrelation(h: Array, track: IntArray, step: IntArray, max_lag: int) -> Array:
    """Per-component autocorrelation of centred H within tracks, lags 0..max_lag: (I+1, p).

    rho_m = mean over same-track pairs m steps apart of h_k h_{k+m}, over the lag-0 variance;
    computed by FFT on a dense time axis (:func:`_dense_blocks`) in O(T p log T).
    """
    var = np.einsum("np,np->p", h, h) / max(h.shape[0], 1)  # no (n, p) temporary
    var = np.where(var > 0, var, 1.0)
    sums = np.zeros((max_lag + 1, h.shape[1]))
    counts = np.zeros(max_lag + 1)
    for dense, occ in _dense_blocks(h, track, step, max_lag):
        sums += _lag_sums(dense, max_lag)
        counts += _pair_counts(occ, max_lag)
    return np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], 0.0) / var


def choose_lag_depth(
    h: Array,
    track: IntArray,
    step: IntArray,
    *,
    max_lag: int = 200,
    smooth: int = 10,
    patience: int = 20,
) -> tuple[int, str]:
    """Lag depth I of Eq. 10.199 chosen where the residual autocorrelation dies out.

    The autocorrelation of each component of H is averaged over the components and over a
    moving window of ``smooth`` lags; I is the smallest lag after which this mean stays
    inside the band 2 / sqrt(smooth * n) for ``patience`` further lags. Averaging matters:
    a persistent correlation of 0.01 over 50 lags doubles the variance of X yet hides inside
    the white-noise band 2 / sqrt(n) of single lags (n = 12,000: 0.018).

    Returns
    -------
    I : int
        Chosen lag depth [samples].
    reason : str
        Why, in words (reported in the calibration info).
    """
    n = h.shape[0]
    max_lag = int(min(max_lag, max(1, n // 20)))
    rho = autocorrelation(h, track, step, max_lag + patience + smooth).mean(axis=1)
    kern = np.ones(smooth) / smooth
    sm = np.convolve(rho[1:], kern, mode="valid")  # sm[j] = mean of rho[j+1 .. j+smooth]
    band = 2.0 / np.sqrt(smooth * n)
    for m in range(0, max_lag + 1):
        if np.all(np.abs(sm[m : m + patience]) < band):
            return m, (
                f"mean autocorrelation of H (over components, {smooth}-lag windows) inside "
                f"+-{band:.2g} from lag {m + 1} to {m + patience + smooth}"
            )
    return max_lag, (
        f"mean autocorrelation of H still outside +-{band:.2g} at lag {max_lag}; "
        f"capped at I = {max_lag}"
    )


def lagged_covariance(
    h: Array, track: IntArray, step: IntArray, lag_depth: int, window_steps: float | None = None
) -> Array:
    """S of Eq. 10.199 (corrected, module docstring) from centred H, lags within tracks.

    S = Gamma_0 + sum_{m=1..I} (Gamma_m + Gamma_m^T), Gamma_m = the mean of h_k h_{k+m}^T over
    the n_m same-track pairs m steps apart. Written as sum_k h_k c_k^T with
    c_k = sum_m h_{k+m} / n_m, a correlation along the dense time axis done by FFT, it costs
    one (p x T) (T x p) product instead of I of them. With ``window_steps`` T_w, lag m is
    weighted by max(0, 1 - m / T_w) (the covariance of a window of T_w steps, see
    :func:`calibrate`).
    """
    n, p = h.shape
    s = h.T @ h / n
    if lag_depth <= 0:
        return s
    counts = np.zeros(lag_depth + 1)
    for _, occ in _dense_blocks(h[:, :0], track, step, lag_depth):  # occupancy only
        counts += _pair_counts(occ, lag_depth)
    counts = counts[1:]
    w = np.where(counts > 0, 1.0 / np.maximum(counts, 1), 0.0)  # weight of lag m = 1..I
    if window_steps is not None:
        w = w * np.maximum(0.0, 1.0 - np.arange(1, lag_depth + 1) / window_steps)
    g = np.zeros((p, p))
    for dense, _ in _dense_blocks(h, track, step, lag_depth):  # a second pass, block by block
        g += dense.T @ _lag_filter(dense, w)  # c[t] = sum_m w_m dense[t + m]
    return np.asarray(s + g + g.T)


def lag_products(h: Array, track: IntArray, step: IntArray, max_lag: int) -> Array:
    """Gamma_m, the mean of h_k h_{k+m}^T over same-track pairs m steps apart, m = 0..max_lag:
    (max_lag + 1, p, p), on the dense time axis: one matrix product per lag up to
    ``_DIRECT_LAGS`` lags, else by FFT cross-correlation (p FFT products per block). The bank
    (p = 84) has I = 0-5 with the measurement target: for 6,000 rows and I = 5 the FFT
    products took 0.64 s, the direct ones 0.025 s (equal to 1e-15)."""
    p = h.shape[1]
    sums = np.zeros((max_lag + 1, p, p))
    counts = np.zeros(max_lag + 1)
    for dense, occ in _dense_blocks(h, track, step, max_lag):
        rows = dense.shape[0]
        if max_lag <= _DIRECT_LAGS:
            for m in range(max_lag + 1):
                sums[m] += dense[: rows - m].T @ dense[m:]
        else:
            n = next_fast_len(rows + max_lag + 1, real=True)
            f = rfft(dense, n, axis=0)
            for i in range(p):  # sums[m, i, j] = sum_t dense[t, i] dense[t + m, j]
                sums[:, i, :] += irfft(np.conj(f[:, i])[:, None] * f, n, axis=0)[: max_lag + 1]
        counts += _pair_counts(occ, max_lag)
    return np.where(counts[:, None, None] > 0, sums / np.maximum(counts, 1)[:, None, None], 0.0)


def window_covariance(gammas: Array, window_steps: float) -> Array:
    """Cov of a sum over T = ``window_steps`` consecutive steps of a track, per sample:
    Gamma_0 + sum_{m<T} (1 - m/T) (Gamma_m + Gamma_m^T), from the lags ``gammas`` has."""
    lags = min(gammas.shape[0] - 1, max(int(np.ceil(window_steps)) - 1, 0))
    w = 1.0 - np.arange(1, lags + 1) / window_steps
    g = np.einsum("m,mij->ij", w, gammas[1 : lags + 1])
    return np.asarray(gammas[0] + g + g.T)
