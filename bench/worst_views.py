"""Issue 23 item 8: every preset's bound on the WORST view.  Calibrates ``prepare``'s float16
rounding prediction (``prep_passes._F16_C``) and checks the aliasing prediction on worst views
over many poses (60 Haar-random rotations, the 3 axis, 4 body- and 6 face-diagonal views:
``fvr_numba.testing.worst_views.poses``) against the exact band-limited reference, on content at
the box's faces, edges and corners (several shapes, odd / even, non-cubic), the older phantoms,
and the real volumes of ../shared/data block-averaged to <= 64 voxels per axis.

    python -m bench.worst_views [--quick] [--views N] [--no-real]
    python -m bench.worst_views --zoomed [--quick] [--views N] [--no-real]

Per volume and preset: the aliasing prediction (``info["filter_choice"]``), the bare float16
expression 2^-11 ||f/h|| rms(h) / ||f|| (dB), the worst-view errors stored float32 / float16 /
as ``storage="auto"`` chose, the worst float16-vs-float32 difference and the constant C it
implies (difference / bare), and the margin of the auto spectrum's worst view to the bound.
Writes bench/out/worst_views.json and prints a markdown table.

``--zoomed``: views whose pixel is below the smallest spacing (``ZOOMS``: 0.73 and 0.5 of it, the
default size for that pixel), where the periodised tails ring on every pixel; the poses are the
three axis views at roll 0 and at roll 17 degrees and N random ones (default 4), the reference
the oracle without a period (``testing.reference.exact_projection``: the band's integral by
quadrature, where a DFT reference on a 16x grid carries its own wrapped tails, measured -66 to
-75 dB on the block-averaged real volumes; per volume, on the worst view, ``ref_conv`` is the
oracle on 1.5x its nodes against it, ``dft16_gap`` the 16x DFT reference's distance from it).
Per volume and preset: the spectrum's tails (its own
and its zoomed table), the predictions (the default pixel's and the zoomed table's worst), the
worst view per zoom and whether a spectrum whose prediction keeps the bound missed it.  Writes
bench/out/worst_views_zoomed.json.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

import fvr_numba as fvr
from bench import common
from fvr_numba import filters, planning, prep_passes
from fvr_numba.testing import phantoms
from fvr_numba.testing import worst_views as W
from fvr_numba.testing.reference import db

PRESETS = ("fast", "balanced", "high")


def phantom_volumes(quick: bool) -> dict:
    out = {}
    shapes = [(40, 48, 44), (31, 30, 29)] if quick else [(40, 48, 44), (31, 30, 29), (17, 26, 21)]
    for shape in shapes:
        tag = "x".join(map(str, shape))
        for where in ("faces", "edges", "corners"):
            for d, s in ((3.0, 1.5),) if quick else ((2.0, 1.5), (3.0, 2.5)):
                out[f"{where} d{d:g} s{s:g} {tag}"] = W.content_at(shape, where, d=d, s=s, seed=len(out))
        out[f"faces+ {tag}"] = W.content_at(shape, "faces+", d=3.0, s=2.0, seed=len(out))
    out["faces d3 s4 40x48x44"] = W.content_at((40, 48, 44), "faces", d=3.0, s=4.0, seed=1)
    if not quick:
        out["blobs near faces 40x48x44"] = phantoms.smooth_blobs((40, 48, 44), k=10, seed=3, margin=0.5)
        out["corner blobs 40x36x44"] = phantoms.corner_content((40, 36, 44), seed=7)
        out["corner blobs 30^3"] = phantoms.corner_content((30, 30, 30), seed=3, s=1.5)
        out["corner cube 24^3"] = phantoms.corner_cube((24, 24, 24))
        out["ct box 30x28x26"] = phantoms.ct_box((30, 28, 26))
    return out


def real_volumes() -> dict:
    from bench.filter_choice import down
    from bench.filter_choice import real_volumes as load

    return {f"{k} (down)": down(v) for k, v in load().items() if v is not None}


def measure(name: str, vol: np.ndarray, views: list, bg=None) -> list:
    rows = []
    refs = None
    for q in PRESETS:
        auto = fvr.prepare(vol, quality=q, background=bg)
        s16 = fvr.prepare(vol, quality=q, storage="float16", background=bg)
        s32 = fvr.prepare(vol, quality=q, storage="float32", background=bg)
        i16 = [fvr.render(s16, v) for v in views]
        i32 = [fvr.render(s32, v) for v in views]
        if refs is None:
            refs = [W.reference(vol, auto, v, img.shape) for v, img in zip(views, i32)]
        e16 = np.array([db(a, r) for a, r in zip(i16, refs)])
        e32 = np.array([db(a, r) for a, r in zip(i32, refs)])
        diff = np.array([db(a, b) for a, b in zip(i16, i32)])
        ea = e16 if auto.storage == "float16" else e32
        worst = ea6 = float(ea.max())
        long = None
        if filters.BOUND_DB[q] <= LONG_BOUND_DB:  # the 6x reference's own error is near the bound
            long = W.long_worst(vol, auto, views, i16 if auto.storage == "float16" else i32, ea, gap=True)
            worst = long["worst"]  # (the views left out: more than W.LONG_WITHIN_DB below)
        st = auto.info["storage"]
        bare = st.get("float16_bare_db")
        row = {
            "name": name,
            "q": q,
            "w": auto.filter.width,
            "alias_pred": auto.info["filter_choice"]["predicted_db"],
            "worst32": round(float(e32.max()), 2),
            "alias_gap": None,
            "f16_bare": None if bare is None else round(bare, 2),
            "diff_worst": round(float(diff.max()), 2),
            "diff_med": round(float(np.median(diff)), 2),
            "C_needed": None if bare is None else round(10 ** ((float(diff.max()) - bare) / 20), 3),
            "worst16": round(float(e16.max()), 2),
            "auto": auto.storage,
            "tail": auto.encoding.tail,
            "tail_pred": st.get("tail_predicted_db"),
            "f16_pred": st.get("float16_predicted_db"),
            "total_pred": st.get("predicted_db"),
            "worst_auto": round(worst, 2),
            "margin_db": round(filters.BOUND_DB[q] - worst, 2),
            "kept": st.get("bound_kept"),
            "worst_auto_6x": round(ea6, 2),
            "long_views": None if long is None else long["views"],
            "long_ref_gap": None if long is None else long["ref_gap"],
        }
        if row["alias_pred"] is not None:
            row["alias_gap"] = round(row["worst32"] - row["alias_pred"], 2)
        rows.append(row)
        print(row, flush=True)
    return rows


#: Presets whose bound is at or below this (dB) have their worst views measured again against the
#: reference on ``testing.worst_views.LONG_REFERENCE_GRID`` (``testing.worst_views.long_worst``).
LONG_BOUND_DB = -55.0


def tail_pred(vol, background, tail) -> float:
    """The axis views' term of prepare's prediction of the periodised tails for f - b
    (aliasing.axis_tail_db, without OBLIQUE_DB; prepare takes aliasing.tail_db, the larger of it
    and the oblique views' envelope)."""
    from fvr_numba import aliasing

    v = np.asarray(vol, np.float64)
    faces = [v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1]]
    b = float(np.median(np.concatenate([f.ravel() for f in faces]))) if background == "edge" else 0.0
    return aliasing.axis_tail_db(aliasing.Projections.of(v, b), (1.0, 1.0, 1.0), tail)


