"""The ``fvr`` command: serve, render, turntable, info.

    fvr serve [--host 127.0.0.1] [--port 8000] [--data-dir DIR]
    fvr render VOLUME -o out.png [--azimuth A --elevation E --roll R --size N --depth-cue C
                                  --ambient A --light right:red ...]
    fvr turntable VOLUME -n 36 -o turn.gif
    fvr info VOLUME
    fvr batch VOLUME_OR_SPECTRUM (--poses FILE | --orbit N | --random N) -o views.zarr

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
import os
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
        if not p.is_file():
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
    return spec, time.perf_counter() - t0


def _geometry(spec, args):
    """(size, pixel_size, center): the volume's physical diagonal fits the image (one pixel per
    smallest spacing by default), divided by --zoom; --pixel-size (mm) overrides the fit."""
    import fvr_numba as fvr

    p0 = min(spec.spacing)
    d = fvr.default_size(spec.shape, p0, spec.spacing)
    my, mx = (args.size, args.size) if args.size else d
    if args.pixel_size is not None:
        if not (math.isfinite(args.pixel_size) and args.pixel_size > 0):
            raise ValueError(f"--pixel-size must be a positive number of mm, got {args.pixel_size}")
        pixel = args.pixel_size
    else:
        if not (math.isfinite(args.zoom) and args.zoom > 0):
            raise ValueError(f"--zoom must be positive, got {args.zoom}")
        pixel = p0 * max(d) / min(my, mx) / args.zoom
    center = (0.0, 0.0)
    if args.center:
        try:
            center = tuple(float(v) for v in args.center.split(","))
        except ValueError:
            center = ()
        if len(center) != 2 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"--center must be two numbers cu,cv in mm, got {args.center!r}")
    return (my, mx), pixel, center


def _render_kw(args):
    from . import imaging

    lights = imaging.parse_lights(args.light) if args.light else []
    return dict(depth_cue=args.depth_cue, depth_cue_mode=args.depth_cue_mode, ambient=args.ambient,
                lights=lights or None, preview=False, clip=args.clip)


def _display_kw(args):
    return dict(window=args.window, gamma=args.gamma, invert=args.invert, mode=args.mode, k=args.k)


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

    if args.data_dir:
        os.environ["FVR_DATA_DIR"] = str(args.data_dir)
    if args.no_demo:
        os.environ["FVR_DEMO"] = "0"
    from service.app import create_app
    from service.store import DataDirInUse, Settings, check_data_dir_free

    try:  # a clear message instead of a failed start-up (the store takes the lock itself)
        check_data_dir_free(Settings.from_env().data_dir)
    except DataDirInUse as exc:
        print(f"fvr serve: {exc}", file=sys.stderr)
        return 2
    app = create_app()
    print(f"fvr-numba: http://{args.host}:{args.port}  (API docs at /docs; warming up the kernels first)", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level)
    return 0


def cmd_render(args) -> int:
    import fvr_numba as fvr
    from . import imaging

    kw = _render_kw(args)
    spec, tprep = _prepared(args, shading=bool(kw["lights"]))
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
        data, _ = imaging.render_image(img, fmt, **_display_kw(args))
        out.write_bytes(data)
    print(f"{out}: {img.shape[1]}x{img.shape[0]} {'RGB' if img.ndim == 3 else 'grey'}, {pixel:.4g} mm/pixel, "
          f"prepare {tprep:.2f} s, render {1e3 * trender:.1f} ms", file=sys.stderr)
    return 0


def cmd_turntable(args) -> int:
    import fvr_numba as fvr

    from . import imaging

    def _ry(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    if args.frames < 1 or args.frames > 3600:
        raise ValueError(f"-n must be between 1 and 3600, got {args.frames}")
    kw = _render_kw(args)
    spec, tprep = _prepared(args, shading=bool(kw["lights"]))
    size, pixel, center = _geometry(spec, args)
    R0 = fvr.View(args.azimuth, args.elevation, args.roll).matrix
    frames = []
    t0 = time.perf_counter()
    for i in range(args.frames):
        R = R0 @ _ry(2 * math.pi * i / args.frames)  # about the screen's vertical axis
        frames.append(fvr.render(spec, fvr.View.from_matrix(R), size, pixel_size=pixel, center=center, **kw))
        if not args.quiet:
            _progress(i + 1, args.frames, t0)
    stack = np.stack(frames)
    win = args.window
    if win == "auto":  # one window for the whole film, so it does not flicker
        win = imaging.auto_window(stack)
    px = [imaging.to_uint8(f, **dict(_display_kw(args), window=win))[0] for f in frames]
    out = Path(args.output)
    fmt = out.suffix.lower()
    if fmt == ".gif":
        out.write_bytes(imaging.gif_bytes(px, duration_ms=int(round(1000 / args.fps))))
    else:
        raise ValueError(f"turntable writes an animated .gif, got {out.name!r}")
    print(f"{out}: {len(px)} frames {px[0].shape[1]}x{px[0].shape[0]}, prepare {tprep:.2f} s, "
          f"{1e3 * (time.perf_counter() - t0) / len(px):.1f} ms/frame", file=sys.stderr)
    return 0


def cmd_info(args) -> int:
    import fvr_numba as fvr

    vol, meta = _load(args)
    sp = (1.0, 1.0, 1.0) if args.voxel_units else tuple(meta["spacing"])
    stats = {
        "file": "demo" if args.volume == "demo" else str(Path(args.volume).name),
        "format": meta["format"], "shape_zyx": list(vol.shape), "dtype": meta["dtype"],
        "spacing_zyx": list(sp), "min": float(vol.min()), "max": float(vol.max()),
        "mean": float(vol.mean(dtype=np.float64)), "voxels": int(vol.size), "bytes": int(vol.nbytes),
        "default_view_size": list(fvr.default_size(vol.shape, min(sp), sp)),
    }
    if args.json:
        print(json.dumps(stats, indent=1))
    else:
        for k, v in stats.items():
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
    _view_args(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("turntable", help="an animated GIF rotating about the screen's vertical axis")
    _volume_args(p)
    p.add_argument("-n", "--frames", type=int, default=36)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--fps", type=float, default=12.0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _view_args(p)
    p.set_defaults(func=cmd_turntable)

    p = sub.add_parser("info", help="shape, dtype, spacing and value range of a volume")
    _volume_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)
    _add_batch_parser(sub)
    return ap


# ---------------------------------------------------------------------------- fvr batch
def _add_batch_parser(sub) -> None:
    """``fvr batch``: many views on a Dask cluster (or a local one) into a zarr array."""
    p = sub.add_parser("batch", help="render many views (a pose file, an orbit, random rotations) into a zarr "
                                     "array, on a Dask cluster or local worker processes")
    p.description = ("VOLUME is a volume file, 'demo', or a spectrum file (.fvr, e.g. a service data dir's <id>.fvr); "
                     "a volume is prepared first to <output without suffix>.fvr beside the output.")
    _volume_args(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--poses", help="a pose file: .npy of (N,3) degrees or (N,3,3) matrices, or .csv azimuth,elevation,roll")
    g.add_argument("--orbit", type=int, metavar="N", help="N views turning about --orbit-axis (from --azimuth, at --elevation)")
    g.add_argument("--random", type=int, metavar="N", help="N rotations uniform on SO(3) (--seed)")
    g.add_argument("--fibonacci", type=int, metavar="N", help="N view directions evenly over the sphere")
    p.add_argument("--orbit-axis", default="y", choices=["x", "y", "z"], help="world axis of --orbit (default y)")
    p.add_argument("--seed", type=int, default=0, help="seed of --random (default 0)")
    p.add_argument("-o", "--output", required=True, help="the zarr array to write (e.g. views.zarr)")
    p.add_argument("--chunk", type=int, help="views per task and per zarr chunk (default 64)")
    p.add_argument("--scheduler", help="a Dask scheduler address (tcp://host:8786); default: local worker processes")
    p.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to reach --scheduler (default 10)")
    p.add_argument("--drr", action="store_true", help="physical DRR I/I0 from a CT in HU (prepares with units=hu)")
    p.add_argument("--mu-water", type=float, help="DRR: water's attenuation per mm (default 0.02059, 60 keV)")
    p.add_argument("--kev", type=float, help="DRR: mu_water of water at this energy (30..200 keV, NIST table)")
    p.add_argument("--bone", help="DRR: threshold_hu,scale: HU above the threshold count scale times")
    p.add_argument("--png-dir", help="also write every view as an 8-bit PNG here (one window for all)")
    p.add_argument("--gif", help="also write the views as an animated GIF")
    p.add_argument("--fps", type=float, default=12.0, help="GIF frames per second")
    p.add_argument("--overwrite", action="store_true", help="replace an output written by another batch")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress counter")
    _view_args(p)
    p.set_defaults(func=cmd_batch)


def cmd_batch(args) -> int:
    from . import batch, drr, poses

    if args.mu_water is not None and args.kev is not None:
        raise ValueError("give --mu-water or --kev, not both")
    if (args.mu_water is not None or args.kev is not None or args.bone) and not args.drr:
        raise ValueError("--mu-water, --kev and --bone need --drr")
    bone = None
    if args.bone:
        try:
            bone = tuple(float(v) for v in args.bone.split(","))
        except ValueError:
            bone = ()
        if len(bone) != 2:
            raise ValueError(f"--bone must be threshold_hu,scale, got {args.bone!r}")
    if args.poses:
        R = poses.load_poses(args.poses)
    elif args.orbit is not None:
        R = poses.orbit(args.orbit, args.elevation, args.orbit_axis, roll=args.roll, start=args.azimuth)
    elif args.random is not None:
        R = poses.random_rotations(args.random, seed=args.seed)
    else:
        R = poses.fibonacci_sphere(args.fibonacci, roll=args.roll)
    kw = _render_kw(args)
    if args.drr:
        kw.update(drr=True, mu_water=drr.mu_water_at(args.kev) if args.kev is not None else args.mu_water)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    spacing = None
    if args.voxel_units:
        spacing = (1.0, 1.0, 1.0)
    elif args.spacing:
        from . import io as fio

        spacing = fio.parse_spacing(args.spacing)
    out = Path(args.output)
    path = batch.spectrum_for(args.volume, out, lambda: _load(args), quality=args.quality,
                              shading=bool(kw["lights"]), units="hu" if args.drr else None, bone=bone,
                              spacing=spacing, log=log)
    import fvr_numba as fvr

    size, pixel, center = _geometry(fvr.Spectrum.load(path, mmap=True, verify=False), args)
    client = args.scheduler
    res = batch.render(path, R, out, client=client, workers=args.workers, timeout=args.timeout, chunk=args.chunk,
                       size=size, pixel_size=pixel, center=center, progress=not args.quiet,
                       overwrite=args.overwrite, **kw)
    log(f"{out}: {res.shape[0]} views {res.shape[2]}x{res.shape[1]}, {res.chunks_rendered} chunks rendered, "
        f"{res.chunks_skipped} already there, {res.seconds:.1f} s in all")
    if args.png_dir or args.gif:
        w = batch.export_frames(out, png_dir=args.png_dir, gif=args.gif, fps=args.fps, display=_display_kw(args))
        made = ([f"{w['png']} PNGs in {args.png_dir}"] if args.png_dir else []) + ([f"{args.gif} ({w['gif']} frames)"] if args.gif else [])
        log(f"wrote {' and '.join(made)}, window {w['window'][0]:.4g},{w['window'][1]:.4g}")
    return 0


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
