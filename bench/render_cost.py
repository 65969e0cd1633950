"""The view cost model against measured views: bytes (tracemalloc peak of a fresh render) and
seconds (median wall time), and the time model's constants fitted to them.

    python -m bench.render_cost            # the table, the fit, and the model's error
    python -m bench.render_cost --quick    # a few small views (the suite's smoke run)

Views span the two methods (``fft``: the whole grid; ``window``: a view magnified beyond the
volume's resolution), plain / lit / sine-cued, 128..1024 pixels, zoom 1..40, on the built-in
demo (93 x 64 x 64 CT) and, when ../shared/data is present, the bonsai (256^3, and 128^3 by 2x2x2
block means).  The fit is a non-negative least squares on relative error of the model of
:func:`fvr_numba.planning.plan_cost` (its features: a constant, samples in the box, taps,
samples outside, FFT points x log2); ``--write`` is not offered: copy the printed constants
into fvr_numba/planning.py and the table into bench/RESULTS.md by hand.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import tracemalloc

import numpy as np

from . import common


def _volumes(quick: bool):
    import fvr_numba as fvr
    from fvr_numba.io import load_demo

    demo = np.asarray(load_demo()[0])
    out = {"demo 93x64x64": fvr.prepare(demo, shading=True)}
    if quick:
        return out
    path = common.DATA / "bonsai_256x256x256_uint8.nrrd"
    if path.exists():
        from fvr_numba.io import read_volume

        vol, _ = read_volume(path)
        vol = np.asarray(vol, np.float32)
        out["bonsai 256^3"] = fvr.prepare(vol, shading=True)
        half = vol.reshape(128, 2, 128, 2, 128, 2).mean(axis=(1, 3, 5))  # 2x2x2 block means
        out["bonsai 128^3"] = fvr.prepare(half, shading=True)
    return out


def _cases(quick: bool):
    import fvr_numba as fvr

    lights = [fvr.Light(direction=(0.3, 1.0, 0.5), color=(1.0, 0.6, 0.3))]
    sizes = (128, 256) if quick else (128, 256, 512, 1024)
    zooms = (1, 6) if quick else (1, 2, 6, 40)
    for size in sizes:
        for zoom in zooms:
            yield size, zoom, {}
            if not quick:
                yield size, zoom, {"lights": lights, "ambient": 0.2}
                yield size, zoom, {"depth_cue": 0.5, "depth_cue_mode": "sine"}


def _features(plan, spec) -> list[float]:
    """The time model's features of a plan (as fvr_numba.planning.plan_cost sums them)."""
    from fvr_numba import chirpz
    from fvr_numba.planning import _band_samples

    My, Mx = plan.size
    nt, nch = len(plan.terms), plan.nch
    inside = _band_samples(plan, spec)
    total = plan.rows * plan.cols
    W = spec.filter.width
    taps = W**3 * (2 if spec.grad is not None and np.any(plan.cgrad != 0) else 1)
    if plan.method == "fft":
        n = plan.Ly * plan.Lx
        fft = n * math.log2(max(2, n)) * nch
    else:
        p1, p2 = chirpz.fft_len(plan.rows, My), chirpz.fft_len(plan.cols, Mx)
        fft = 3 * (plan.cols * nch * p1 * math.log2(p1) + My * nch * p2 * math.log2(p2))
    return [1.0, nt * inside, nt * inside * taps, nt * (total - inside), fft]


def main(argv=None) -> int:
    import fvr_numba as fvr
    from fvr_numba import planning

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    specs = _volumes(args.quick)
    mach = common.start(args.quick)
    rows, X, y = [], [], []
    view = fvr.View(-70, 40, 25)
    for name, spec in specs.items():
        base = min(spec.spacing) * fvr.default_size(spec)[0]
        for size, zoom, kw in _cases(args.quick):
            r = fvr.Renderer(spec, size, pixel_size=base / size / zoom, **kw)
            plan = r.plan(view)
            cost = planning.plan_cost(plan, spec)
            r(view)  # compiled, FFT plans cached
            tracemalloc.start()
            r(view)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            ts = []
            for _ in range(1 if args.quick else args.repeats):
                t0 = time.perf_counter()
                r(view)
                ts.append(time.perf_counter() - t0)
            t = statistics.median(ts)
            X.append(_features(plan, spec))
            y.append(t)
            what = "+".join(k for k in ("lights", "depth_cue") if k in kw) or "plain"
            rows.append((name, size, zoom, what, cost.method, cost.nbytes, peak, cost.seconds, t))
    from scipy.optimize import nnls

    A = np.array(X) / np.array(y)[:, None]
    coef, _ = nnls(A, np.ones(len(y)))
    names = ["SEC_PER_VIEW", "SEC_PER_SAMPLE", "SEC_PER_TAP", "SEC_PER_EMPTY", "SEC_PER_FFT_POINT_LOG"]
    print(f"# bench.render_cost  ({mach})\n")
    print("| volume | size | zoom | view | method | predicted MB | traced MB | model s | fitted s | measured s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (name, size, zoom, what, method, pb, peak, ps, t), x in zip(rows, X):
        fit = float(np.dot(coef, x))
        print(
            f"| {name} | {size} | {zoom} | {what} | {method} | {pb / 1e6:.1f} | {peak / 1e6:.1f} | {ps:.4f} | "
            f"{fit:.4f} | {t:.4f} |"
        )
    ratio = [b / a for (*_, a), b in zip(rows, (r[5] for r in rows))]
    bound = [r[6] <= r[5] for r in rows]
    err_now = [r[7] / r[8] for r in rows]
    err_fit = [float(np.dot(coef, x)) / t for x, t in zip(X, y)]
    print(f"\nbytes: the prediction bounds the traced peak in {sum(bound)} of {len(rows)} views")
    print(f"seconds, model / measured (current constants): {min(err_now):.2f} .. {max(err_now):.2f}")
    print(f"seconds, model / measured (fitted constants):  {min(err_fit):.2f} .. {max(err_fit):.2f}")
    print("fitted constants:")
    for n, c in zip(names, coef):
        print(f"    {n} = {c:.3g}")
    del ratio
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
