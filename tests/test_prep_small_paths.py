"""prepare's numpy paths for small slabs (issue 20, "first image fast"): the conversion, the
premultiplied placement and the edge columns' pair energies give the kernels' bits, so a small
volume's prepare need not compile those kernels."""

import numpy as np
import pytest

from fvr_numba._jit import readonly
from fvr_numba.kernels import prep as K


def _bits(a):
    return a.view(np.uint32 if a.dtype == np.float32 else np.uint64)


@pytest.mark.parametrize("dtype", [np.int16, np.uint8, np.uint16, np.float32, np.float64])
def test_to_f32_numpy_gives_the_kernels_bits(dtype):
    rng = np.random.default_rng(3)
    src = (rng.normal(size=(5, 7, 9)) * 3000).astype(dtype) if dtype != np.uint8 else rng.integers(0, 255, (5, 7, 9))
    src = np.ascontiguousarray(src.astype(dtype))
    for sub, norm in ((0.0, 1.0), (-1024.5, 2.0**-11), (17.25, 2.0**3)):
        want = np.empty(src.shape, np.float32)
        K._to_f32_part(0, src.shape[0], readonly(src), sub, norm, want)  # as _to_f32 passes it
        got = np.full(src.shape, np.nan, np.float32)
        K._to_f32(src, sub, norm, got)
        assert np.array_equal(_bits(got), _bits(want)), (dtype, sub, norm)


@pytest.mark.parametrize("shape, padded", [((5, 7, 9), (8, 10, 12)), ((6, 8, 4), (9, 11, 7)), ((3, 3, 3), (3, 3, 3))])
@pytest.mark.parametrize("dtype", [np.float32, np.int16])
def test_embed_xyz_numpy_gives_the_kernels_bits(shape, padded, dtype):
    rng = np.random.default_rng(5)
    nz, ny, nx = shape
    x = (rng.normal(size=(nz + 2, ny, nx)) * 100).astype(dtype)  # a one-plane halo each side
    pz, py, px = (rng.uniform(0.5, 2.0, n) for n in shape)
    for l0, m, k0 in ((1, nz, 0), (1, 2, 1), (0, 1, nz - 1)):
        want = np.full(padded, 7.0, np.float32)
        K._embed_xyz_part(0, m, readonly(x), l0, m, k0, 0.375, pz, py, px, want)  # as _embed_xyz passes it
        got = np.full(padded, 7.0, np.float32)
        K._embed_xyz_numpy(x, l0, m, k0, 0.375, pz, py, px, got)
        assert np.array_equal(_bits(got), _bits(want)), (l0, m, k0)


def _edges_loop(pos, neg, c0, cn, ext):
    """The edge columns' loop as it was written in the kernel (plain Python)."""
    Nz, Ny = pos.shape[0], pos.shape[1]
    cz, cy = Nz // 2, Ny // 2
    for iz in range(Nz):
        pz_ = (2 * cz - iz) % Nz
        em = np.float32(ext[iz, 1])
        for iy in range(Ny):
            py_ = (2 * cy - iy) % Ny
            for c, arr in ((c0, pos), (cn, neg)):
                if c >= 0:
                    v = np.float64(arr[iz, iy, c])
                    b = np.float64(arr[pz_, py_, c])
                    e = np.float32(0.5 * (v * v + b * b))
                    em = e if e > em else em
        ext[iz, 1] = em


@pytest.mark.parametrize("c0, cn", [(0, -1), (-1, 2), (0, 1)])
@pytest.mark.parametrize("nz, ny", [(6, 5), (7, 8)])
def test_hartley_edges_numpy_gives_the_loops_bits(c0, cn, nz, ny):
    rng = np.random.default_rng(7)
    pos = rng.normal(size=(nz, ny, 3)).astype(np.float32)
    neg = rng.normal(size=(nz, ny, 3)).astype(np.float32)
    ext = np.abs(rng.normal(size=(nz, 3)))
    want = ext.copy()
    _edges_loop(pos, neg, c0, cn, want)
    K._hartley_edges(pos, neg, c0, cn, ext)
    assert np.array_equal(ext, want)


def test_large_slabs_take_the_kernels(monkeypatch):
    calls = []
    monkeypatch.setattr(K, "parallel_for", lambda kernel, n, *a: calls.append(kernel))
    monkeypatch.setattr(K, "NUMPY_MAX", 10)
    x = np.zeros((4, 3, 3), np.float32)
    K._to_f32(x, 0.0, 1.0, np.empty_like(x))
    K._embed_xyz(x, 0, 4, 0, 0.0, np.ones(4), np.ones(3), np.ones(3), np.zeros((4, 4, 4), np.float32))
    assert calls == [K._to_f32_part, K._embed_xyz_part]


@pytest.mark.filterwarnings("ignore::fvr_numba.filters.AccuracyWarning")
def test_a_large_volume_takes_the_kernels_whatever_its_slabs(monkeypatch):
    """numpy or the kernels is decided by the volume's voxels, not the slab's: a whole grid's
    pass 1 reads small slabs, which numpy placed at 4-5x the kernel's time.  Both give the same
    bits; the warm-up compiles the kernels' signatures that prepare then uses."""
    import fvr_numba as fvr
    from fvr_numba import _jit
    from fvr_numba import preparation as P
    from fvr_numba.kernels import warm

    vol = (np.random.default_rng(2).normal(size=(14, 12, 10)) * 300).astype(np.int16)
    cases = [(vol, {}), (vol.astype(np.float32), {"units": "hu"})]  # int16 and float32 slabs
    want = [fvr.prepare(v, **kw) for v, kw in cases]  # 1680 voxels: numpy
    warm.compile_prepare_inputs()
    sigs = {k: len(k.signatures) for k in (K._to_f32_part, K._embed_xyz_part)}
    calls = []
    real = _jit.parallel_for

    def spy(kernel, n, *a):
        calls.append(kernel)
        real(kernel, n, *a)

    monkeypatch.setattr(K, "parallel_for", spy)
    monkeypatch.setattr(K, "NUMPY_MAX", vol.size - 1)
    for (v, kw), w in zip(cases, want):
        for b in (None, P.Budgets(slab_bytes=1)):  # whole; one-plane slabs (far below NUMPY_MAX)
            calls.clear()
            got = fvr.prepare(v, budgets=b, **kw)
            assert np.array_equal(got.data, w.data)
            assert K._to_f32_part in calls and (K._embed_xyz_part in calls) == (b is None)
    assert {k: len(k.signatures) for k in sigs} == sigs  # nothing new to compile after the warm-up
