"""Independent oracles: the exact band-limited projection of a sampled volume.

The image the renderer promises is defined in the frequency domain: the volume's DTFT
F(s) = sum_p f[p] exp(-2 pi i s.p), p the centred voxel coordinates (x_c = i - (n-1)/2),
zero outside the Nyquist cube |s_a| < 1/2, sampled on the slice s = sigma_u U + sigma_v W inside
the image's own Nyquist square |sigma| < 1/(2 pixel) and inverse transformed on a grid fine enough
that nothing wraps.  No projection here shares code with the renderer: F is evaluated by a direct
sum (tiny jobs, or when FINUFFT is not installed) or with FINUFFT (``pip install finufft``, in
the ``test`` extra; one thread) -- on the slice's own 2D grid (type 1 at 1e-12: each voxel a
point source at its projected position (U.p, W.p), :func:`dtft_slice`; everything else), or
at the slice's points in 3D (type 2 at 1e-10, :func:`dtft_finufft`).  Against the direct sum
the 2D way agrees to about -260 dB and the 3D one to about -210 dB; on a 26^3 volume's 46 x 46
view (a 285^2 reference grid) FINUFFT takes 7 ms of CPU in 2D, 0.1 s in 3D.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

from ..shading import Light


def centred_coords(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.float64) - (n - 1) / 2.0


def dtft_direct(vol: np.ndarray, s: np.ndarray) -> np.ndarray:
    """F at points s (K, 3) in cycles/voxel, (x, y, z) order, by a direct separable sum."""
    vol = np.asarray(vol, dtype=np.float64)
    nz, ny, nx = vol.shape
    z, y, x = centred_coords(nz), centred_coords(ny), centred_coords(nx)
    out = np.empty(len(s), dtype=np.complex128)
    for start in range(0, len(s), 2048):
        ss = s[start : start + 2048]
        ex = np.exp(-2j * np.pi * ss[:, 0:1] * x[None, :])  # (K, nx)
        ey = np.exp(-2j * np.pi * ss[:, 1:2] * y[None, :])
        ez = np.exp(-2j * np.pi * ss[:, 2:3] * z[None, :])
        t = np.einsum("zyx,kx->kzy", vol, ex)
        t = np.einsum("kzy,ky->kz", t, ey)
        out[start : start + 2048] = np.einsum("kz,kz->k", t, ez)
    return out


def dtft_finufft(vol: np.ndarray, s: np.ndarray, eps: float = 1e-10) -> np.ndarray:
    """F at points s (K, 3) by FINUFFT type 2, with the half-voxel phase of even sizes."""
    import finufft

    vol = np.ascontiguousarray(vol, dtype=np.complex128)
    nz, ny, nx = vol.shape
    # FINUFFT's modes are k = i - n//2 (modeord=0); our centred coordinate is k + delta.
    delta = np.array([nx // 2 - (nx - 1) / 2, ny // 2 - (ny - 1) / 2, nz // 2 - (nz - 1) / 2])
    two_pi = 2 * np.pi
    # First array axis pairs with the first coordinate argument.
    c = finufft.nufft3d2(two_pi * s[:, 2], two_pi * s[:, 1], two_pi * s[:, 0], vol, isign=-1, eps=eps, nthreads=1)
    return c * np.exp(-2j * np.pi * (s @ delta))


def dtft_slice(vol: np.ndarray, R, fu: np.ndarray, fv: np.ndarray, spacing=(1.0, 1.0, 1.0), eps: float = 1e-12):
    """F at s = fv[j] W + fu[i] U (R's columns U, W; fu, fv uniform in FFT order, as
    :func:`slice_grid` gives them) as an (Ly, Lx) array, by FINUFFT type 1 in 2D: the voxel at
    physical position q = spacing * p is a point source at (U.q, W.q) of strength f[p], so that
    F = sum_p f[p] exp(-2 pi i (fu U.q + fv W.q)) -- the DTFT at the voxel frequencies
    spacing * s, without the voxel volume and without the Nyquist cube's cut."""
    import finufft

    vol = np.asarray(vol)
    nz, ny, nx = vol.shape
    dz, dy, dx = spacing
    qx = (centred_coords(nx) * dx)[None, None, :]
    qy = (centred_coords(ny) * dy)[None, :, None]
    qz = (centred_coords(nz) * dz)[:, None, None]
    U, W = np.asarray(R, np.float64)[:, 0], np.asarray(R, np.float64)[:, 1]
    a = (U[0] * qx + U[1] * qy + U[2] * qz).ravel()
    b = (W[0] * qx + W[1] * qy + W[2] * qz).ravel()
    c = np.ascontiguousarray(vol, dtype=np.complex128).ravel()
    du = fu[1] - fu[0] if len(fu) > 1 else 0.0
    dv = fv[1] - fv[0] if len(fv) > 1 else 0.0
    # one thread: FINUFFT's OpenMP threads took 8 times the CPU of one on these small jobs
    return finufft.nufft2d1(
        2 * np.pi * dv * b, 2 * np.pi * du * a, c, (len(fv), len(fu)), isign=-1, eps=eps, modeord=1, nthreads=1
    )


