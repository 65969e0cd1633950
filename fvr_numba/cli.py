"""The ``fvr`` command: serve, render, turntable, info.

    fvr serve [--host 127.0.0.1] [--port 8000] [--data-dir DIR]
    fvr render VOLUME -o out.png [--azimuth A --elevation E --roll R --size N --depth-cue C
                                  --ambient A --light right:red ...]
    fvr render CT -o drr.png --drr [--kev 80 | --mu-water 0.0184] [--bone 200,1.3]
    fvr render CT -o poly.png --drr --materials --kvp 120 --filtration al:2.5 [--weights bone:1]
    fvr render CT -o femur.png --labels seg.nii.gz --weights 3:1,7:1
    fvr render CT -o tf.png --basis 8 --transfer -1000:0,300:0,1500:1
    fvr turntable VOLUME -n 36 -o turn.gif      (or turn.webp; the channel flags of render too)
    fvr info VOLUME [--quality Q] [--header-only] [--json]
    fvr batch VOLUME_OR_SPECTRUM (--poses FILE | --orbit N | --random N) -o views.zarr
                                  [--materials --weights bone:1 | --drr --kvp 120 | --all-channels]

VOLUME is a file in any format the service accepts (``fvr render --help`` lists them, from the
format table of :mod:`fvr_numba.io.formats`) or ``demo`` for the built-in CT head.  ``--spacing
dz,dy,dx`` (mm) sets the voxel spacing, ``--pixel-size`` (mm) and ``--center cu,cv`` (mm) zoom
and pan.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np


def _load(args):
    from . import io as fio

    spacing = fio.parse_spacing(args.spacing) if getattr(args, "spacing", None) else None
    if args.volume == "demo":  # in Hounsfield units for DRRs (fvr_numba.drr.calibrate_hu)
        hu = getattr(args, "drr", False) or getattr(args, "units", None) == "hu" or getattr(args, "materials", False)
        vol, meta = fio.load_demo(units="hu" if hu else None)
    else:
        p = Path(args.volume)
        if not (p.is_file() or p.is_dir() and fio.sniff_format(p, p.name) == "zarr"):
            raise fio.VolumeError(f"no such file: {args.volume}")
        vol, meta = fio.read_volume(
            p,
            shape=getattr(args, "shape", None),
            dtype=getattr(args, "dtype", "uint16"),
            byteorder=getattr(args, "byteorder", "little"),
            array=getattr(args, "array", None),
            max_voxels=getattr(args, "max_voxels", fio.DEFAULT_MAX_VOXELS),
            spacing=spacing,
        )
    if spacing is not None:
        meta["spacing"] = spacing
    return vol, meta


def _prepared(args, shading: bool, units=None, bone=None, channels=None):
    import fvr_numba as fvr

    vol, meta = _load(args)
    sp = (1.0, 1.0, 1.0) if args.voxel_units else tuple(meta["spacing"])
    t0 = time.perf_counter()
    kw = dict(quality=args.quality, shading=shading, spacing=sp, units=units, bone=bone, budgets=_prep_budgets())
    if args.volume == "demo" and not channels:  # the demo's spectrum is kept for the next run
        from .demo_cache import cached_prepare

        spec, meta["cached"] = cached_prepare(vol, **kw)
    else:
        spec = fvr.prepare(vol, **kw, **(channels or {}))
    return spec, time.perf_counter() - t0, meta


def _prep_budgets():
    """prepare's memory budgets from FVR_PREP_SLAB_BYTES / _RAM_TEMP_BYTES / _T1_RAM_BYTES."""
    import os

    from .prep_plan import Budgets

    return Budgets.from_env(os.environ)


