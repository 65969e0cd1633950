"""The fused materials map (kernels/pointwise.py) against the numpy reference functions of
fvr_numba.channels, bit for bit: every input dtype prepare takes, odd shapes, the thresholds and
their transitions, signed zeros and values far out of range."""

from __future__ import annotations

import numpy as np
import pytest

from fvr_numba import channels as ch

EDGES = [-1024, -850, -800.5, -800, -750, -0.0, 0.0, 1e-3, 299.5, 300, 350, 400, 3071, 1e30, -1e30]


@pytest.mark.parametrize("dtype", [np.int16, np.uint16, np.int32, np.float32, np.float64])
def test_materials_slab_is_the_numpy_maps_bit_for_bit(dtype):
    rng = np.random.default_rng(5)
    lo = 0 if dtype == np.uint16 else -1200
    v = rng.uniform(lo, 3000, (7, 13, 11)).astype(dtype)
    if np.issubdtype(dtype, np.floating):
        v.reshape(-1)[: len(EDGES)] = np.array(EDGES, dtype)
    rho, ab = ch.materials_slab(v)
    pd = ch.partial_densities(v)
    assert rho.dtype == ab.dtype == np.float32 and rho.shape == v.shape and ab.shape == (2,) + v.shape
    assert np.array_equal(rho.view(np.uint32), ch.density(v).view(np.uint32))
    assert np.array_equal(ab[0].view(np.uint32), pd[0].view(np.uint32))
    assert np.array_equal(ab[1].view(np.uint32), pd[2].view(np.uint32))


def test_a_materials_volume_reads_its_channels_through_the_fused_map():
    hu = np.random.default_rng(2).integers(-1100, 2000, (9, 8, 7)).astype(np.int16)
    cv = ch.bind(ch.configure(materials="auto", units="hu"), hu, None)
    assert cv.stored == (0, 2)
    d, stored = cv.read_all(2, 7)
    pd = ch.partial_densities(hu[2:7])
    assert np.array_equal(d, ch.density(hu[2:7])) and np.array_equal(stored, pd[[0, 2]])
    assert np.allclose(d, pd.sum(axis=0), atol=1e-6)


def test_value_histogram_counts_every_voxel_once_and_checks_its_knots():
    v = np.random.default_rng(3).normal(100, 400, (37, 5, 6)).astype(np.float32)  # > 16 planes: read in pieces
    knots = [-500.0, 0.0, 250.0, 900.0]
    h = ch.value_histogram(v, knots, bins=10)
    ref, edges = np.histogram(v, bins=10, range=(-500.0, 900.0))
    assert h["counts"] == ref.tolist() and np.allclose(h["edges"], edges)
    assert h["below"] == int((v < -500).sum()) > 0 and h["above"] == int((v > 900).sum()) > 0
    assert sum(h["counts"]) + h["below"] + h["above"] == h["total"] == v.size
    for bad in ([1.0], [0.0, 0.0], [0.0, float("nan")], [3.0, 1.0]):
        with pytest.raises(ValueError, match="knots"):
            ch.value_histogram(v, bad)
    with pytest.raises(ValueError, match="bins"):
        ch.value_histogram(v, knots, bins=0)