def _have_finufft() -> bool:
    try:
        import finufft  # noqa: F401
    except ImportError:
        return False
    return True


def _odd_len(n: int) -> int:
    n = int(n)
    while True:
        if n % 2 == 1 and sfft.next_fast_len(n) == n:
            return n
        n += 1


def slice_grid(shape_zyx, R, size, pixel_size=1.0, L=None, spacing=(1.0, 1.0, 1.0)):
    """Frequencies (K, 3) of the reference slice grid, plus its layout.

    Returns s (Ly*Lx, 3) in cycles per unit length (x, y, z), the 1D frequency axes and
    (Ly, Lx).  L defaults to an odd FFT length of at least twice the image and twice the
    volume's (physical) diagonal, so no content or tail wraps into the crop.
    """
    My, Mx = size
    nz, ny, nx = shape_zyx
    dz, dy, dx = spacing
    diag = float(np.sqrt((nx * dx) ** 2 + (ny * dy) ** 2 + (nz * dz) ** 2))
    if L is None:
        Ly = _odd_len(2 * max(My, diag / pixel_size) + 8)
        Lx = _odd_len(2 * max(Mx, diag / pixel_size) + 8)
    else:
        Ly, Lx = L
    U, W = R[:, 0], R[:, 1]
    fu = sfft.fftfreq(Lx, d=pixel_size)  # cycles per voxel length along U
    fv = sfft.fftfreq(Ly, d=pixel_size)
    s = fv[:, None, None] * W[None, None, :] + fu[None, :, None] * U[None, None, :]
    return s.reshape(-1, 3), fu, fv, (Ly, Lx)


def reference_projection(
    vol, R, size, pixel_size=1.0, L=None, method="auto", weights=None, spacing=(1.0, 1.0, 1.0), center=None
):
    """Exact band-limited projection image (My, Mx), float64.

    With ``spacing`` (dz, dy, dx) the samples sit at physical positions spacing * x_c: the
    physical transform at sigma is the DTFT at spacing * sigma times the voxel volume, zero
    outside the Nyquist box |sigma_a| < 1 / (2 spacing_a); pixel_size is physical too.
    ``method``: "direct", "finufft" (3D type 2), "slice" (2D type 1, :func:`dtft_slice`) or
    "auto" (the direct sum for jobs under 1e5 voxel-frequency pairs or without FINUFFT, else
    "slice").  ``weights``: optional callable (s (K,3) physical frequencies, F (K,)) -> spectrum values, to
    build references for shading moments; defaults to F itself.  ``center`` = (cu, cv) pans
    the image as in fvr.render: pixel (j, i) at u = (i - (Mx-1)/2) * pixel_size + cu.
    """
    vol = np.asarray(vol, dtype=np.float64)
    My, Mx = size
    s, fu, fv, (Ly, Lx) = slice_grid(vol.shape, R, size, pixel_size, L, spacing)
    sp_xyz = np.array([spacing[2], spacing[1], spacing[0]], dtype=np.float64)
    s_vox = s * sp_xyz
    inside = np.all(np.abs(s_vox) < 0.5, axis=1)
    F = np.zeros(len(s), dtype=np.complex128)
    if method == "auto":
        method = "slice" if vol.size * inside.sum() >= 1e5 and _have_finufft() else "direct"
    if method == "slice":
        F[inside] = dtft_slice(vol, R, fu, fv, spacing).ravel()[inside] * float(np.prod(sp_xyz))
    else:
        fn = dtft_direct if method == "direct" else dtft_finufft
        F[inside] = fn(vol, s_vox[inside]) * float(np.prod(sp_xyz))
    if weights is not None:
        F = weights(s, F) * inside
    S = F.reshape(Ly, Lx)
    # pixel (j, i) sits at u = (i - (Mx-1)/2) * pixel: a phase, then an inverse DFT.
    S = S * np.exp(-2j * np.pi * fu[None, :] * pixel_size * (Mx - 1) / 2.0)
    S = S * np.exp(-2j * np.pi * fv[:, None] * pixel_size * (My - 1) / 2.0)
    if center is not None:
        S = S * np.exp(2j * np.pi * (fu[None, :] * center[0] + fv[:, None] * center[1]))
    img = sfft.ifft2(S) / (pixel_size * pixel_size)
    return img.real[:My, :Mx].copy()