def _drr_options(args):
    """(units, bone, render keywords) of --drr, --units, --mu-water, --kev and --bone.

    --drr renders the physical radiograph I/I0 and implies --units hu (the volume holds CT
    numbers); --units hu alone prepares max(HU + 1000, 0) and renders its line integrals;
    --mu-water (per mm) or --kev (30..200, NIST water) set mu_water and need --drr; --bone
    (threshold_hu,scale, or a scale above 200 HU) needs CT numbers."""
    from . import drr

    names = {"mu_water": "--mu-water", "kev": "--kev", "bone": "--bone"}
    if (args.mu_water is not None or args.kev is not None) and not args.drr:
        raise ValueError("--mu-water and --kev need --drr")
    if args.drr and args.units == "none":
        raise ValueError("--drr needs CT numbers: --units hu (its default)")
    units = "hu" if args.drr or args.units == "hu" or (getattr(args, "materials", False) and not args.units) else None
    if args.bone and units is None:
        raise ValueError("--bone maps CT numbers: it needs --drr or --units hu")
    bone = drr.parse_bone(args.bone, names)
    kw = {}
    if args.drr:
        if args.mode != "line" or args.k is not None:
            raise ValueError("--mode and --k are the line-integral display's: --drr shows I/I0 as a radiograph")
        kw = dict(drr=True, mu_water=drr.resolve_mu_water(args.mu_water, args.kev, names))
        if getattr(args, "materials", False):  # per-material attenuation: kev (or kvp), not mu_water
            if args.mu_water is not None:
                raise ValueError("--mu-water: a --materials DRR takes --kev or --kvp (per-material attenuation)")
            kw = dict(drr=True, kev=args.kev)
    return units, bone, kw


def _pairs(text, flag, key=str):
    out = []
    for part in str(text).split(","):
        k, sep, v = part.strip().rpartition(":")
        try:
            if not sep:
                raise ValueError
            out.append((key(k.strip()), float(v)))
        except ValueError:
            raise ValueError(f"{flag} must be key:number pairs separated by commas, got {text!r}") from None
    return out


def _channel_options(args):
    """(prepare keywords, render keywords) of --materials, --labels, --label-mode, --basis,
    --weights, --channel, --transfer, --all-channels, --kvp, --filtration and --detector
    (:mod:`fvr_numba.channels`, :mod:`fvr_numba.polychromatic`)."""
    prep, kw = {}, {}
    if args.materials:
        prep["materials"] = "auto"
    if args.labels:
        prep.update(labels=args.labels, label_mode=args.label_mode)
    elif args.label_mode != "mask":
        raise ValueError("--label-mode needs --labels")
    if args.basis:
        parts = args.basis.split(",")
        try:
            prep["basis"] = int(parts[0]) if len(parts) == 1 else [float(v) for v in parts]
        except ValueError:
            raise ValueError(f"--basis must be an integer K or knots v0,v1,..., got {args.basis!r}") from None
    if args.weights and args.channel:
        raise ValueError("give --weights or --channel, not both")
    if args.weights:
        kw["weights"] = dict(_pairs(args.weights, "--weights"))
    elif args.channel:
        kw["weights"] = {args.channel: 1.0}
    if args.transfer:
        kw["transfer"] = _pairs(args.transfer, "--transfer", float)
    if args.all_channels:
        kw["channels"] = True
    if args.kvp is not None:
        kw["kvp"] = args.kvp
    if args.filtration:
        kw["filtration"] = dict(_pairs(args.filtration, "--filtration"))
    if args.detector:
        kw["detector"] = args.detector
    return prep, kw


def _film_channels(args, command: str):
    """(prepare keywords, render keywords) of the channel flags for ``command`` (turntable,
    batch): as ``fvr render`` takes them, but a film or PNGs show one image per view, so
    --all-channels is refused there (batch writes the (N, C, H, W) images into its zarr)."""
    prep, kw = _channel_options(args)
    if kw.get("channels"):
        if command == "turntable":
            raise ValueError("--all-channels: a turntable's frame is one image; give --weights or --channel")
        if args.png_dir or args.gif:
            raise ValueError(
                "--all-channels writes (N, C, H, W) channel images into the zarr array: --png-dir and --gif "
                "show one image per view; give --weights or --channel for them"
            )
    return prep, kw


#: How the command line spells the view's parameters in error messages.
_OPTION_NAMES = {"pixel_size": "--pixel-size", "zoom": "--zoom"}


def _geometry(spec, args):
    """(size, pixel_size, center): the volume's physical diagonal fits the image (one pixel per
    smallest spacing by default), divided by --zoom; --pixel-size (mm) overrides the fit."""
    from . import parsing

    size, pixel = parsing.fit_geometry(
        spec.shape, spec.spacing, size=args.size, zoom=args.zoom, pixel_size=args.pixel_size, names=_OPTION_NAMES
    )
    return size, pixel, parsing.parse_center(args.center, name="--center")


