"""The ``fvr`` command: serve, render, turntable, info.

    fvr serve [--host 127.0.0.1] [--port 8000] [--data-dir DIR]
    fvr render VOLUME -o out.png [--azimuth A --elevation E --roll R --size N --depth-cue C
                                  --ambient A --light right:red ...]
    fvr turntable VOLUME -n 36 -o turn.gif      (or turn.webp)
    fvr info VOLUME [--quality Q] [--header-only] [--json]

VOLUME is a file in any format the service accepts (.npy, .npz, .nrrd, .raw with --shape,
.nii/.nii.gz, .mrc, a multi-page .tif, a .zip of DICOM slices, a .zip/.tar(.gz) of image or raw
slices or of a .nhdr with its data files, an atlas image with --shape) or ``demo`` for the
built-in CT head.  ``--spacing
dz,dy,dx`` (mm) sets the voxel spacing, ``--pixel-size`` (mm) and ``--center cu,cv`` (mm) zoom
and pan.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def _load(args):
    from . import io as fio

    spacing = fio.parse_spacing(args.spacing) if getattr(args, "spacing", None) else None
    if args.volume == "demo":
        vol, meta = fio.load_demo()
    else:
        p = Path(args.volume)
        if not (p.is_file() or p.is_dir() and fio.sniff_format(p, p.name) == "zarr"):
            raise fio.VolumeError(f"no such file: {args.volume}")
        vol, meta = fio.read_volume(p, shape=getattr(args, "shape", None), dtype=getattr(args, "dtype", "uint16"),
                                    byteorder=getattr(args, "byteorder", "little"), array=getattr(args, "array", None),
                                    max_voxels=getattr(args, "max_voxels", fio.DEFAULT_MAX_VOXELS), spacing=spacing)
    if spacing is not None:
        meta["spacing"] = spacing
    return vol, meta


def _prepared(args, shading: bool):
    import fvr_numba as fvr

    vol, meta = _load(args)
    sp = (1.0, 1.0, 1.0) if args.voxel_units else tuple(meta["spacing"])
    t0 = time.perf_counter()
    spec = fvr.prepare(vol, quality=args.quality, shading=shading, spacing=sp)
    return spec, time.perf_counter() - t0, meta


#: How the command line spells the view's parameters in error messages.
_OPTION_NAMES = {"pixel_size": "--pixel-size", "zoom": "--zoom"}


def _geometry(spec, args):
    """(size, pixel_size, center): the volume's physical diagonal fits the image (one pixel per
    smallest spacing by default), divided by --zoom; --pixel-size (mm) overrides the fit."""
    from . import parsing

    size, pixel = parsing.fit_geometry(spec.shape, spec.spacing, size=args.size, zoom=args.zoom,
                                       pixel_size=args.pixel_size, names=_OPTION_NAMES)
    return size, pixel, parsing.parse_center(args.center, name="--center")


def _render_kw(args):
    from . import parsing

    lights = parsing.parse_lights(args.light)
    return dict(depth_cue=args.depth_cue, depth_cue_mode=args.depth_cue_mode, ambient=args.ambient,
                lights=lights or None, preview=False, clip=args.clip)


def _display_kw(args):
    from . import parsing

    return dict(window=parsing.parse_window(args.window), gamma=args.gamma, invert=args.invert, mode=args.mode,
                k=args.k)


def _progress(i: int, n: int, t0: float, out=sys.stderr) -> None:
    width = 30
    done = int(width * i / n)
    rate = (time.perf_counter() - t0) / max(i, 1)
    out.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} frames  {1e3 * rate:.0f} ms/frame")
    if i == n:
        out.write("\n")
    out.flush()


# ---------------------------------------------------------------------------- commands
def cmd_serve(args) -> int:
    import uvicorn

    from .service.app import create_app
    from .service.settings import Settings
    from .service.store import DataDirInUse, check_data_dir_free

    # the FVR_* environment, with the command line's options on top
    settings = Settings.from_env(data_dir=args.data_dir or None, demo=False if args.no_demo else None)
    try:  # a clear message instead of a failed start-up (the store takes the lock itself)
        check_data_dir_free(settings.data_dir)
    except DataDirInUse as exc:
        print(f"fvr serve: {exc}", file=sys.stderr)
        return 2
    app = create_app(settings)
    print(f"fvr-numba: http://{args.host}:{args.port}  (API docs at /docs; warming up the kernels first)", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level)
    return 0


def cmd_render(args) -> int:
    import fvr_numba as fvr
    from . import imaging

    kw = _render_kw(args)
    display = _display_kw(args)
    spec, tprep, meta = _prepared(args, shading=bool(kw["lights"]))
    size, pixel, center = _geometry(spec, args)
    view = fvr.View(args.azimuth, args.elevation, args.roll)
    t0 = time.perf_counter()
    img = fvr.render(spec, view, size, pixel_size=pixel, center=center, **kw)
    trender = time.perf_counter() - t0
    out = Path(args.output)
    fmt = out.suffix.lower().lstrip(".") or "png"
    if fmt == "jpeg":
        fmt = "jpg"
    if fmt == "npy":
        np.save(out, img)
    else:
        data, _ = imaging.render_image(img, fmt, **display)
        out.write_bytes(data)
    print(f"{out}: {img.shape[1]}x{img.shape[0]} {'RGB' if img.ndim == 3 else 'grey'}, {pixel:.4g} mm/pixel, "
          f"prepare {tprep:.2f} s, render {1e3 * trender:.1f} ms", file=sys.stderr)
    if args.json:  # what the HTTP service's headers say about the same view
        from .orientation import header_value

        anatomical = meta.get("frame") == "LPS"
        info = {"output": str(out), "size": [img.shape[1], img.shape[0]], "pixel_size": pixel, "center": list(center),
                "view": {"azimuth": args.azimuth, "elevation": args.elevation, "roll": args.roll},
                "frame": meta.get("frame"), "axes": header_value(view.patient_orientation(anatomical=False)),
                "patient_orientation": header_value(view.patient_orientation()) if anatomical else None,
                "prepare_seconds": round(tprep, 4), "render_ms": round(1e3 * trender, 2)}
        print(json.dumps(info, indent=1))
    return 0


def cmd_turntable(args) -> int:
    import fvr_numba as fvr

    from .turntable import FORMATS, turntable

    if args.frames < 1 or args.frames > 3600:
        raise ValueError(f"-n must be between 1 and 3600, got {args.frames}")
    out = Path(args.output)
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"turntable writes an animated .gif or .webp, got {out.name!r}")
    kw = _render_kw(args)
    display = _display_kw(args)
    spec, tprep, _ = _prepared(args, shading=bool(kw["lights"]))
    size, pixel, center = _geometry(spec, args)
    t0 = time.perf_counter()
    data, _, info = turntable(spec, fvr.View(args.azimuth, args.elevation, args.roll), args.frames, size,
                              fmt=fmt, fps=args.fps, pixel_size=pixel, center=center,
                              progress=None if args.quiet else (lambda i, n: _progress(i, n, t0)),
                              **display, **kw)
    out.write_bytes(data)
    w, h = info["size"]
    print(f"{out}: {info['frames']} frames {w}x{h}, prepare {tprep:.2f} s, "
          f"{1e3 * (time.perf_counter() - t0) / info['frames']:.1f} ms/frame", file=sys.stderr)
    return 0


def _prediction(shape, dtype, quality: str) -> dict:
    """The model's cost of preparing a volume (:func:`fvr_numba.preparation.estimate`), plain and
    with shading: seconds, peak memory with the spectrum in RAM (``fvr render``) and written to
    a file (``prepare(out=)``, as the service does), the spectrum's size."""
    from .preparation import estimate

    dt = np.dtype(dtype)
    out = {"quality": quality}
    for name, shading in (("plain", False), ("shading", True)):
        ram = estimate(shape, quality=quality, shading=shading, input_dtype=dt)
        f = estimate(shape, quality=quality, shading=shading, out=True, input_dtype=dt)
        out[name] = {"seconds": round(ram["seconds"], 4), "peak_bytes": ram["peak_bytes"],
                     "peak_bytes_to_file": f["peak_bytes"], "spectrum_bytes": ram["spectrum_bytes"],
                     "file_bytes": f["file_bytes"], "temp_bytes_on_disk": f["temp_bytes"] if f["temp_on_disk"] else 0}
    return out


