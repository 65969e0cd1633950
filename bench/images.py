"""Are the images the same? A before/after check for restructures (not a timing).

Reads every volume of ../shared/data through ``fvr_numba.io.read_volume`` (as published), plus
the built-in demo and two phantoms; prepares each with several presets, storages and shading; renders
plain, preview, depth-cued (linear and sine), lit, clipped, zoomed and panned views; encodes
PNG/JPEG frames with ``imaging.render_image``.  Writes every array to an ``.npz`` (and the
readers' metadata to a JSON beside it), so two runs can be compared:

    python -m bench.images --out bench/out/images-before.npz      # at the old commit
    python -m bench.images --out bench/out/images-after.npz       # at the new one
    python -m bench.images --compare bench/out/images-before.npz bench/out/images-after.npz

``--compare`` prints, for every key, ``identical`` or the difference in dB
(20 log10 ||a - b|| / ||a||), and exits 1 unless every key is bit-identical (or, with
``--tol-db``, within that many dB).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from .common import DATA, OUT

#: (file, read_volume keyword arguments) for the volumes of ../shared/data, as published.
SHARED = {
    "cthead": (
        "cthead_stanford_256x256x113_uint16be_slices.tar.gz",
        {"shape": (113, 256, 256), "dtype": "uint16", "byteorder": "big", "spacing": (2.0, 1.0, 1.0)},
    ),
    "engine": ("engine_256x256x128_uint8_png_slices.tar", {}),
    "teapot": ("teapot_256x256x178_uint8_atlas.raw.png", {"shape": (178, 256, 256)}),
    "bonsai": ("bonsai_256x256x256_uint8.nrrd", {}),
    "foot": ("foot_256x256x256_uint16le_slices.tar.gz", {"shape": (256, 256, 256), "dtype": "uint16"}),
    "mri": ("mri_head_256x256x256_uint8.npz", {}),
    "aneurism": ("aneurism_256x256x256_uint16le_slices.tar.gz", {"shape": (256, 256, 256), "dtype": "uint16"}),
    "headsq": ("headsq_quarter_64x64x93_int16le_slices.tar.gz", {}),
}


def _phantoms() -> dict:
    rng = np.random.default_rng(7)
    z, y, x = np.mgrid[:23, :30, :27].astype(np.float32)
    blob = np.exp(-((z - 11) ** 2 + (y - 14) ** 2 / 2 + (x - 13) ** 2) / 30.0) * 100
    box = np.full((20, 24, 22), -1000.0, np.float32)
    box[4:16, 5:19, 6:17] = 40 + 10 * rng.standard_normal((12, 14, 11))
    return {"blob": blob, "ctbox": box}


def _views(fvr):
    return [fvr.View(0, 0, 0), fvr.View(30, 15, 0), fvr.View(-70, 40, 25), fvr.View(90, 0, 90)]


def _render_set(fvr, imaging, key: str, spec, out: dict, size: int, full: bool) -> None:
    lights = [
        fvr.Light(direction=(1, 0, 0), color=(1, 0.2, 0.2)),
        fvr.Light(direction=(-0.5, 0.87, 0), color=(0.2, 1, 0.2)),
        fvr.Light(direction=(-0.5, -0.87, 0), color=(0.2, 0.2, 1)),
    ]
    for i, v in enumerate(_views(fvr)):
        img = fvr.render(spec, v, size)
        out[f"{key}/v{i}"] = img
        if i == 1 or full:
            out[f"{key}/v{i}/preview"] = fvr.render(spec, v, size, preview=True)
            out[f"{key}/v{i}/cue"] = fvr.render(spec, v, size, depth_cue=0.5)
            out[f"{key}/v{i}/cue-sine"] = fvr.render(spec, v, size, depth_cue=0.4, depth_cue_mode="sine")
            out[f"{key}/v{i}/clip"] = fvr.render(spec, v, size, clip=True)
            out[f"{key}/v{i}/zoom"] = fvr.render(
                spec, v, (size, size + 9), pixel_size=0.6 * min(spec.spacing), center=(3.0, -2.0)
            )
            png, _ = imaging.render_image(img, "png", window="auto")
            out[f"{key}/v{i}/png"] = np.frombuffer(png, np.uint8)
            xr, _ = imaging.render_image(img, "png", mode="xray", gamma=1.4)
            out[f"{key}/v{i}/xray"] = np.frombuffer(xr, np.uint8)
            if spec.shading:
                rgb = fvr.render(spec, v, size, lights=lights, ambient=0.2, depth_cue=0.3)
                out[f"{key}/v{i}/lit"] = rgb
                png, _ = imaging.render_image(rgb, "png")
                out[f"{key}/v{i}/lit-png"] = np.frombuffer(png, np.uint8)


def collect(quick: bool = False) -> tuple[dict, dict]:
    import fvr_numba as fvr
    from fvr_numba import imaging
    from fvr_numba import io as fio

    arrays, meta = {}, {}
    small = dict(_phantoms())
    small["demo"] = fio.load_demo()[0]
    for name, vol in small.items():
        vol = np.asarray(vol)
        for quality in ("fast", "balanced", "high"):
            for dtype in ("float16", "float32"):
                for shading in (False, True):
                    for background in (None, "edge"):
                        spec = fvr.prepare(vol, quality=quality, storage=dtype, shading=shading, background=background)
                        key = f"{name}/{quality}/{dtype}/{'shaded' if shading else 'plain'}/{background}"
                        arrays[f"{key}/data"] = np.asarray(spec.data)
                        _render_set(fvr, imaging, key, spec, arrays, 48, full=(dtype == "float16"))
    if not quick:
        for name, (fname, kw) in SHARED.items():
            path = DATA / fname
            if not path.exists():
                print(f"skip {name}: {path} not found", file=sys.stderr)
                continue
            vol, m = fio.read_volume(path, **kw)
            arrays[f"{name}/volume-sha256"] = np.frombuffer(
                hashlib.sha256(np.ascontiguousarray(vol)).digest(), np.uint8
            )
            meta[name] = {
                "shape": list(vol.shape),
                "dtype": str(vol.dtype),
                **{k: (list(v) if isinstance(v, tuple) else v) for k, v in m.items()},
            }
            spec = fvr.prepare(vol, shading=True, spacing=m.get("spacing", (1.0, 1.0, 1.0)))
            _render_set(fvr, imaging, f"{name}/balanced", spec, arrays, 192, full=False)
            print(f"{name}: {vol.shape} {vol.dtype}", file=sys.stderr)
    return arrays, meta


def compare(a_path: Path, b_path: Path, tol_db: float | None) -> int:
    a, b = np.load(a_path), np.load(b_path)
    bad = 0
    for key in sorted(set(a.files) | set(b.files)):
        if key not in a.files or key not in b.files:
            print(f"{key}: only in {'before' if key in a.files else 'after'}")
            bad += 1
            continue
        x, y = a[key], b[key]
        if x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y):
            continue
        if x.shape != y.shape or x.dtype.kind not in "fc":
            print(f"{key}: differs ({x.shape} {x.dtype} vs {y.shape} {y.dtype})")
            bad += 1
            continue
        ref = np.linalg.norm(x.astype(np.float64))
        db = 20 * np.log10(max(np.linalg.norm(x.astype(np.float64) - y), 1e-300) / max(ref, 1e-300))
        ok = tol_db is not None and db <= tol_db
        print(f"{key}: {db:.1f} dB{' (within tolerance)' if ok else ''}")
        bad += not ok
    ma, mb = (json.loads(Path(p).with_suffix(".json").read_text()) for p in (a_path, b_path))
    if ma != mb:
        print(f"reader metadata differ:\n  {ma}\n  {mb}")
        bad += 1
    n = len(set(a.files) | set(b.files))
    print(
        f"{n - bad} of {n} keys identical{' or within tolerance' if tol_db is not None else ''}; metadata "
        f"{'identical' if ma == mb else 'differ'}"
    )
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=OUT / "images.npz")
    p.add_argument("--quick", action="store_true", help="phantoms and the demo only")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    p.add_argument("--tol-db", type=float, default=None)
    args = p.parse_args(argv)
    if args.compare:
        return compare(*args.compare, args.tol_db)
    arrays, meta = collect(args.quick)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, **arrays)
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=1, sort_keys=True, default=str))
    print(f"{len(arrays)} arrays -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