def _render_kw(args):
    from . import parsing

    lights = parsing.parse_lights(args.light)
    kw = dict(
        depth_cue=args.depth_cue,
        depth_cue_mode=args.depth_cue_mode,
        ambient=args.ambient,
        lights=lights or None,
        preview=False,
        clip=args.clip,
    )
    model = getattr(args, "model", "bandlimited")
    if model != "bandlimited":  # only then: a batch's options fingerprint stays what it was
        kw["model"] = model
    return kw


def _display_kw(args):
    from . import parsing

    return dict(
        window=parsing.parse_window(args.window),
        gamma=args.gamma,
        invert=args.invert,
        mode="drr" if getattr(args, "drr", False) else args.mode,
        k=args.k,
    )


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
    from .service import serving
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
    print(
        f"fvr-numba: http://{args.host}:{args.port}  (API docs at /docs; kernels compile in the background:"
        " /api/health says state warming, then ready)",
        flush=True,
    )
    # uvicorn with the connection bounds of the settings (keep-alive, head and body timeouts,
    # the connection limit, the header size) and a shutdown that ends within FVR_SHUTDOWN_SECONDS
    serving.serve(app, settings, host=args.host, port=args.port, log_level=args.log_level)
    return 0


def cmd_render(args) -> int:
    import fvr_numba as fvr

    from . import imaging

    kw = _render_kw(args)
    units, bone, drr_kw = _drr_options(args)
    kw.update(drr_kw)
    chan_prep, chan_kw = _channel_options(args)
    kw.update(chan_kw)
    if chan_kw.get("channels") and not args.output.lower().endswith(".npy"):
        raise ValueError("--all-channels writes the (C, H, W) channel images: give -o FILE.npy")
    display = _display_kw(args)
    spec, tprep, meta = _prepared(args, shading=bool(kw["lights"]), units=units, bone=bone, channels=chan_prep)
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
    rows, cols = img.shape[-2:] if chan_kw.get("channels") else img.shape[:2]
    what = "RGB" if img.ndim == 3 else "grey"
    if args.drr:
        what = "DRR (I/I0, mu_water {:.5g}/mm)".format(kw["mu_water"]) if "mu_water" in kw else "DRR (I/I0, materials)"
    if chan_kw.get("channels"):
        what = f"{img.shape[0]} channel images ({', '.join(spec.channels) or 'data'})"
    print(
        f"{out}: {rows}x{cols} (rows x columns) {what}, {pixel:.4g} mm/pixel, "
        f"prepare {tprep:.2f} s{' (kept from an earlier run)' if meta.get('cached') else ''}, "
        f"render {1e3 * trender:.1f} ms",
        file=sys.stderr,
    )
    if args.json:  # what the HTTP service's headers say about the same view
        from .orientation import header_value

        anatomical = meta.get("frame") == "LPS"
        info = {
            "output": str(out),
            "size": [rows, cols],  # (rows, columns), as everywhere
            "pixel_size": pixel,
            "center": list(center),
            "view": {"azimuth": args.azimuth, "elevation": args.elevation, "roll": args.roll},
            "frame": meta.get("frame"),
            "axes": header_value(view.patient_orientation(anatomical=False)),
            "patient_orientation": header_value(view.patient_orientation()) if anatomical else None,
            "units": units,
            "bone": None if bone is None else list(bone),
            "mu_water": kw.get("mu_water"),
            "channels": list(spec.channels),
            "range": [float(img.min()), float(img.max())],
            "prepare_seconds": round(tprep, 4),
            "render_ms": round(1e3 * trender, 2),
        }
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
    chan_prep, chan_kw = _film_channels(args, "turntable")
    kw = _render_kw(args)
    units, bone, drr_kw = _drr_options(args)
    kw.update(drr_kw)
    kw.update(chan_kw)
    display = _display_kw(args)
    spec, tprep, _ = _prepared(args, shading=bool(kw["lights"]), units=units, bone=bone, channels=chan_prep)
    size, pixel, center = _geometry(spec, args)
    t0 = time.perf_counter()
    data, _, info = turntable(
        spec,
        fvr.View(args.azimuth, args.elevation, args.roll),
        args.frames,
        size,
        fmt=fmt,
        fps=args.fps,
        pixel_size=pixel,
        center=center,
        progress=None if args.quiet else (lambda i, n, stage: _progress(i, n, t0)),
        **display,
        **kw,
    )
    out.write_bytes(data)
    rows, cols = info["size"]
    print(
        f"{out}: {info['frames']} frames of {rows}x{cols} (rows x columns), prepare {tprep:.2f} s, "
        f"{1e3 * (time.perf_counter() - t0) / info['frames']:.1f} ms/frame",
        file=sys.stderr,
    )
    return 0