def _bytes(n) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


def _prediction_lines(pred: dict) -> list[str]:
    lines = [("prepare model", f"quality={pred['quality']}, predicted for this project's 2-core machine "
                               "(fvr_numba.preparation.estimate, before preparing)")]
    for name in ("plain", "shading"):
        e = pred[name]
        t = f"~{e['seconds']:.1f} s" if e["seconds"] >= 0.1 else "< 0.1 s"
        lines.append((f"prepare {name}", f"{t}, peak memory {_bytes(e['peak_bytes'])} "
                                          f"({_bytes(e['peak_bytes_to_file'])} writing the spectrum to a file, as "
                                          f"fvr serve does), spectrum {_bytes(e['spectrum_bytes'])}"))
    return lines


def cmd_info(args) -> int:
    import fvr_numba as fvr
    from . import io as fio

    # the header first: the model's prediction before any voxel is read (formats whose header
    # gives the shape; the others are read whole first)
    header = None
    if args.volume != "demo" and Path(args.volume).exists():
        header = fio.read_header(args.volume, shape=args.shape, dtype=args.dtype, byteorder=args.byteorder,
                                 array=args.array)
    pred = _prediction(header["shape"], header["dtype"], args.quality) if header else None
    if pred is not None and not args.json:
        print(f"{'header':>18}: {header['format']}, shape_zyx {header['shape']}, {header['dtype']}", flush=True)
        for k, v in _prediction_lines(pred):
            print(f"{k:>18}: {v}", flush=True)
    if header is not None and args.header_only:
        stats = {"file": str(Path(args.volume).name), "format": header["format"], "shape_zyx": header["shape"],
                 "dtype": header["dtype"], "voxels": header["voxels"], "header_only": True, "prepare": pred}
        if args.json:
            print(json.dumps(stats, indent=1))
        return 0
    vol, meta = _load(args)
    sp = (1.0, 1.0, 1.0) if args.voxel_units else tuple(meta["spacing"])
    stats = {
        "file": "demo" if args.volume == "demo" else str(Path(args.volume).name),
        "format": meta["format"], "shape_zyx": list(vol.shape), "dtype": meta["dtype"],
        "spacing_zyx": list(sp), "min": float(vol.min()), "max": float(vol.max()),
        "mean": float(vol.mean(dtype=np.float64)), "voxels": int(vol.size), "bytes": int(vol.nbytes),
        "default_view_size": list(fvr.default_size(vol.shape, min(sp), sp)),
        "frame": meta.get("frame"), "reoriented": meta.get("reoriented", ""),
    }
    printed = pred is not None
    if pred is None:
        pred = _prediction(vol.shape, vol.dtype, args.quality)
    stats["prepare"] = pred
    if args.json:
        print(json.dumps(stats, indent=1))
    else:
        for k, v in stats.items():
            if k != "prepare":
                print(f"{k:>18}: {v}")
        if not printed:
            for k, v in _prediction_lines(pred):
                print(f"{k:>18}: {v}")
    return 0


