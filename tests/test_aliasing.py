"""The aliasing predictor (fvr_numba.aliasing): its streamed profiles are numpy's sums, and the
replica weights are what the filter's response says."""

import numpy as np
import pytest

from fvr_numba import aliasing, filters


@pytest.mark.parametrize("dtype", [np.int16, np.uint8, np.float32, np.float64, np.bool_])
def test_profiles_are_the_marginal_energies(dtype):
    rng = np.random.default_rng(1)
    vol = (rng.uniform(0, 50, size=(9, 7, 11)) > (25 if dtype == np.bool_ else -1)) * rng.uniform(0, 50, (9, 7, 11))
    vol = vol.astype(dtype) if dtype != np.bool_ else vol > 0
    for b in (0.0, 13.0):
        for slab in (1, 4, 9):
            p = aliasing.AxisProfiles(vol.shape)  # shift from the first value
            for z0 in range(0, 9, slab):
                # a slab with a one-plane halo each side where it exists, as pass 1 reads it
                r0, r1 = max(0, z0 - 1), min(9, z0 + slab + 1)
                p.add(vol[r0:r1], z0, z0 - r0, min(slab, 9 - z0))
            g = (vol.astype(np.float64) - b) ** 2
            for ax, e in enumerate(p.energies(b)):
                want = g.sum(axis=tuple(a for a in range(3) if a != ax))
                np.testing.assert_allclose(e, want, rtol=1e-9, atol=1e-6)


def test_replica_weights_and_prediction():
    f = filters.make_filter("fast")
    rho = filters.replica_weights(20, 26, f)
    assert rho.shape == (20,) and (rho > 0).all()
    assert rho[0] > 2 * rho[10] and rho[-1] > 5 * rho[10]  # the faces alias most; the centre least
    # only the m = +-1 replicas matter much: the sum converges
    assert filters.replica_weights(20, 26, f, terms=1000) == pytest.approx(rho, rel=1e-2)
    # a single voxel: the prediction is C times its replica weights' three-axis sum
    e = [np.eye(n)[i] for n, i in zip((20, 21, 22), (0, 10, 11))]
    pred = aliasing.predict_db(e, (20, 21, 22), (26, 28, 28), f)
    r = sum(float(filters.replica_weights(n, N, f)[i]) for n, N, i in zip((20, 21, 22), (26, 28, 28), (0, 10, 11)))
    assert pred == pytest.approx(20 * np.log10(aliasing.C * np.sqrt(r)))
    assert aliasing.predict_db([np.zeros(3)] * 3, (3, 3, 3), (4, 4, 4), f) == -np.inf
    # the stronger filter aliases less everywhere
    up = filters.upgrade_filter("fast")
    assert (filters.replica_weights(20, 26, up) < rho).all()