def _prediction(shape, dtype, quality: str) -> dict:
    """The model's cost of preparing a volume (:func:`fvr_numba.preparation.estimate`), plain and
    with shading: seconds, peak memory with the spectrum in RAM (``fvr render``) and written to
    a file (``prepare(path=)``, as the service does), the spectrum's size."""
    from .preparation import estimate

    dt = np.dtype(dtype)
    out = {"quality": quality}
    for name, shading in (("plain", False), ("shading", True)):
        budgets = _prep_budgets()
        ram = estimate(shape, quality=quality, shading=shading, input_dtype=dt, budgets=budgets)
        f = estimate(shape, quality=quality, shading=shading, path=True, input_dtype=dt, budgets=budgets)
        out[name] = {
            "seconds": round(ram["seconds"], 4),
            "peak_bytes": ram["peak_bytes"],
            "peak_bytes_to_file": f["peak_bytes"],
            "spectrum_bytes": ram["spectrum_bytes"],
            "file_bytes": f["file_bytes"],
            "temp_bytes_on_disk": f["temp_bytes"] if f["temp_on_disk"] else 0,
        }
    return out


def _bytes(n) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


def _prediction_lines(pred: dict) -> list[str]:
    lines = [
        (
            "prepare model",
            f"quality={pred['quality']}, predicted for this project's 2-core machine "
            "(fvr_numba.preparation.estimate, before preparing)",
        )
    ]
    for name in ("plain", "shading"):
        e = pred[name]
        t = f"~{e['seconds']:.1f} s" if e["seconds"] >= 0.1 else "< 0.1 s"
        lines.append(
            (
                f"prepare {name}",
                f"{t}, peak memory {_bytes(e['peak_bytes'])} "
                f"({_bytes(e['peak_bytes_to_file'])} writing the spectrum to a file, as "
                f"fvr serve does), spectrum {_bytes(e['spectrum_bytes'])}",
            )
        )
    return lines


