"""Where one view's time goes: the core issue's render / FFT ratio taken apart, in one loop.

    python -m bench.floor [--quick] [--out DIR]

The CThead zero-padded to 256^3 (as in ``bench.core``), 512 x 512, preset ``balanced``, the
same 10 random views.  Per view, timed in turn within each round (so every ratio sees the same
load on this shared machine):

* ``fft512``: the bare 512^2 inverse real FFT of ``bench.core`` (the target's floor);
* ``render``: ``fvr.render`` as users call it;
* ``execute``: the slice kernel, the renderer's own inverse FFT and the paste (``render``
  without argument checks and planning);
* ``in_cache``: the same, with the slice shrunk to a tenth of its extent around the origin:
  the same samples and the same code path, but every spectrum row they read fits in L1/L2, so
  the difference to ``execute`` is the time spent waiting for memory;
* ``own_fft``: the renderer's inverse FFT on the view's own grid, alone;
* ``w3``, ``w4``: ``render`` of spectra prepared with 3- and 4-wide filters at the same padding
  (``balanced`` has 5; 4 misses its -40 dB bound on corner content, 3 is ``fast``'s filter,
  docs/filters.md), without adaptive filtering: what narrower filters would give; and
  ``w3_in_cache``, the 3-wide filter's execute on the shrunk slice (the cheapest gather there is,
  every row in cache).

From these: the kernel's time (execute - own_fft), per sample and thread; the view's time if
every row were in cache (render - execute + in_cache); and what the kernel may take at 2.5x
the FFT (2.5 fft512 - (render - kernel)).  ``--quick`` runs the same code on a 24^3 phantom.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numba
import numpy as np
import scipy.fft as sfft

import fvr_numba as fvr
from bench import common
from fvr_numba import filters, rendering
from fvr_numba import preparation as P

COMMAND = "python -m bench.floor"
TARGET = 2.5
SHRINK = 0.1
NARROW = (3, 4)  # filter widths compared with balanced's 5 (same padding, 1.25)


def _narrow(vol, sigma, width):
    """``vol`` prepared with a custom filter (the library's presets are read-only)."""
    cfg = P.configure(quality="balanced", filter=filters.kaiser_bessel(sigma, width), tail=0.0, adaptive_db=None)
    return P.run(vol, cfg)


def _plans(spec, views, size):
    out = []
    for v in views:
        plan = fvr.Renderer(spec, size, pixel_size=1.0).plan(v)
        small = dataclasses.replace(plan, gu=plan.gu * SHRINK, gw=plan.gw * SHRINK)
        out.append((plan, small))
    return out


ARMS = ["fft512", "render", "execute", "in_cache", "own_fft"] + [f"w{w}" for w in NARROW] + ["w3_in_cache"]


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=5)
    return ap.parse_args(argv)


@dataclasses.dataclass
class Setup:
    """What the timed loop needs: the spectra, the views and their plans, the FFT inputs, and
    the half-plane sample counts (full slice, shrunk slice) per view."""

    spec: object
    narrow: dict
    views: list
    plans: list
    X: np.ndarray
    grids: list
    Xo: list
    counts: list


