"""Concurrency under every Numba threading layer this machine offers, each in a fresh process
(the layer is chosen once per process).  Numba's workqueue layer aborts when two threads enter
parallel code at once; fvr_numba must serialise there and must not crash anywhere."""

import os
import subprocess
import sys
import textwrap

import pytest

from fvr_numba.testing.layers import available_layers

SCRIPT = textwrap.dedent("""
    import threading, numpy as np, numba
    import fvr_numba as fvr
    from fvr_numba import _jit
    vol = np.random.default_rng(0).random((16, 18, 20))
    spec = fvr.prepare(vol)
    views = [fvr.View(a, 10, 0) for a in range(0, 360, 45)]
    ref = [fvr.render(spec, v, clip=k % 2 == 1) for k, v in enumerate(views)]  # both parallel kernels
    bad = []
    def work(k):
        for _ in range(5):
            if not np.array_equal(fvr.render(spec, views[k], clip=k % 2 == 1), ref[k]):
                bad.append(k)
    ts = [threading.Thread(target=work, args=(k,)) for k in range(len(views))]
    [t.start() for t in ts]; [t.join() for t in ts]
    print("LAYER", numba.threading_layer(), "BAD", len(bad))
    assert not bad
""")


@pytest.mark.parametrize("layer", available_layers())
def test_concurrent_renders_under_layer(layer):
    env = dict(os.environ, NUMBA_THREADING_LAYER=layer)
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"LAYER {layer} BAD 0" in r.stdout