def cmd_info(args) -> int:
    import fvr_numba as fvr

    from . import io as fio

    # the header first: the model's prediction before any voxel is read (formats whose header
    # gives the shape; the others are read whole first)
    header = None
    if args.volume != "demo" and Path(args.volume).exists():
        header = fio.read_header(
            args.volume, shape=args.shape, dtype=args.dtype, byteorder=args.byteorder, array=args.array
        )
    pred = _prediction(header["shape"], header["dtype"], args.quality) if header else None
    if pred is not None and not args.json:
        print(f"{'header':>18}: {header['format']}, shape_zyx {header['shape']}, {header['dtype']}", flush=True)
        for k, v in _prediction_lines(pred):
            print(f"{k:>18}: {v}", flush=True)
    if header is not None and args.header_only:
        stats = {
            "file": str(Path(args.volume).name),
            "format": header["format"],
            "shape_zyx": header["shape"],
            "dtype": header["dtype"],
            "voxels": header["voxels"],
            "header_only": True,
            "prepare": pred,
        }
        if args.json:
            print(json.dumps(stats, indent=1))
        return 0
    vol, meta = _load(args)
    sp = (1.0, 1.0, 1.0) if args.voxel_units else tuple(meta["spacing"])
    stats = {
        "file": "demo" if args.volume == "demo" else str(Path(args.volume).name),
        "format": meta["format"],
        "shape_zyx": list(vol.shape),
        "dtype": meta["dtype"],
        "spacing_zyx": list(sp),
        "min": float(vol.min()),
        "max": float(vol.max()),
        "mean": float(vol.mean(dtype=np.float64)),
        "voxels": int(vol.size),
        "bytes": int(vol.nbytes),
        "default_view_size": list(fvr.default_size(vol.shape, min(sp), sp)),
        "frame": meta.get("frame"),
        "reoriented": meta.get("reoriented", ""),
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
def _formats_text() -> str:
    from .io import formats_text  # the format table's own list

    return formats_text()


def _volume_args(p):
    p.add_argument(
        "volume",
        help=f"a volume file ({_formats_text()}; an atlas image with --shape) or 'demo'",
    )
    p.add_argument("--shape", help=".raw, raw slices in an archive, an atlas image: z,y,x")
    p.add_argument(
        "--dtype", default="uint16", help=".raw and raw slices: uint8, int16, uint16, float32, ... (default uint16)"
    )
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
    p.add_argument("--depth-cue-mode", choices=["linear", "sine"], default="linear", help="the cue's shape")
    p.add_argument("--ambient", type=float, help="ambient term (gives RGB)")
    p.add_argument(
        "--light", action="append", help="direction:colour, e.g. right:red or top-left:33ff33 (repeat, up to 8)"
    )
    p.add_argument("--window", default="auto", help="'auto' or lo,hi")
    p.add_argument("--gamma", type=float, default=1.0, help="display gamma (> 1 brightens mid-tones)")
    p.add_argument("--invert", action="store_true", help="invert the display (a DRR: air white)")
    p.add_argument("--clip", action="store_true", help="zero the pixels outside the volume's outline (ringing only)")
    p.add_argument(
        "--model",
        choices=["bandlimited", "trilinear", "voxel"],
        default="bandlimited",
        help="the object projected: the band-limited volume, the trilinear one, or box voxels (as Siddon's ray sum)",
    )
    p.add_argument("--mode", choices=["line", "xray"], default="line", help="xray: exp(-k P), the radiograph look")
    p.add_argument("--k", type=float, help="x-ray attenuation (default from the window)")
    p.add_argument(
        "--quality", choices=["fast", "balanced", "high"], default="balanced", help="the preparation's accuracy preset"
    )
    _drr_args(p)


def _drr_args(p):
    g = p.add_argument_group("physical DRRs (a CT in Hounsfield units)")
    g.add_argument(
        "--drr",
        action="store_true",
        help="render the transmitted fraction I/I0 = exp(-mu_water P/1000) of "
        "a CT in HU (implies --units hu); images show attenuation bright "
        "(the log image over the automatic window of I/I0, --window lo,hi in I/I0 units), .npy holds I/I0",
    )
    g.add_argument(
        "--units",
        choices=["hu", "none"],
        help="the volume's values: hu = CT numbers, prepared as max(HU + 1000, 0) (default: hu with --drr, else none)",
    )
    g.add_argument("--mu-water", type=float, help="DRR: water's attenuation per mm (default 0.02059, 60 keV)")
    g.add_argument("--kev", type=float, help="DRR: mu_water of water at this energy (30..200 keV, NIST table)")
    g.add_argument(
        "--bone",
        help="CT numbers: threshold_hu,scale (or a scale above 200 HU): HU above the threshold count scale times",
    )
    g.add_argument("--kvp", type=float, help="--materials DRR: a tungsten tube at this voltage (spekpy, 10..500 kV)")
    g.add_argument("--filtration", help="with --kvp: filters in mm, e.g. al:2.5,cu:0.1 (default al:2.5)")
    g.add_argument("--detector", choices=["energy", "counting"], help="with --kvp: energy-integrating (default)")
    c = p.add_argument_group("channels (one pass, any weights afterwards)")
    c.add_argument("--materials", action="store_true", help="a CT in HU as air / soft / bone partial densities")
    c.add_argument("--labels", help="a label map of the volume's shape (NIfTI, ...): one channel per label")
    c.add_argument("--label-mode", choices=["mask", "value"], default="mask", help="with --labels")
    c.add_argument("--basis", help="K tent channels over the value range (or knots v0,v1,...) for --transfer")
    c.add_argument("--weights", help="the view of sum w_c channel_c: name:w,... (e.g. bone:1,soft:0.2 or 3:1,7:1)")
    c.add_argument("--channel", help="one channel by name (--weights NAME:1)")
    c.add_argument("--transfer", help="a --basis volume's transfer function v0:t0,v1:t1,...")
    c.add_argument(
        "--all-channels",
        action="store_true",
        help="the (C, H, W) channel images: render -o FILE.npy; batch writes (N, C, H, W) into its zarr",
    )


def _serve_environment() -> str:
    """The environment variables of ``fvr serve``, for its ``--help``."""
    from .service.settings import ENVIRONMENT

    width = max(len(k) for k in ENVIRONMENT)
    return "environment:\n" + "\n".join(f"  {k.ljust(width)}  {v}" for k, v in ENVIRONMENT.items())


class _Help(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' layout and shows each option's default where it has one."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "%(default)" in text or "default" in text or d is None or d is False or d is argparse.SUPPRESS:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return f"{text} (default: %(default)s)" if text else "default: %(default)s"
        return text


#: Each subcommand's examples (its --help's epilog); they run as written from the project folder.
EXAMPLES = {
    "serve": "  fvr serve                          # http://127.0.0.1:8000, the demo CT head loaded\n"
    "  fvr serve --port 8080 --no-demo --data-dir /srv/fvr",
    "render": "  fvr render demo -o head.png --azimuth 30 --elevation 15\n"
    "  fvr render demo -o lit.png --light right:red --light top:33ff33 --ambient 0.2\n"
    "  fvr render demo -o drr.png --drr --kev 80      # a radiograph of the demo head (in HU)\n"
    "  fvr render scan.nrrd -o view.npy --size 512     # the line integrals as float32",
    "turntable": "  fvr turntable demo -n 36 -o turn.gif\n  fvr turntable demo -n 24 -o drr-turn.webp --drr\n"
    "  fvr turntable demo -n 24 -o bone-turn.gif --materials --channel bone   # one channel's film",
    "info": "  fvr info demo\n  fvr info scan.nii.gz --header-only --json",
    "batch": "  fvr batch demo --orbit 36 -o orbit.zarr --size 128\n"
    "  fvr batch demo --random 1000 --seed 1 -o random.zarr --drr --png-dir random-png\n"
    "  fvr batch demo --orbit 36 -o poly.zarr --size 128 --drr --materials --kvp 120   # polyenergetic\n"
    "  fvr batch demo --orbit 36 -o mats.zarr --size 128 --materials --all-channels    # (N, 3, H, W)",
}


def _subparser(sub, name: str, **kw):
    """A subcommand with the house formatter and its examples."""
    return sub.add_parser(name, formatter_class=_Help, epilog="examples:\n" + EXAMPLES[name], **kw)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fvr",
        description="Frequency-domain volume rendering (Totsuka & Levoy 1993).",
        epilog="examples:\n"
        + "\n".join(EXAMPLES[k].splitlines()[0] for k in EXAMPLES)
        + "\n\n'fvr COMMAND --help' shows a command's options, defaults and examples.",
        formatter_class=_Help,
    )
    ap.add_argument("--version", action="version", version=f"fvr-numba {_version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = _subparser(
        sub,
        "serve",
        help="start the HTTP service and the rotate page",
        description="Start the HTTP service and the rotate page.  Limits and connection bounds come from "
        "the environment (below); the options override FVR_DATA_DIR and FVR_DEMO.",
    )
    p.epilog = _serve_environment() + "\n\n" + p.epilog
    p.add_argument("--host", default="127.0.0.1", help="the address to listen on")
    p.add_argument("--port", type=int, default=8000, help="the port to listen on")
    p.add_argument("--data-dir", help="where prepared spectra are kept (FVR_DATA_DIR)")
    p.add_argument("--no-demo", action="store_true", help="do not load the built-in demo volume")
    p.add_argument(
        "--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"], help="uvicorn's"
    )
    p.set_defaults(func=cmd_serve)

    p = _subparser(sub, "render", help="render one view to an image (.png .webp .jpg, or .npy floats)")
    _volume_args(p)
    p.add_argument("-o", "--output", required=True, help="the image to write: .png .webp .jpg, or .npy (float32)")
    p.add_argument(
        "--json",
        action="store_true",
        help="print the view's geometry and orientation as JSON "
        "(patient_orientation rows\\columns, e.g. L\\P, for LPS volumes)",
    )
    _view_args(p)
    p.set_defaults(func=cmd_render)

    p = _subparser(sub, "turntable", help="an animated GIF or WebP rotating about the screen's vertical axis")
    _volume_args(p)
    p.add_argument("-n", "--frames", type=int, default=36, help="frames, 360/n degrees apart")
    p.add_argument("-o", "--output", required=True, help="the film to write: .gif or .webp")
    p.add_argument("--fps", type=float, default=12.0, help="frames per second")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _view_args(p)
    p.set_defaults(func=cmd_turntable)

    p = _subparser(
        sub,
        "info",
        help="shape, dtype, spacing and value range of a volume, and the predicted cost "
        "of preparing it (memory, time, spectrum size)",
    )
    _volume_args(p)
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument(
        "--quality", choices=["fast", "balanced", "high"], default="balanced", help="the preset the prediction is for"
    )
    p.add_argument(
        "--header-only",
        action="store_true",
        help="do not read the voxels (formats whose header gives the shape: .npy .npz .raw .nrrd "
        ".nii .mrc zarr); the others are read anyway",
    )
    p.set_defaults(func=cmd_info)
    _add_batch_parser(sub)
    return ap