def measure_tails(name: str, vol, views: list, bg=None, tails=(0.0, 0.25, 0.5, 1.0, 2.0), top: int = 4) -> list:
    """Float32 spectra with each FFT tail: the worst view against the reference (its default
    grid, about twice the image) and, on the ``top`` worst views at the smallest tail, against a
    reference on a 6x grid (the default one's own periodised tails reach -52 dB on real volumes)."""
    from fvr_numba import preparation as P
    from fvr_numba.testing.reference import reference_projection

    rows = []
    for q in PRESETS:
        specs = {t: P.run(vol, P.configure(quality=q, storage="float32", tail=t, background=bg)) for t in tails}
        s0 = specs[tails[0]]
        imgs0 = [fvr.render(s0, v) for v in views]
        refs = [W.reference(vol, s0, v, im.shape) for v, im in zip(views, imgs0)]
        e0 = np.array([db(a, r) for a, r in zip(imgs0, refs)])
        worst = np.argsort(e0)[::-1][:top]
        big = {}
        for k in worst:
            M = imgs0[k].shape
            big[k] = reference_projection(
                np.asarray(vol, np.float64) - s0.background, views[k].matrix, M, L=(6 * M[0] + 1, 6 * M[1] + 1)
            )
        for t, sp in specs.items():
            imgs = imgs0 if t == tails[0] else [fvr.render(sp, v) for v in views]
            e = np.array([db(a, r) for a, r in zip(imgs, refs)])
            e6 = max(db(imgs[k], big[k]) for k in worst)
            pred = tail_pred(vol, bg, t)
            row = {
                "name": name,
                "q": q,
                "tail": t,
                "alias_pred": sp.info["filter_choice"]["predicted_db"],
                "tail_pred": round(pred, 2) if np.isfinite(pred) else None,
                "worst_ref2": round(float(e.max()), 2),
                "worst_ref6": round(float(e6), 2),
                "pred_gap": round(e6 - pred, 2) if np.isfinite(pred) else None,
                "fft": list(fvr.render(sp, views[int(worst[0])], stats=True)[1]["fft_shape"]),
            }
            rows.append(row)
            print(row, flush=True)
    return rows


