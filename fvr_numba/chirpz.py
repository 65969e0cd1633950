"""A window of a long inverse DFT whose input is short: Bluestein's chirp-z transform.

When a view is magnified beyond the volume's own resolution, its slice is zero outside a small
central block (the spectrum's Nyquist box), while the periodic image grid that holds the whole
projection without wrap-around is far larger than the image asked for.  The pixels of the image
are then evaluated directly from the block,

    z[x] = sum_{n=0}^{K-1} s[n] exp(2 pi i (n + first) x / L),    x = 0 .. M-1,

with (n + first) x = ((n + first)^2 + x^2 - (x - n - first)^2) / 2: a convolution with a chirp,
done by FFTs of length >= K + M - 1 (O((K + M) log(K + M)) per line instead of L log L, and no
grid of L^2 pixels).  Phases are reduced modulo 2 pi in integers before the float64 exponential,
so they stay exact for any L.  Everything is complex128; lines are transformed in blocks so that
the buffers stay within :data:`BLOCK_BYTES`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft as sfft

#: Largest FFT buffer of one block of lines (bytes, complex128).
BLOCK_BYTES = 4 << 20


def _chirp(idx: np.ndarray, L: int, sign: float) -> np.ndarray:
    """exp(sign i pi idx^2 / L) for integer ``idx`` (exact reduction of idx^2 modulo 2L)."""
    q = np.mod(idx.astype(np.int64) ** 2, 2 * L)
    return np.exp((sign * math.pi / L) * 1j * q.astype(np.float64))


def fft_len(K: int, M: int) -> int:
    """The FFT length a window of M outputs from K inputs uses."""
    return sfft.next_fast_len(K + M - 1)


def window_idft(s: np.ndarray, L: int, first: int, M: int, axis: int, workers: int = 1) -> np.ndarray:
    """z[x] = sum_n s[n] exp(2 pi i (n + first) x / L) for x = 0..M-1 along ``axis`` of ``s``.

    Parameters
    ----------
    s : complex ndarray
        The K inputs along ``axis`` (any other axes are transformed alike).
    L : int
        The period (the DFT length the window is taken from).
    first : int
        The frequency index of ``s``'s entry 0 along ``axis`` (negative for a centred block).
    M : int
        Outputs x = 0 .. M-1.
    axis : int
        The axis to transform.
    workers : int
        scipy.fft's threads.

    Returns
    -------
    numpy.ndarray
        complex128, ``s``'s shape with M along ``axis``.
    """
    s = np.moveaxis(np.asarray(s), axis, -1)  # lines along the last (contiguous) axis
    K = s.shape[-1]
    rest = s.shape[:-1]
    P = fft_len(K, M)
    pre = _chirp(np.arange(K) + first, L, 1.0)  # exp(i pi m^2 / L), m = n + first
    post = _chirp(np.arange(M), L, 1.0)  # exp(i pi x^2 / L)
    v = np.zeros(P, np.complex128)  # exp(-i pi (d - first)^2 / L) at d = x - n, circularly placed
    v[:M] = _chirp(np.arange(M) - first, L, -1.0)
    if K > 1:
        v[P - (K - 1) :] = _chirp(np.arange(-(K - 1), 0) - first, L, -1.0)
    V = sfft.fft(v)
    flat_in = s.reshape(-1, K)
    res = np.empty((flat_in.shape[0], M), np.complex128)
    step = max(1, BLOCK_BYTES // (16 * P))
    for c0 in range(0, flat_in.shape[0], step):
        c1 = min(flat_in.shape[0], c0 + step)
        u = np.zeros((c1 - c0, P), np.complex128)
        np.multiply(flat_in[c0:c1], pre, out=u[:, :K])
        U = sfft.fft(u, axis=-1, overwrite_x=True, workers=workers)
        U *= V
        z = sfft.ifft(U, axis=-1, overwrite_x=True, workers=workers)
        np.multiply(z[:, :M], post, out=res[c0:c1])
    return np.moveaxis(res.reshape(rest + (M,)), -1, axis)


def rows_per_block(K: int, M: int, nch: int, total: int) -> int:
    """Rows of a (rows, K, nch) array transformed at once along K so that their FFT buffers stay
    within :data:`BLOCK_BYTES` (at least 1, at most ``total``)."""
    return max(1, min(total, BLOCK_BYTES // (16 * fft_len(K, M) * nch)))


def window_bytes(K: int, M: int, lines: int) -> int:
    """Peak bytes :func:`window_idft` allocates for ``lines`` lines: its output (lines x M
    complex128), the FFT buffers of one block (three at most at once), the input's contiguous
    copy and the chirps."""
    P = fft_len(K, M)
    block = min(max(1, lines), max(1, BLOCK_BYTES // (16 * P)))
    return int(16 * lines * (M + K) + 3 * 16 * P * block + 16 * (3 * P + K + M))