# ---------------------------------------------------------------------------- fvr batch
def _add_batch_parser(sub) -> None:
    """``fvr batch``: many views on a Dask cluster (or a local one) into a zarr array."""
    p = _subparser(
        sub,
        "batch",
        help="render many views (a pose file, an orbit, random rotations) into a zarr "
        "array, on a Dask cluster or local worker processes",
    )
    p.description = (
        "VOLUME is a volume file, 'demo', or a spectrum file (.fvr, e.g. a service data dir's <id>.fvr); "
        "a volume is prepared first to <output without suffix>.fvr beside the output."
    )
    _volume_args(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument(
        "--poses", help="a pose file: .npy of (N,3) degrees or (N,3,3) matrices, or .csv azimuth,elevation,roll"
    )
    g.add_argument(
        "--orbit", type=int, metavar="N", help="N views turning about --orbit-axis (from --azimuth, at --elevation)"
    )
    g.add_argument("--random", type=int, metavar="N", help="N rotations uniform on SO(3) (--seed)")
    g.add_argument("--fibonacci", type=int, metavar="N", help="N view directions evenly over the sphere")
    p.add_argument("--orbit-axis", default="y", choices=["x", "y", "z"], help="world axis of --orbit (default y)")
    p.add_argument("--seed", type=int, default=0, help="seed of --random (default 0)")
    p.add_argument("-o", "--output", required=True, help="the zarr array to write (e.g. views.zarr)")
    p.add_argument("--chunk", type=int, help="views per task and per zarr chunk (default 64)")
    p.add_argument("--scheduler", help="a Dask scheduler address (tcp://host:8786); default: local worker processes")
    p.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to reach --scheduler (default 10)")
    p.add_argument("--png-dir", help="also write every view as an 8-bit PNG here (one window for all)")
    p.add_argument("--gif", help="also write the views as an animated GIF")
    p.add_argument("--fps", type=float, default=12.0, help="GIF frames per second")
    p.add_argument("--overwrite", action="store_true", help="replace an output written by another batch")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress counter")
    _view_args(p)
    p.set_defaults(func=cmd_batch)


def cmd_batch(args) -> int:
    from . import batch, poses

    chan_prep, chan_kw = _film_channels(args, "batch")
    units, bone, drr_kw = _drr_options(args)
    if args.poses:
        R = poses.load_poses(args.poses)
    elif args.orbit is not None:
        R = poses.orbit(args.orbit, args.elevation, args.orbit_axis, roll=args.roll, start=args.azimuth)
    elif args.random is not None:
        R = poses.random_rotations(args.random, seed=args.seed)
    else:
        R = poses.fibonacci_sphere(args.fibonacci, roll=args.roll)
    kw = _render_kw(args)
    kw.update(drr_kw)
    kw.update(chan_kw)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    spacing = None
    if args.voxel_units:
        spacing = (1.0, 1.0, 1.0)
    elif args.spacing:
        from . import io as fio

        spacing = fio.parse_spacing(args.spacing)
    out = Path(args.output)
    path = batch.spectrum_for(
        args.volume,
        out,
        lambda: _load(args),
        quality=args.quality,
        shading=bool(kw["lights"]),
        units=units,
        bone=bone,
        spacing=spacing,
        channels=chan_prep,
        log=log,
    )
    import fvr_numba as fvr

    size, pixel, center = _geometry(fvr.Spectrum.load(path, mmap=True, verify=False), args)
    client = args.scheduler
    res = batch.render(
        path,
        R,
        out,
        client=client,
        workers=args.workers,
        timeout=args.timeout,
        chunk=args.chunk,
        size=size,
        pixel_size=pixel,
        center=center,
        progress=None if args.quiet else batch.print_progress,
        overwrite=args.overwrite,
        **kw,
    )
    rows, cols = res.shape[-2:] if chan_kw.get("channels") else res.shape[1:3]
    what = f" of {res.shape[1]} channels" if chan_kw.get("channels") else ""
    log(
        f"{out}: {res.shape[0]} views{what} of {rows}x{cols} (rows x columns), {res.chunks_rendered} chunks rendered, "
        f"{res.chunks_skipped} already there, {res.seconds:.1f} s in all"
    )
    if args.png_dir or args.gif:
        w = batch.export_frames(out, png_dir=args.png_dir, gif=args.gif, fps=args.fps, display=_display_kw(args))
        made = ([f"{w['png']} PNGs in {args.png_dir}"] if args.png_dir else []) + (
            [f"{args.gif} ({w['gif']} frames)"] if args.gif else []
        )
        log(f"wrote {' and '.join(made)}, window {w['window'][0]:.4g},{w['window'][1]:.4g}")
    return 0


def _version() -> str:
    try:
        from . import __version__

        return __version__
    except Exception:  # pragma: no cover
        return "?"


#: The core's and the service's spellings of options that the command line spells as flags.
_FLAGS = {
    "shape": "--shape",
    "dtype": "--dtype",
    "byteorder": "--byteorder",
    "array": "--array",
    "spacing": "--spacing",
    "pixel_size": "--pixel-size",
    "overwrite": "--overwrite",
    "units": "--units",
    "drr": "--drr",
    "mu_water": "--mu-water",
    "kev": "--kev",
    "bone": "--bone",
    "quality": "--quality",
    "depth_cue": "--depth-cue",
    "center": "--center",
    # the channel options (fvr_numba.channels, fvr_numba.polychromatic)
    "weights": "--weights",
    "transfer": "--transfer",
    "kvp": "--kvp",
    "filtration": "--filtration",
    "detector": "--detector",
    "materials": "--materials",
    "labels": "--labels",
    "label_mode": "--label-mode",
    "basis": "--basis",
    "channels": "--all-channels",
}
#: Channel options that core messages name at their start ("weights: unknown channel ...").
_LEADING = ("weights", "transfer", "kvp", "filtration", "detector", "label_mode", "labels", "basis")
_LEAD = re.compile(r"^(" + "|".join(_LEADING) + r")(?=[:\[ ])")
_KEYWORD = re.compile(r"\b(" + "|".join(_FLAGS) + r")=('[^']*'|\"[^\"]*\"|[^\s,;)]+(?:,[^\s,;)]+)*)")


def cli_words(message: str) -> str:
    """A message of the core or the readers in the command line's words: ``shape=113,256,256``
    becomes ``--shape 113,256,256``, ``overwrite=True`` ``--overwrite``, ``units='hu'``
    ``--units hu``."""

    def flag(m):
        name, value = _FLAGS[m.group(1)], m.group(2).strip("'\"")
        return name if value == "True" or (value == "auto" and name == "--materials") else f"{name} {value}"

    return _LEAD.sub(lambda m: _FLAGS[m.group(1)], _KEYWORD.sub(flag, message))


#: The optional packages each command may need: (import name, what to install).
EXTRAS = {
    "batch": [("zarr", "zarr"), ("distributed", "dask[distributed]")],
}


def missing_extras(command: str) -> str | None:
    """One line naming the optional packages ``command`` needs and how to install them, or None."""
    import importlib.util

    missing = [pkg for mod, pkg in EXTRAS.get(command, ()) if importlib.util.find_spec(mod) is None]
    if not missing:
        return None
    return (
        f"fvr {command} needs {' and '.join(missing)}, not installed: run "
        f"'.venv/bin/pip install -e \".[dask]\"' in the project's folder (or pip install {' '.join(missing)})"
    )


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    need = missing_extras(args.command)
    if need:
        print(f"fvr {args.command}: error: {need}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except ModuleNotFoundError as exc:  # an optional reader's library
        print(f"fvr {args.command}: error: {exc.name} is not installed (pip install {exc.name})", file=sys.stderr)
        return 2
    except (ValueError, TypeError, OSError, MemoryError) as exc:
        print(f"fvr {args.command}: error: {cli_words(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