#: The zooms (pixel over the smallest spacing) ``--zoomed`` measures.
ZOOMS = (0.73, 0.5)


def zoomed_poses(n_random: int) -> list:
    """The three axis views at roll 0 and at roll 17 degrees, then ``n_random`` seeded ones."""
    return W.poses(0)[-3:] + W.poses(0)[:3] + W.poses(n_random)[:n_random]


def _exact(vol, spec, view, size, pixel, nodes: float = 1.0):
    """The period-free oracle's image of ``vol - spec.background`` (reference.exact_projection)."""
    from fvr_numba.testing.reference import exact_projection

    x = np.asarray(vol, np.float64) - spec.background
    return exact_projection(x, view.matrix, size, pixel_size=pixel, spacing=spec.spacing, nodes=nodes)


def measure_zoomed(name: str, vol, views: list, bg=None) -> list:
    """Each preset's spectrum (storage "auto") on the zoomed views against converged references."""
    rows, refs = [], {}
    vol = np.asarray(vol)
    for q in PRESETS:
        spec = fvr.prepare(vol, quality=q, background=bg)
        st = spec.info["storage"]
        p = min(spec.spacing)
        zoomed = st.get("zoomed") or []
        zpred = max((z["predicted_db"] for z in zoomed if z["predicted_db"] is not None), default=None)
        row = {
            "name": name,
            "q": q,
            "stored": spec.storage,
            "tail": spec.encoding.tail,
            "zoom_tails": "/".join(f"{t:g}" for _, t in spec.encoding.zoom_tails),
            "pred": st.get("predicted_db"),
            "zoomed_pred": zpred,
            "kept": st.get("bound_kept"),
            "zoomed_kept": st.get("zoomed_bound_kept"),
        }
        worst_all, worst_at = -np.inf, None
        for z in ZOOMS:
            ps = z * p
            errs = []
            for k, v in enumerate(views):
                img = fvr.render(spec, v, pixel_size=ps)
                if (z, k) not in refs:
                    refs[(z, k)] = _exact(vol, spec, v, img.shape, ps)
                errs.append(db(img, refs[(z, k)]))
            k = int(np.argmax(errs))
            row[f"worst@{z:g}"] = round(float(errs[k]), 2)
            row[f"plan_tail@{z:g}"] = planning.zoom_tail(spec.encoding, z)
            if errs[k] > worst_all:
                worst_all, worst_at = errs[k], (z, k)
        z, k = worst_at
        if q == PRESETS[-1]:  # on the worst view: the oracle on 1.5x its nodes, the 16x DFT reference
            img = fvr.render(spec, views[k], pixel_size=z * p)
            finer = _exact(vol, spec, views[k], img.shape, z * p, nodes=1.5)
            row["ref_conv"] = round(db(refs[(z, k)], finer), 1)
            dft = W.reference(vol, spec, views[k], img.shape, pixel_size=z * p)
            row["dft16_gap"] = round(db(dft, refs[(z, k)]), 1)
        bound = filters.BOUND_DB[q]
        row["margin_db"] = round(bound - worst_all, 2)
        row["missed_kept"] = bool(worst_all > bound and row["kept"] and row["zoomed_kept"])
        if zpred is not None:
            row["zoomed_gap"] = round(worst_all - zpred, 2)
        rows.append(row)
        print(row, flush=True)
    return rows