# ---------------------------------------------------------------------------- without a period
def slice_polygon(R, pixel_size=1.0, spacing=(1.0, 1.0, 1.0)) -> np.ndarray:
    """The band of a view's slice: the (K, 2) vertices, counter-clockwise, of the convex polygon of
    frequencies (sigma_u, sigma_v) (cycles per unit length along U and W, R's first two columns)
    inside the Nyquist box |sigma_a| <= 1 / (2 spacing_a) and the image's Nyquist square
    |sigma| <= 1 / (2 pixel_size): the square clipped by the box's six half-planes."""
    R = np.asarray(R, np.float64)
    U, W = R[:, 0], R[:, 1]
    sp_xyz = (float(spacing[2]), float(spacing[1]), float(spacing[0]))
    h = 0.5 / float(pixel_size)
    poly = [np.array(v, np.float64) for v in ((-h, -h), (h, -h), (h, h), (-h, h))]
    for a in range(3):
        n = np.array([U[a], W[a]])
        if not np.hypot(*n) > 1e-15:  # the view's axis: no bound in the plane
            continue
        c = 0.5 / sp_xyz[a]
        for sgn in (1.0, -1.0):  # sgn * n . sigma <= c
            m = sgn * n
            out = []
            for k in range(len(poly)):
                P, Q = poly[k], poly[(k + 1) % len(poly)]
                dp, dq = m @ P - c, m @ Q - c
                if dp <= 0.0:
                    out.append(P)
                if dp * dq < 0.0:
                    out.append(P + (Q - P) * (dp / (dp - dq)))
            poly = out
    return np.array(poly)


def _gauss01(n: int):
    t, w = np.polynomial.legendre.leggauss(int(n))
    return 0.5 * (t + 1.0), 0.5 * w