# ---------------------------------------------------------------------------- parser
def _volume_args(p):
    p.add_argument("volume", help="a volume file (.npy .npz .nrrd .raw .nii .nii.gz .mrc .tif, a .zip of DICOM "
                                  "slices, a .zip/.tar(.gz) of slices) or 'demo'")
    p.add_argument("--shape", help=".raw, raw slices in an archive, an atlas image: z,y,x")
    p.add_argument("--dtype", default="uint16", help=".raw and raw slices: uint8, int16, uint16, float32, ... (default uint16)")
    p.add_argument("--byteorder", default="little", choices=["little", "big"], help=".raw and raw slices: byte order")
    p.add_argument("--array", help=".npz: the member to read (default the first)")
    p.add_argument("--spacing", help="dz,dy,dx voxel spacing in mm (overrides the file's; .npy/.raw have none)")
    p.add_argument("--voxel-units", action="store_true", help="ignore the file's voxel spacing (cubic voxels)")


def _view_args(p):
    p.add_argument("--azimuth", type=float, default=0.0, help="degrees (rotation about world y)")
    p.add_argument("--elevation", type=float, default=0.0, help="degrees (about world x)")
    p.add_argument("--roll", type=float, default=0.0, help="degrees (about the view axis)")
    p.add_argument("--size", type=int, help="square image side in pixels; the volume's diagonal fits it")
    p.add_argument("--zoom", type=float, default=1.0, help="magnification on top of the fit")
    p.add_argument("--pixel-size", type=float, help="mm per pixel (overrides the fit and --zoom)")
    p.add_argument("--center", help="cu,cv: pan the image window, in mm (u right, v down)")
    p.add_argument("--depth-cue", type=float, default=0.0, help="0..1: fade with distance")
    p.add_argument("--depth-cue-mode", choices=["linear", "sine"], default="linear")
    p.add_argument("--ambient", type=float, help="ambient term (gives RGB)")
    p.add_argument("--light", action="append", help="direction:colour, e.g. right:red or top-left:33ff33 (repeat, up to 8)")
    p.add_argument("--window", default="auto", help="'auto' or lo,hi")
    p.add_argument("--gamma", type=float, default=1.0)
    p.add_argument("--invert", action="store_true")
    p.add_argument("--clip", action="store_true", help="zero the pixels outside the volume's outline (ringing only)")
    p.add_argument("--mode", choices=["line", "xray"], default="line", help="xray: exp(-k P), the radiograph look")
    p.add_argument("--k", type=float, help="x-ray attenuation (default from the window)")
    p.add_argument("--quality", choices=["fast", "balanced", "high"], default="balanced")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fvr", description="Frequency-domain volume rendering (Totsuka & Levoy 1993).")
    ap.add_argument("--version", action="version", version=f"fvr-numba {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="start the HTTP service and the rotate page")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", help="where prepared spectra are kept (FVR_DATA_DIR)")
    p.add_argument("--no-demo", action="store_true", help="do not load the built-in demo volume")
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("render", help="render one view to an image (.png .webp .jpg, or .npy floats)")
    _volume_args(p)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--json", action="store_true", help="print the view's geometry and orientation as JSON "
                                                      "(patient_orientation rows\\columns, e.g. L\\P, for LPS volumes)")
    _view_args(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("turntable", help="an animated GIF or WebP rotating about the screen's vertical axis")
    _volume_args(p)
    p.add_argument("-n", "--frames", type=int, default=36)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--fps", type=float, default=12.0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _view_args(p)
    p.set_defaults(func=cmd_turntable)

    p = sub.add_parser("info", help="shape, dtype, spacing and value range of a volume, and the predicted cost "
                                    "of preparing it (memory, time, spectrum size)")
    _volume_args(p)
    p.add_argument("--json", action="store_true")
    p.add_argument("--quality", choices=["fast", "balanced", "high"], default="balanced",
                   help="the preset the prediction is for")
    p.add_argument("--header-only", action="store_true",
                   help="do not read the voxels (formats whose header gives the shape: .npy .npz .raw .nrrd "
                        ".nii .mrc zarr); the others are read anyway")
    p.set_defaults(func=cmd_info)
    return ap


def _version() -> str:
    try:
        from . import __version__

        return __version__
    except Exception:  # pragma: no cover
        return "?"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, OSError) as exc:
        print(f"fvr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
