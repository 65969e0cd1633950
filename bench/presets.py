"""The preset table: for each (zero padding sigma, filter width w) and adaptive tolerance, the
error against the exact reference, ms per 512^2 view and stored bytes per voxel, on real CT.

    python -m bench.presets [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import fvr_numba as fvr
from bench import common
from fvr_numba import filters
from fvr_numba import preparation as P
from fvr_numba.testing.reference import db, reference_projection


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = ap.parse_args(argv)
    vol = None if args.quick else common.load_cthead(pad_pow2=True)
    name = "CThead 256^3 (113 slices zero-padded, as in the paper)"
    size = (512, 512)
    if vol is None:
        from fvr_numba.testing import phantoms

        vol = phantoms.ct_box((48, 48, 48)).astype(np.float32) + 1000
        name, size = "ct_box phantom 48^3", (96, 96)
    views = common.random_views(2 if args.quick else 3, seed=1)
    t = time.time()
    refs = [reference_projection(vol, v.matrix, size, method="finufft") for v in views]
    print(f"references: {time.time() - t:.1f} s", flush=True)
    combos = [(1.25, 3), (1.25, 4), (1.25, 5), (1.25, 6), (1.5, 4), (1.5, 5), (1.5, 6)]
    tols = [None, -35.0, -30.0, -25.0, -20.0, -15.0]
    rows = []
    for sigma, w in combos:
        for tail in (0.0, 0.5):
            flt = filters.kaiser_bessel(sigma, w)  # a custom filter (the presets are read-only)
            for tol in tols:
                spec = P.run(vol, P.configure(quality="balanced", filter=flt, tail=tail, adaptive_db=tol))
                fvr.render(spec, views[0], size)
                errs, fr = [], []
                for v, r in zip(views, refs):
                    img, st = fvr.Renderer(spec, size).render_with_stats(v)
                    errs.append(db(img, r))
                    fr.append(st["large_fraction"])
                ms = common.median_ms(lambda: [fvr.render(spec, v, size) for v in views], 5) / len(views)
                row = dict(
                    sigma=sigma,
                    w=w,
                    tail=tail,
                    tol=("off" if tol is None else tol),
                    err_db=max(errs),
                    large=float(np.mean(fr)),
                    ms=ms,
                    bytes_per_voxel=spec.nbytes / vol.size * (1 if vol.shape[0] != 256 else 256 / 113),
                )
                rows.append(row)
                print(row, flush=True)
    out = {"machine": common.machine(), "volume": name, "size": size, "rows": rows}
    common.save("presets", out)
    print(common.table(rows, ["sigma", "w", "tail", "tol", "err_db", "large", "ms", "bytes_per_voxel"]))


if __name__ == "__main__":
    main()
