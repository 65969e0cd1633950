"""Channels (issue 22): what C channels cost against one, in ratios measured in one run.

The volume: the CThead (Stanford, CT numbers) calibrated to HU (:func:`fvr_numba.drr.calibrate_hu`)
and resampled to 256^3 (linear interpolation along z, 2 mm -> ~0.9 mm), spacing in mm; views
at 512^2.  Measured alternately (A, B, A, B, ... so both see the same load):

* a weighted 3-channel view (materials, ``weights={"bone": 1, "soft": 0.2}``) vs a plain view
  (the HU spectrum) -- target <= 2.5x;
* a polyenergetic 3-material DRR (``kvp=120``, 2.5 mm Al) vs a plain (monoenergetic) DRR --
  target <= 4x (the beam's energy bins and the fewer nodes the view sums, with their proven
  bound, :func:`fvr_numba.polychromatic.reduce_nodes`, are in the output);
* a transfer-function view of a K = 8 basis vs a plain view -- target <= 3x;
* preparing the 3 material channels vs preparing the HU volume once -- target <= 2.5x.

Run: ``python -m bench.channels`` (``--quick``: a 48^3 phantom, the smoke test).  Writes
channels.json / channels.md into bench/out (or --out).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from .common import add_common_args, alternate, load_cthead, machine, med_ms, save_to, table, verdict


def volume(quick: bool):
    """(HU int16 volume, spacing mm, name)."""
    from fvr_numba import drr

    if quick:
        z, y, x = np.mgrid[:48, :48, :48]
        r = np.sqrt((z - 24) ** 2 + (y - 24) ** 2 + (x - 24) ** 2)
        hu = np.where(r < 20, 40, -1000) + np.where(r < 8, 900, 0)
        return hu.astype(np.int16), (1.0, 1.0, 1.0), "phantom 48^3 (quick)"
    raw = load_cthead()
    if raw is None:
        raise SystemExit("CThead not found in ../shared/data")
    hu, _ = drr.calibrate_hu(raw)
    nz = hu.shape[0]
    zi = np.linspace(0, nz - 1, 256)
    i0 = np.floor(zi).astype(int)
    i1 = np.minimum(i0 + 1, nz - 1)
    f = (zi - i0)[:, None, None].astype(np.float32)
    vol = (hu[i0] * (1 - f) + hu[i1] * f).astype(np.int16)
    return vol, (2.0 * (nz - 1) / 255, 1.0, 1.0), "CThead (HU) resampled to 256^3"


def main(argv=None):
    import fvr_numba as fvr

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(ap)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    rounds = 2 if args.quick else args.rounds
    size = 64 if args.quick else 512
    hu, sp, name = volume(args.quick)
    plain = fvr.prepare(hu, units="hu", spacing=sp)
    mat = fvr.prepare(hu, units="hu", materials="auto", spacing=sp)
    basis = fvr.prepare(hu.astype(np.float32), basis=8, spacing=sp)
    knots = basis.channel_meta["knots"]
    tf = [(knots[0], 0.0), (knots[4], 0.0), (knots[5], 1.0), (knots[7], 0.3)]
    v = fvr.View(30, 20, 0)
    r_plain = fvr.Renderer(plain, size)
    r_w = fvr.Renderer(mat, size, weights={"bone": 1.0, "soft": 0.2})
    r_drr = fvr.Renderer(plain, size, drr=True)
    r_poly = fvr.Renderer(mat, size, drr=True, kvp=120, filtration={"Al": 2.5})
    r_tf = fvr.Renderer(basis, size, transfer=tf)
    for r in (r_plain, r_w, r_drr, r_poly, r_tf):  # compile and warm
        r(v)
    ts = alternate(
        {
            "plain": lambda: r_plain(v),
            "weighted3": lambda: r_w(v),
            "drr": lambda: r_drr(v),
            "poly3": lambda: r_poly(v),
            "transfer8": lambda: r_tf(v),
        },
        rounds,
    )
    tp = alternate(
        {
            "prepare1": lambda: fvr.prepare(hu, units="hu", spacing=sp),
            "prepare3": lambda: fvr.prepare(hu, units="hu", materials="auto", spacing=sp),
        },
        max(1, rounds // 2),
    )
    ms = {k: med_ms(t) for k, t in {**ts, **tp}.items()}
    from fvr_numba import polychromatic as P

    w_all, mu_all = P.table(mat.channels, kvp=120.0, filtration=(("Al", 2.5),))
    nodes = {"bins": len(w_all), "nodes": len(r_poly.chplan.beam[0])}
    tol = P.node_tolerance(mat.quality)
    nodes["bound"] = P.reduce_nodes(w_all, mu_all, tol)[2] if len(w_all) >= 3 else 0.0
    rows = [
        {"what": "weighted 3-channel view / plain view", "ratio": ms["weighted3"] / ms["plain"], "target": 2.5},
        {"what": "polyenergetic 3-material DRR / plain DRR", "ratio": ms["poly3"] / ms["drr"], "target": 4.0},
        {"what": "transfer function (K = 8) / plain view", "ratio": ms["transfer8"] / ms["plain"], "target": 3.0},
        {"what": "prepare 3 channels / prepare one", "ratio": ms["prepare3"] / ms["prepare1"], "target": 2.5},
    ]
    for row in rows:
        row["verdict"] = verdict(row["ratio"], row["target"])
    payload = {
        "machine": machine(),
        "volume": name,
        "shape": list(hu.shape),
        "size": size,
        "ms": ms,
        "rows": rows,
        "spectrum_bytes": {"plain": plain.nbytes, "materials": mat.nbytes, "basis8": basis.nbytes},
        "poly_energies": nodes,
        "valid": all(math.isfinite(r["ratio"]) for r in rows),
    }
    md = f"# bench.channels ({name}, {size}^2)\n\n" + table(rows, ["what", "ratio", "target", "verdict"])
    md += "\n" + table([{"step": k, "ms": x} for k, x in ms.items()], ["step", "ms"])
    md += (
        f"\npoly3: {nodes['nodes']} energy nodes for the beam's {nodes['bins']} bins "
        f"(|I/I0 - exact| <= {nodes['bound']:.2g} for every projection)\n"
    )
    p = save_to(args.out, "channels", payload, md)
    print(md)
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