def zoomed_main(a) -> int:
    views = zoomed_poses(0 if a.quick else 4 if a.views == 60 else a.views)
    vols = {k: (v, None) for k, v in phantom_volumes(True).items()}
    if not (a.quick or a.no_real):
        vols.update({k: (v, "edge") for k, v in real_volumes().items()})
    t0 = time.perf_counter()
    rows = []
    for name, (vol, bg) in vols.items():
        rows += measure_zoomed(name, vol, views, bg)
    summary = {
        "views": len(views),
        "zooms": list(ZOOMS),
        "volumes": len(rows) // len(PRESETS),
        "reference": "exact_projection (no period)",
        "missed_while_kept": sum(r["missed_kept"] for r in rows),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(summary)
    common.save("worst_views_zoomed", {"machine": common.machine(), "summary": summary, "rows": rows})
    cols = ["name", "q", "stored", "tail", "zoom_tails", "pred", "kept", "zoomed_pred", "zoomed_kept"]
    cols += [f"worst@{z:g}" for z in ZOOMS] + ["margin_db", "zoomed_gap", "missed_kept", "ref_conv", "dft16_gap"]
    print(common.md_table(rows, cols))
    return 0 if summary["missed_while_kept"] == 0 else 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--views", type=int, default=60, help="random rotations (plus 13 axis and diagonal views)")
    ap.add_argument("--tails", action="store_true", help="the FFT tail's calibration instead")
    ap.add_argument("--zoomed", action="store_true", help="views zoomed below the voxel instead")
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore", fvr.AccuracyWarning)  # each row records bound_kept
    if a.zoomed:
        return zoomed_main(a)
    views = W.poses(8 if a.quick else a.views)
    if a.tails:
        return tails_main(a, views)
    t0 = time.perf_counter()
    vols = phantom_volumes(a.quick)
    rows = []
    for name, vol in vols.items():
        rows += measure(name, vol, views, "edge" if name.startswith("ct box") else None)
    if not (a.quick or a.no_real):
        for name, vol in real_volumes().items():
            rows += measure(name, vol, views, "edge")
    cs = [r["C_needed"] for r in rows if r["C_needed"] is not None]
    summary = {
        "views": len(views),
        "volumes": len(rows) // len(PRESETS),
        "C_max": max(cs) if cs else None,
        "C_used": prep_passes._F16_C,
        "margin_db_used": prep_passes._MARGIN_DB,
        "min_margin_db": min(r["margin_db"] for r in rows),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(summary)
    common.save("worst_views", {"machine": common.machine(), "summary": summary, "rows": rows})
    cols = ["name", "q", "w", "alias_pred", "worst32", "f16_bare", "diff_worst", "C_needed", "worst16"]
    cols += ["auto", "tail", "tail_pred", "total_pred", "kept", "worst_auto_6x", "worst_auto", "margin_db"]
    print(common.md_table(rows, cols))
    return 0 if summary["min_margin_db"] >= 0 else 1


def tails_main(a, views) -> int:
    vols = {k: (v, None) for k, v in phantom_volumes(True).items()}
    if not (a.quick or a.no_real):
        vols.update({k: (v, "edge") for k, v in real_volumes().items()})
    rows = []
    for name, (vol, bg) in vols.items():
        rows += measure_tails(name, vol, views, bg)
    common.save("worst_views_tails", {"machine": common.machine(), "rows": rows})
    cols = ["name", "q", "tail", "alias_pred", "tail_pred", "worst_ref2", "worst_ref6", "pred_gap", "fft"]
    print(common.md_table(rows, cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
