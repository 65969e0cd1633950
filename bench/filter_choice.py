"""Issue 14 item 6: the predicted aliasing error of each preset's filter against the measured
worst-view error (float32 storage, the exact band-limited reference, 8 views), the filter
``prepare`` chose (``info["filter_choice"]``) and what the upgrade of ``fast`` measures.

    python -m bench.filter_choice [--real] [--quick]

``--real``: the real volumes of ../shared/data, block-averaged to <= 64 voxels per axis, instead
of the phantoms; ``--quick``: two phantoms, fast only.  One JSON line per volume.
"""

from __future__ import annotations

import argparse
import gzip
import json
import tarfile

import numpy as np

import fvr_numba as fvr
from bench import common
from fvr_numba import preparation as P
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection

VIEWS = [fvr.View(*a) for a in np.random.default_rng(12345).uniform([-180, -90, -180], [180, 90, 180], size=(6, 3))] + [
    fvr.View(0, 0, 0),
    fvr.View(45, 35, 0),
]


def down(v, lim=64):
    """Block-average each axis by the smallest integer factor that brings it to <= lim."""
    v = np.asarray(v, np.float32)
    for ax in range(3):
        k = int(np.ceil(v.shape[ax] / lim))
        if k > 1:
            n = v.shape[ax] // k * k
            v = np.take(v, range(n), axis=ax)
            sh = list(v.shape)
            sh[ax : ax + 1] = [n // k, k]
            v = v.reshape(sh).mean(axis=ax + 1)
    return v


def real_volumes() -> dict:
    d = common.DATA
    out = {"cthead": common.load_cthead(), "engine": common.load_engine(), "teapot": common.load_teapot()}
    out["mri"] = common.load_mri()
    f = d / "bonsai_256x256x256_uint8.nrrd"
    if f.exists():
        b = f.read_bytes()
        i = b.index(b"\n\n")
        out["bonsai"] = np.frombuffer(gzip.decompress(b[i + 2 :]), np.uint8).reshape(256, 256, 256)
    for nm in ("foot", "aneurism"):
        f = d / f"{nm}_256x256x256_uint16le_slices.tar.gz"
        if f.exists():
            with tarfile.open(f) as t:
                out[nm] = np.stack(
                    [
                        np.frombuffer(t.extractfile(f"{nm}/{nm}.{i}").read(), "<u2").reshape(256, 256)
                        for i in range(1, 257)
                    ]
                )
    return {k: down(v) for k, v in out.items() if v is not None}


def phantom_volumes(quick: bool) -> dict:
    out = {
        "corner blobs 40x36x44": phantoms.corner_content((40, 36, 44), seed=7),
        "smooth blobs": phantoms.smooth_blobs((28, 24, 30), seed=4),
    }
    if quick:
        return out
    out.update(
        {
            "corner blobs 30^3 s1.5": phantoms.corner_content((30, 30, 30), seed=3, s=1.5),
            "corner blobs 26x24x28": phantoms.corner_content((26, 24, 28)),
            "corner blobs 17x26x21": phantoms.corner_content((17, 26, 21), seed=64),
            "corner blobs 15x12x14": phantoms.corner_content((15, 12, 14), seed=2),
            "corner cube": phantoms.corner_cube((24, 24, 24)),
            "ct box": phantoms.ct_box((30, 28, 26)),
            "ct box + 1000": phantoms.ct_box((30, 28, 26)) + 1000,
        }
    )
    h = phantoms.headsq()
    if h is not None:
        out["headsq"] = h
    return out


def worst(vol, spec) -> float:
    errs = []
    for v in VIEWS:
        img = fvr.render(spec, v)
        errs.append(db(img, reference_projection(vol - spec.background, v.matrix, img.shape)))
    return round(max(errs), 2)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    vols = real_volumes() if a.real else phantom_volumes(a.quick)
    for name, vol in vols.items():
        row = {"name": name, "shape": list(vol.shape)}
        for q in ("fast",) if a.quick else ("fast", "balanced", "high"):
            own = P.run(vol, P.configure(quality=q, storage="float32", upgrade=None))  # the preset's own filter
            row[f"{q}_pred"] = own.info["filter_choice"]["predicted_db"]
            row[f"{q}_meas"] = worst(vol, own)
            if P.configure(quality=q).upgrade is not None:
                auto = fvr.prepare(vol, quality=q)  # the default: filter and storage chosen
                row[f"{q}_upgraded"] = auto.info["filter_choice"]["upgraded"]
                row[f"{q}_auto_meas"] = worst(vol, auto)
                row[f"{q}_auto_storage"] = auto.storage
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