def setup(vol, size, nviews: int) -> Setup:
    """Prepare the spectra (``balanced`` and the narrow filters), plan the views, make the FFT
    inputs, and warm every path up (counting the samples of both slices on the way)."""
    spec = fvr.prepare(vol, quality="balanced")
    narrow = {}
    for w in NARROW:
        narrow[w] = _narrow(vol, 1.25, w)
    views = common.random_views(nviews, seed=0)
    plans = _plans(spec, views, size)
    rng = np.random.default_rng(0)
    X = (
        rng.standard_normal((size[0], size[1] // 2 + 1)) + 1j * rng.standard_normal((size[0], size[1] // 2 + 1))
    ).astype(np.complex64)
    grids = [(p.Ly, p.Lx) for p, _ in plans]
    Xo = [np.ones((Ly, Lx // 2 + 1, 1), np.complex64) for Ly, Lx in grids]
    counts = []
    for (plan, small), v in zip(plans, views):  # warm up; sample counts of both slices
        fvr.render(spec, v, size)
        for sp in narrow.values():
            fvr.render(sp, v, size)
        _, st = rendering._execute(spec, plan, True, None, 1.0, (0.0, 0.0))
        _, st_small = rendering._execute(spec, small, True, None, 1.0, (0.0, 0.0))
        counts.append(
            (st["large_samples"] + st["small_samples"], st_small["large_samples"] + st_small["small_samples"])
        )
    return Setup(spec, narrow, views, plans, X, grids, Xo, counts)


def time_arms(s: Setup, size, rounds: int, tries: int, noise: dict) -> dict:
    """Seconds per view of every arm, timed in turn per view (the order rotated), by arm."""
    t = {k: [] for k in ARMS}
    spec, narrow = s.spec, s.narrow

    def round_():
        ts = {k: [] for k in ARMS}
        for i, v in enumerate(s.views):
            plan, small = s.plans[i]
            fns = {
                "fft512": lambda: sfft.irfft2(s.X, s=size, workers=1),
                "render": lambda: fvr.render(spec, v, size),
                "execute": lambda: rendering._execute(spec, plan, True, None, 1.0, (0.0, 0.0)),
                "in_cache": lambda: rendering._execute(spec, small, True, None, 1.0, (0.0, 0.0)),
                "own_fft": lambda: sfft.irfft2(s.Xo[i], s=s.grids[i], axes=(0, 1), workers=rendering._WORKERS),
            }
            fns.update({f"w{w}": (lambda sp=sp: fvr.render(sp, v, size)) for w, sp in narrow.items()})
            fns["w3_in_cache"] = lambda: rendering._execute(narrow[3], small, True, None, 1.0, (0.0, 0.0))
            k0 = (i + len(ts["render"])) % len(ARMS)  # rotate the order from view to view
            for k in ARMS[k0:] + ARMS[:k0]:
                t0 = time.perf_counter()
                fns[k]()
                ts[k].append(time.perf_counter() - t0)
        return ts

    for _ in range(rounds):
        ts = common.clean(round_, tries=tries, stats=noise)
        for k in ARMS:
            t[k] += ts[k]
    return t


def derive(ms: dict, samples: float, samples_small: float, threads: int) -> dict:
    """The kernel's time, per sample and thread, the view if every row were in cache, and the
    kernel's budget at the target, from the arms' medians."""
    kernel = ms["execute"] - ms["own_fft"]
    kernel_c = ms["in_cache"] - ms["own_fft"]
    rest = ms["render"] - kernel  # own FFT, paste, checks, planning, Python

    def view_with(arm):  # the view's time with the kernel of ``arm`` in place of its own
        return ms["render"] - ms["execute"] + ms[arm]

    return {
        "render_over_fft512": ms["render"] / ms["fft512"],
        "kernel_ms": kernel,
        "kernel_in_cache_ms": kernel_c,
        "ns_per_sample_thread": kernel * 1e6 * threads / samples,
        "ns_per_sample_thread_in_cache": kernel_c * 1e6 * threads / samples_small,
        "rest_ms": rest,
        "view_if_in_cache_ms": view_with("in_cache"),
        "view_if_in_cache_over_fft512": view_with("in_cache") / ms["fft512"],
        "kernel_budget_at_target_ms": TARGET * ms["fft512"] - rest,
        "w3_kernel_in_cache_ms": ms["w3_in_cache"] - ms["own_fft"],
        "w3_view_if_in_cache_over_fft512": view_with("w3_in_cache") / ms["fft512"],
    }


def _rows(ms: dict, d: dict, size) -> list[dict]:
    """The report's table: each arm or derived figure in ms and in units of the bare FFT."""
    f = ms["fft512"]
    kernel, kernel_c, rest = d["kernel_ms"], d["kernel_in_cache_ms"], d["rest_ms"]
    w3_view = d["w3_view_if_in_cache_over_fft512"]
    rows = [
        {"what": f"bare {size[0]}x{size[1]} irfft2 (workers=1): the floor", "ms": f, "x": 1.0},
        {"what": "render (balanced, w=5)", "ms": ms["render"], "x": d["render_over_fft512"]},
        {"what": "  of which the slice kernel (execute - own_fft)", "ms": kernel, "x": kernel / f},
        {"what": "  of which the own-grid inverse FFT", "ms": ms["own_fft"], "x": ms["own_fft"] / f},
        {
            "what": "  the rest (paste, checks, plan, Python)",
            "ms": rest - ms["own_fft"],
            "x": (rest - ms["own_fft"]) / f,
        },
        {"what": "the kernel with every row in cache (slice shrunk x0.1)", "ms": kernel_c, "x": kernel_c / f},
        {
            "what": "the view if every row were in cache",
            "ms": d["view_if_in_cache_ms"],
            "x": d["view_if_in_cache_over_fft512"],
        },
    ]
    rows += [
        {"what": f"render with a {w}-wide filter, same padding", "ms": ms[f"w{w}"], "x": ms[f"w{w}"] / f}
        for w in NARROW
    ]
    rows += [
        {
            "what": "the 3-wide filter's kernel with every row in cache",
            "ms": d["w3_kernel_in_cache_ms"],
            "x": d["w3_kernel_in_cache_ms"] / f,
        },
        {"what": "the view with that kernel", "ms": w3_view * f, "x": w3_view},
        {
            "what": f"what the kernel may take at {TARGET}x",
            "ms": d["kernel_budget_at_target_ms"],
            "x": d["kernel_budget_at_target_ms"] / f,
        },
    ]
    return rows


def report(res: dict) -> str:
    """The Markdown of ``floor.md``."""
    size, ms, d = res["size"], res["ms_median"], res["derived"]
    samples, samples_small = res["half_plane_samples_mean"], res["half_plane_samples_in_cache_mean"]
    md = common.header_md("Where a view's time goes (bench.floor)", res["command"], res["machine"])
    md += (
        f"{res['volume']}, {size[0]} x {size[1]}, `balanced`, {res['views']} random views x {res['rounds']} rounds, "
        f"every arm timed in turn per view (medians). {samples:,.0f} half-plane samples per view "
        f"({samples_small:,.0f} in the shrunk slice), {res['threads']} threads.\n\n"
    )
    md += common.md_table(_rows(ms, d, size), ["what", "ms", "x"], ["", "ms (median)", "x the bare FFT"])
    md += (
        f"\nPer sample and thread the kernel takes {d['ns_per_sample_thread']:.0f} ns in place and "
        f"{d['ns_per_sample_thread_in_cache']:.0f} ns with every row in cache. "
        f"The render / FFT target of {TARGET}x leaves the kernel {d['kernel_budget_at_target_ms']:.2f} ms; "
        f"with every row in cache it takes {d['kernel_in_cache_ms']:.2f} ms, so the view would still be "
        f"{d['view_if_in_cache_over_fft512']:.2f}x the FFT, and with the 3-wide filter "
        f"{d['w3_view_if_in_cache_over_fft512']:.2f}x.\n"
    )
    return md


def main(argv=None):
    args = _parse(argv)
    vol, name = common.paper_volume(args.quick)
    size, nviews, rounds = ((48, 48), 3, 2) if args.quick else ((512, 512), args.views, args.rounds)
    s = setup(vol, size, nviews)
    mach = common.start(args.quick)
    noise = {}
    t = time_arms(s, size, rounds, 1 if args.quick else 3, noise)
    common.finish(mach)
    ms = {k: common.med_ms(t[k]) for k in ARMS}
    samples = float(np.mean([c[0] for c in s.counts])) / 2  # half-plane samples (stats count both halves)
    samples_small = float(np.mean([c[1] for c in s.counts])) / 2
    threads = numba.get_num_threads()
    res = {
        "machine": mach,
        "command": COMMAND + (" --quick" if args.quick else ""),
        "volume": name,
        "size": list(size),
        "views": nviews,
        "rounds": rounds,
        "ms_median": ms,
        "ms_all": {k: [x * 1e3 for x in t[k]] for k in ARMS},
        "grids": s.grids,
        "half_plane_samples_mean": samples,
        "half_plane_samples_in_cache_mean": samples_small,
        "threads": threads,
        "noise": noise,
        "bytes_per_voxel": s.spec.bytes_per_voxel,
        "derived": derive(ms, samples, samples_small, threads),
    }
    md = report(res)
    common.save_to(args.out, "floor" + ("-quick" if args.quick else ""), res, md)
    print(md)
    print(json.dumps(res["derived"]))


if __name__ == "__main__":
    main()