def exact_projection(
    vol, R, size, pixel_size=1.0, spacing=(1.0, 1.0, 1.0), center=None, nodes: float = 1.0, eps: float = 1e-12
) -> np.ndarray:
    """The band-limited projection image (My, Mx) without a period: the same image as
    :func:`reference_projection` defines (the DTFT on the slice, zero outside the Nyquist box and
    the image's Nyquist square) but the inverse transform is the integral over that band itself,
    by Gauss-Legendre quadrature on the triangles of its polygon (:func:`slice_polygon`), instead
    of a DFT on a grid -- which is the image periodised on the grid's period, and where content
    is cut by the volume's faces its band-limited tails ring without end and wrap, falling only
    as 1 / period (~6 dB per doubling of the grid).  Here nothing wraps: the error is the
    quadrature's (nodes per triangle edge set by the largest phase 2 pi sigma . (x - q) across it,
    pixel x against voxel q; ``nodes`` scales them) and FINUFFT's (``eps``): F at the nodes in 3D
    (type 2), the image from the nodes (type 1), both in one thread.

    Parameters
    ----------
    vol : array (nz, ny, nx)
    R : (3, 3) rotation
        The view's matrix (columns U, W, V).
    size : (int, int)
        (My, Mx).
    pixel_size, spacing, center :
        As for :func:`reference_projection` (pixel (j, i) at u = (i - (Mx-1)/2) * pixel + cu).
    nodes : float
        A factor on the quadrature's nodes per axis (1.5: a convergence check).
    eps : float
        FINUFFT's tolerance.

    Returns
    -------
    numpy.ndarray
        float64 (My, Mx).
    """
    import finufft

    vol = np.asarray(vol, dtype=np.float64)
    R = np.asarray(R, np.float64)
    My, Mx = (int(size), int(size)) if np.isscalar(size) else (int(size[0]), int(size[1]))
    p = float(pixel_size)
    cu, cv = (0.0, 0.0) if center is None else (float(center[0]), float(center[1]))
    sp_xyz = np.array([spacing[2], spacing[1], spacing[0]], dtype=np.float64)
    poly = slice_polygon(R, p, spacing)
    if len(poly) < 3:
        return np.zeros((My, Mx))
    # the largest |x - q|: a pixel against a voxel centre
    box = 0.5 * float(np.linalg.norm((np.array(vol.shape[::-1]) - 1) * sp_xyz))
    dmax = float(np.hypot(0.5 * (Mx - 1) * p + abs(cu), 0.5 * (My - 1) * p + abs(cv))) + box
    sig, wts = [], []
    A = poly[0]
    for B, C in zip(poly[1:-1], poly[2:]):  # a fan of triangles (the polygon is convex)
        edge = max(np.linalg.norm(B - A), np.linalg.norm(C - A), np.linalg.norm(C - B))
        omega = np.pi * edge * dmax  # the phase's half-range along an edge, radians
        n = int(np.ceil(nodes * (0.5 * omega + 8.0 * omega ** (1.0 / 3.0) + 20.0)))
        xi, wx = _gauss01(n)
        X, E = np.meshgrid(xi, xi, indexing="ij")  # xi along A -> BC, eta along B -> C
        WX, WE = np.meshgrid(wx, wx, indexing="ij")
        pts = A + X[..., None] * (B - A) + (X * E)[..., None] * (C - B)
        det = abs((B - A)[0] * (C - B)[1] - (B - A)[1] * (C - B)[0])
        sig.append(pts.reshape(-1, 2))
        wts.append((WX * WE * X * det).ravel())
    sig, wts = np.concatenate(sig), np.concatenate(wts)
    s = sig[:, :1] * R[:, 0][None, :] + sig[:, 1:] * R[:, 1][None, :]  # (K, 3) x, y, z, per unit length
    F = dtft_finufft(vol, s * sp_xyz[None, :], eps=eps) * float(np.prod(sp_xyz))
    # pixel (j, i) at (k + o) * p, k = i - Mx // 2 FINUFFT's mode: the offset o as a phase
    ou = (Mx // 2 - (Mx - 1) / 2.0) * p + cu
    ov = (My // 2 - (My - 1) / 2.0) * p + cv
    c = wts * F * np.exp(2j * np.pi * (sig[:, 0] * ou + sig[:, 1] * ov))
    img = finufft.nufft2d1(
        2 * np.pi * p * sig[:, 1], 2 * np.pi * p * sig[:, 0], c, (My, Mx), isign=1, eps=eps, modeord=0, nthreads=1
    )
    return img.real.copy()


def db(img, ref) -> float:
    """20 log10(||img - ref|| / ||ref||); -inf where the two are the same."""
    img = np.asarray(img, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return float(20 * np.log10(np.linalg.norm(img - ref) / np.linalg.norm(ref)))


# ---------------------------------------------------------------------------- shading and depth cue
#: Three coloured lights 120 degrees apart (the paper's figure 8 set-up, view coordinates).
THREE = [
    Light(direction=(1, 0, 0), color=(1.0, 0.2, 0.2)),
    Light(direction=(-0.5, 0.8, 0), color=(0.2, 1.0, 0.2)),
    Light(direction=(-0.5, -0.8, 0.3), color=(0.2, 0.2, 1.0)),
]


def _depth(shape, V, spacing=(1.0, 1.0, 1.0)):
    z, y, x = [(np.arange(n) - (n - 1) / 2.0) * d for n, d in zip(shape, spacing)]
    return V[0] * x[None, None, :] + V[1] * y[None, :, None] + V[2] * z[:, None, None]


def reference_image(vol, view, size, depth_cue=0.0, mode="linear", ambient=None, lights=(), spacing=(1.0, 1.0, 1.0)):
    """The exact image of ``render`` with depth cue (linear or sine), ambient and lights: P[d f],
    P[d |grad f|] (numpy.gradient's stencil) and the moment term P[(grad f . L) d] by the product
    rule, each from the DTFT (:func:`reference_projection`).  Only the model's parameters come
    from the renderer's modules (the cue's half diagonal and sine frequency, the lights' channel
    coefficients); every projection is the DTFT's."""
    from ..rendering import sine_frequency
    from ..shading import channel_coefficients, half_diagonal

    vol = np.asarray(vol, dtype=np.float64)
    R = view.matrix
    V = R[:, 2]
    t = _depth(vol.shape, V, spacing)
    Rh = half_diagonal(vol.shape, spacing)
    p = min(spacing)

    def proj(a, **kw):
        return reference_projection(a, R, size, pixel_size=p, spacing=spacing, **kw)

    if mode == "linear":
        d = 1.0 - depth_cue * (t + Rh) / (2 * Rh)
        grad_d = -depth_cue / (2 * Rh)  # times V
        f_grad_d = vol * grad_d
    else:
        f0 = sine_frequency(depth_cue, Rh)
        d = np.cos(2 * np.pi * f0 * (t + Rh))
        f_grad_d = vol * (-2 * np.pi * f0 * np.sin(2 * np.pi * f0 * (t + Rh)))
    amb, cgrad, Lc = channel_coefficients(R, ambient, list(lights))
    P_df = proj(vol * d)
    if not lights and ambient is None:
        return P_df
    gmag = np.sqrt(sum(g * g for g in np.gradient(vol, *spacing)))
    P_dg = proj(gmag * d) if np.any(cgrad) else 0.0
    P_fgd = proj(f_grad_d) if np.any(Lc) else 0.0
    chans = []
    for ch in range(3):
        L = Lc[ch]
        if np.any(L):
            P_mom = proj(vol * d, weights=lambda s, F, L=L: 2j * np.pi * (s @ L) * F)
            P_m = P_mom - (V @ L) * P_fgd
        else:
            P_m = 0.0
        chans.append(amb[ch] * P_df + cgrad[ch] * P_dg - 0.5 * P_m)
    return np.stack(chans, axis=-1)
