"""Peers on the same work: one 256^3 real CT, the same 10 random views, the same 512 x 512 grid.

    python -m bench.peers [--quick] [--out DIR] [--views 10] [--error-views 3]

Per method: ms per view (median), error in dB against the exact reference
(``fvr_numba.testing.reference.reference_projection``, FINUFFT at 1e-10) and the bytes it holds between
views.  All methods are timed in one loop, view by view and method after method (A, B, C, ...
alternated), so every ratio to ``fvr balanced`` sees the same machine load.

Methods:

* fvr-numba ``fast`` / ``balanced`` / ``high`` (float16 storage) and ``balanced`` float32;
* ``fvr.render_spatial``, the ray-marching twin (trilinear, step 0.5 voxel);
* the naive route: ``scipy.ndimage.affine_transform`` (order 1) of the volume onto the view's
  (depth, rows, columns) grid at one-voxel steps, then ``sum(axis=0)``;
* an exact Fourier slice per view with FINUFFT type 2 (a plan made once; per view: the slice's
  points, one type-2 execution of the whole volume at eps 1e-6, the inverse real FFT), and at
  1e-10 (the reference's own accuracy), and in single precision at 1e-5;
* torch-fourier-slice (``pip install torch==2.13.0 torch-fourier-slice torch-ctf``): its own
  pipeline with its default 2x zero padding (the volume is padded to 512^3 here and
  ``pad_factor=1`` passed, so nothing of the 512^2 field is cropped away), the volume's DFT
  computed once and each view a central-slice extraction (trilinear) plus the inverse FFT.  Its
  image centre is voxel index n//2 where ours is (n-1)/2: its error is measured against the
  exact reference on its own pixel grid (same F, a shifted phase); the convention is verified
  on the axis view (``volume.sum(axis=0)``) first.  Skipped with a message if not installed.

The volume is the CThead zero-padded to 256^3 (the paper's version) on the voxel grid.
"""

from __future__ import annotations

import argparse
import gc
import math
import time

import numpy as np
import scipy.fft as sfft

import fvr_numba as fvr
from bench import common
from fvr_numba.testing.reference import _odd_len, db, dtft_finufft, slice_grid

COMMAND = "python -m bench.peers"


# --------------------------------------------------------------------------------------------
# exact reference, for several pixel-grid origins from one evaluation of F


def reference_images(vol, R, size, centers):
    """Exact band-limited projections (like ``reference_projection``) for pixel grids whose
    origin is moved by ``center`` (cu, cv) voxels along U and W: pixel (j, i) lies at
    u = i - (Mx-1)/2 + cu, v = j - (My-1)/2 + cv.  F is evaluated once (FINUFFT, 1e-10)."""
    vol = np.asarray(vol, dtype=np.float64)
    My, Mx = size
    s, fu, fv, (Ly, Lx) = slice_grid(vol.shape, R, size)
    inside = np.all(np.abs(s) < 0.5, axis=1)
    F = np.zeros(len(s), dtype=np.complex128)
    F[inside] = dtft_finufft(vol, s[inside])
    S0 = F.reshape(Ly, Lx)
    out = []
    for cu, cv in centers:
        S = S0 * np.exp(-2j * np.pi * fu[None, :] * ((Mx - 1) / 2.0 - cu))
        S = S * np.exp(-2j * np.pi * fv[:, None] * ((My - 1) / 2.0 - cv))
        out.append(sfft.ifft2(S).real[:My, :Mx].copy())
    return out


# --------------------------------------------------------------------------------------------
# the peers


class FvrMethod:
    def __init__(self, vol, quality, dtype="float16"):
        self.name = f"fvr-numba {quality}" + (" (float32)" if dtype == "float32" else "")
        t = time.perf_counter()
        self.spec = fvr.prepare(vol, quality=quality, storage=dtype)
        self.setup_s = time.perf_counter() - t
        self.held = self.spec.nbytes
        self.held_what = f"spectrum ({dtype}, padded {tuple(self.spec.padded)})"

    def __call__(self, view, size):
        return fvr.render(self.spec, view, size)


class SpatialMethod:
    name = "fvr.render_spatial"

    def __init__(self, vol):
        self.vol = vol
        self.setup_s = 0.0
        self.held = vol.nbytes
        self.held_what = "the float32 volume (a padded copy is made per view)"

    def __call__(self, view, size):
        return fvr.render_spatial(self.vol, view, size)


def affine_project(vol, R, size, step=1.0):
    """The naive route: resample the volume onto the view's grid, then sum along the rays.

    Output index (k, j, i) is the world point (i - (Mx-1)/2) U + (j - (My-1)/2) W
    + (k - (D-1)/2) step V, i.e. input index (z, y, x) = that point reversed + (n-1)/2."""
    import scipy.ndimage as ndi

    My, Mx = size
    D = int(math.ceil(float(np.linalg.norm(vol.shape)) / step)) + 1
    U, W, V = R[:, 0], R[:, 1], R[:, 2]
    M = np.stack([V[::-1] * step, W[::-1], U[::-1]], axis=1)
    c_in = (np.array(vol.shape, dtype=np.float64) - 1) / 2.0
    c_out = np.array([(D - 1) / 2.0, (My - 1) / 2.0, (Mx - 1) / 2.0])
    out = ndi.affine_transform(
        vol, M, offset=c_in - M @ c_out, output_shape=(D, My, Mx), order=1, mode="constant", cval=0.0
    )
    return out.sum(axis=0, dtype=np.float64).astype(np.float32) * step


class ScipyMethod:
    name = "scipy affine_transform (order 1) + sum"

    def __init__(self, vol):
        self.vol = vol
        self.setup_s = 0.0
        self.held = vol.nbytes
        self.held_what = "the float32 volume (plus a (D, My, Mx) float32 resample per view)"

    def __call__(self, view, size):
        return affine_project(self.vol, view.matrix, size)


class FinufftMethod:
    """An exact Fourier slice per view: FINUFFT type 2 of the whole volume at the slice's
    points (the real FFT's half plane, Hermitian symmetry gives the rest; the reference's
    unwrapped grid), then irfft2 and the crop."""

    def __init__(self, vol, eps, single=False):
        import finufft

        self.name = f"FINUFFT type 2 per view, eps {eps:g}" + (" (single)" if single else "")
        dt = np.complex64 if single else np.complex128
        t = time.perf_counter()
        self.c = np.ascontiguousarray(vol, dtype=dt)
        self.plan = finufft.Plan(2, vol.shape, eps=eps, isign=-1, dtype=dt)
        self.setup_s = time.perf_counter() - t
        n = np.array(vol.shape)
        self.delta = np.array([n[2] // 2 - (n[2] - 1) / 2, n[1] // 2 - (n[1] - 1) / 2, n[0] // 2 - (n[0] - 1) / 2])
        self.shape = vol.shape
        self.single = single
        # between views the plan keeps the complex volume; its upsampled fine grid (about 2^3 x
        # the modes, complex) lives only during an execution (see the RSS growth column)
        fine = int(np.prod([sfft.next_fast_len(2 * int(k)) for k in vol.shape]))
        self.held = self.c.nbytes
        self.held_what = (
            f"the {np.dtype(dt).name} volume (the plan's fine grid, ~{fine * np.dtype(dt).itemsize / 1e6:.0f} MB, "
            "only during an execution)"
        )

    def __call__(self, view, size):
        My, Mx = size
        R = view.matrix
        U, W = R[:, 0], R[:, 1]
        diag = float(np.linalg.norm(self.shape))
        # the reference's grid: odd lengths >= 2 max(image, diagonal) + 8, so no tail wraps
        Lx = _odd_len(2 * max(Mx, diag) + 8)
        Ly = _odd_len(2 * max(My, diag) + 8)
        fu = sfft.rfftfreq(Lx)
        fv = sfft.fftfreq(Ly)
        s = (fv[:, None, None] * W + fu[None, :, None] * U).reshape(-1, 3)
        inside = np.all(np.abs(s) < 0.5, axis=1)
        si = s[inside]
        ft = np.float32 if self.single else np.float64
        tp = 2 * np.pi
        self.plan.setpts(*(np.ascontiguousarray(tp * si[:, a], dtype=ft) for a in (2, 1, 0)))
        F = np.zeros(len(s), dtype=np.complex128)
        F[inside] = self.plan.execute(self.c) * np.exp(-2j * np.pi * (si @ self.delta))
        S = F.reshape(Ly, Lx // 2 + 1)
        S = S * np.exp(-2j * np.pi * fu[None, :] * (Mx - 1) / 2.0)
        S = S * np.exp(-2j * np.pi * fv[:, None] * (My - 1) / 2.0)
        return sfft.irfft2(S, s=(Ly, Lx))[:My, :Mx].astype(np.float32)


class TorchMethod:
    """torch-fourier-slice's project_3d_to_2d pipeline, the volume's DFT computed once."""

    def __init__(self, vol, size):
        import torch
        import torch_fourier_slice as tfs
        from torch_fourier_slice.volume_utils import separable_sinc2_correction

        self.torch, self.tfs = torch, tfs
        n = vol.shape[0]
        if len(set(vol.shape)) != 1 or tuple(size) != (2 * n, 2 * n):
            raise ValueError("torch-fourier-slice wants a cube; this peer pads it 2x to the output grid")
        self.name = (
            f"torch-fourier-slice {tfs.__version__} (torch {torch.__version__}, {torch.get_num_threads()} threads)"
        )
        N = 2 * n
        t = time.perf_counter()
        big = torch.zeros((N, N, N), dtype=torch.float32)
        o = n // 2
        big[o : o + n, o : o + n, o : o + n] = torch.from_numpy(np.ascontiguousarray(vol, dtype=np.float32))
        big = big / separable_sinc2_correction(big.shape)
        dft = torch.fft.rfftn(torch.fft.ifftshift(big, dim=(-3, -2, -1)), dim=(-3, -2, -1))
        del big
        self.dft = torch.fft.fftshift(dft, dim=(-3, -2))
        self.setup_s = time.perf_counter() - t
        self.N = N
        self.held = self.dft.numel() * self.dft.element_size()
        self.held_what = f"complex64 rfft of the 2x padded volume ({N}^3)"
        self.vol_padded_for_check = None

    def __call__(self, view, size):
        torch = self.torch
        R = torch.from_numpy(view.matrix).float()
        sl = self.tfs.extract_central_slices_rfft_3d(volume_rfft=self.dft, rotation_matrices=R)
        sl = torch.fft.ifftshift(sl, dim=(-2,))
        img = torch.fft.irfftn(sl, dim=(-2, -1), s=(self.N, self.N))
        return torch.fft.fftshift(img, dim=(-2, -1)).numpy()

    @staticmethod
    def center(view):
        """Our pixel-grid origin shift that puts our pixel (j, i) on torch's: its voxel and pixel
        centre is index n//2, ours (n-1)/2, so x_torch = x_ours - (1/2, 1/2, 1/2)."""
        R = view.matrix
        return (0.5 * (R[:, 0].sum() - 1.0), 0.5 * (R[:, 1].sum() - 1.0))

    def full_call_ms(self, vol_padded, view, repeats=2):
        """ms of one plain project_3d_to_2d call (pads, sinc^2, 3D FFT, slice, irfft every call)."""
        torch = self.torch
        v = torch.from_numpy(vol_padded)
        R = torch.from_numpy(view.matrix).float()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            self.tfs.project_3d_to_2d(v, R, pad_factor=1.0)
            ts.append(time.perf_counter() - t)
        return float(np.median(ts) * 1e3)


def check_torch_convention(quick: bool):
    """On a small asymmetric phantom: the axis view against volume.sum(axis=0) (placed in the 2x
    canvas) and a rotated view against fvr-numba 'high' on torch's pixel grid, for R and for the
    alternatives (R.T, flips).  Returns a dict; 'match' says whether R as given is right."""
    import torch
    import torch_fourier_slice as tfs

    from fvr_numba.testing import phantoms

    n = 32
    vol = phantoms.smooth_blobs((n, n, n), k=8, seed=5).astype(np.float32)
    vol[4:8, 20:26, 3:6] += 1.0  # an asymmetric block: any flip or transpose shows
    N = 2 * n
    big = np.zeros((N, N, N), np.float32)
    big[n // 2 : n // 2 + n, n // 2 : n // 2 + n, n // 2 : n // 2 + n] = vol
    img0 = tfs.project_3d_to_2d(torch.from_numpy(big), torch.eye(3), pad_factor=1.0).numpy()
    canvas = np.zeros((N, N))
    canvas[n // 2 : n // 2 + n, n // 2 : n // 2 + n] = vol.sum(axis=0)
    out = {
        "axis_view_vs_sum_db": db(img0, canvas),
        "axis_view_flipped_rows_db": db(img0[::-1], canvas),
        "axis_view_flipped_cols_db": db(img0[:, ::-1], canvas),
        "axis_view_transposed_db": db(img0.T, canvas),
    }
    spec = fvr.prepare(vol, quality="high")
    view = fvr.View(30, 20, 10)
    ours = fvr.render(spec, view, (N, N), center=TorchMethod.center(view))
    for nm, RR in (("R", view.matrix), ("R.T", view.matrix.T)):
        im = tfs.project_3d_to_2d(torch.from_numpy(big), torch.from_numpy(RR).float(), pad_factor=1.0).numpy()
        out[f"rotated_{nm}_vs_fvr_high_db"] = db(im, ours)
    out["match"] = bool(
        out["axis_view_vs_sum_db"]
        < min(out["axis_view_flipped_rows_db"], out["axis_view_flipped_cols_db"], out["axis_view_transposed_db"]) - 6
        and out["rotated_R_vs_fvr_high_db"] < out["rotated_R.T_vs_fvr_high_db"] - 6
        and out["rotated_R_vs_fvr_high_db"] < -20
    )
    return out


# --------------------------------------------------------------------------------------------


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--error-views", type=int, default=3)
    ap.add_argument("--no-torch", action="store_true", help="leave torch-fourier-slice out")
    return ap.parse_args(argv)


def make_methods(vol, size, view, res: dict, torch: bool, quick: bool):
    """Every peer that can be made, each set up and run once on ``view``, with the RSS growth
    that took: (methods, the torch method or None).  The torch convention check and the notes
    on what was skipped go into ``res``."""
    makers = [
        ("fvr fast", lambda: FvrMethod(vol, "fast")),
        ("fvr balanced", lambda: FvrMethod(vol, "balanced")),
        ("fvr high", lambda: FvrMethod(vol, "high")),
        ("fvr f32", lambda: FvrMethod(vol, "balanced", "float32")),
        ("spatial", lambda: SpatialMethod(vol)),
        ("scipy", lambda: ScipyMethod(vol)),
        ("finufft 1e-6", lambda: FinufftMethod(vol, 1e-6)),
        ("finufft 1e-10", lambda: FinufftMethod(vol, 1e-10)),
        ("finufft single 1e-5", lambda: FinufftMethod(vol, 1e-5, single=True)),
    ]
    torch_m = None
    if torch:
        try:
            res["torch_convention"] = check_torch_convention(quick)
            makers.append(("torch", lambda: TorchMethod(vol, size)))
        except ImportError as e:
            msg = (
                f"torch-fourier-slice skipped: cannot import it ({e}); install: "
                "pip install torch==2.13.0 torch-fourier-slice torch-ctf"
            )
            res["notes"].append(msg)
            print(msg, flush=True)
    methods = []
    for label, make in makers:
        # the bytes a method keeps between views, measured too: RSS growth over its setup and a
        # first (warm-up) view, after the previous method's temporaries are collected
        gc.collect()
        r0 = common.rss_bytes()
        try:
            m = make()
        except ImportError as e:
            res["notes"].append(f"{label} skipped: {e}")
            print(res["notes"][-1], flush=True)
            continue
        m(view, size)
        gc.collect()
        m.rss_growth = common.rss_bytes() - r0
        methods.append(m)
        if isinstance(m, TorchMethod):
            torch_m = m
        print(f"  {m.name}: setup {m.setup_s:.2f} s, RSS growth {m.rss_growth / 1e6:.0f} MB", flush=True)
    return methods, torch_m


def measure_errors(vol, methods, torch_m, views, size) -> dict:
    """Each method's error in dB against the exact reference (torch's on its own pixel grid),
    view by view, by method name."""
    print(f"references ({len(views)} views) ...", flush=True)
    errs = {m.name: [] for m in methods}
    for v in views:
        t = time.perf_counter()
        ref, ref_t = reference_images(vol, v.matrix, size, [(0.0, 0.0), TorchMethod.center(v)])
        print(f"  reference {time.perf_counter() - t:.0f} s", flush=True)
        for m in methods:
            errs[m.name].append(db(m(v, size), ref_t if m is torch_m else ref))
    return errs


def time_methods(methods, torch_m, views, size, quick: bool, noise: dict) -> dict:
    """Seconds per view by method name: all methods alternated, view by view."""
    print(f"timing ({len(views)} views, methods alternated) ...", flush=True)
    times = {m.name: [] for m in methods}

    def block(m, v, reps):
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            m(v, size)
            ts.append(time.perf_counter() - t)
        return ts

    for k, v in enumerate(views):
        if not quick:
            common.wait_for_quiet(max_wait=60)
        for m in methods:
            reps = 3 if m.name.startswith("fvr-numba") or m is torch_m else 1
            times[m.name] += common.clean(lambda: block(m, v, reps), tries=1 if quick else 3, stats=noise)
        gc.collect()
        print(f"  view {k + 1}/{len(views)}", flush=True)
    return times


def _torch_full_call_ms(torch_m, vol, view, quick: bool) -> float:
    """ms of one plain ``project_3d_to_2d`` call on the 2x padded volume."""
    big = np.zeros((torch_m.N,) * 3, np.float32)
    o = vol.shape[0] // 2
    n = vol.shape[0]
    big[o : o + n, o : o + n, o : o + n] = vol
    return torch_m.full_call_ms(big, view, repeats=1 if quick else 2)


def _rows(methods, times: dict, errs: dict, base_ms: float) -> list[dict]:
    rows = []
    for m in methods:
        ms = common.med_ms(times[m.name])
        rows.append(
            dict(
                method=m.name,
                ms=ms,
                ms_min=float(np.min(times[m.name]) * 1e3),
                times_vs_balanced=ms / base_ms,
                err_db=float(np.max(errs[m.name])) if errs[m.name] else None,
                err_all=errs[m.name],
                held_MB=m.held / 1e6,
                rss_growth_MB=m.rss_growth / 1e6,
                held_what=m.held_what,
                setup_s=m.setup_s,
            )
        )
    return rows


def targets(res: dict, base_name: str, torch_name: str | None) -> list[dict]:
    """The verdicts against the issue's targets (marks torch's error n/a in ``res`` when the
    conventions did not match)."""
    by = {r["method"]: r for r in res["rows"]}
    base_ms = by[base_name]["ms"]
    out = []

    def target(label, other, factor):
        if other not in by:
            out.append(dict(target=label, measured="n/a (not run)", verdict="n/a"))
            return
        f = by[other]["ms"] / base_ms
        out.append(dict(target=label, measured=f"{f:.0f}x", verdict="met" if f >= factor else "MISSED"))

    target("balanced >= 100x faster than render_spatial", SpatialMethod.name, 100)
    target("balanced >= 100x faster than the scipy route", ScipyMethod.name, 100)
    target("balanced >= 50x faster than per-view FINUFFT (eps 1e-6)", "FINUFFT type 2 per view, eps 1e-06", 50)
    label = "balanced faster than torch-fourier-slice at equal or better error"
    if torch_name is None:
        out.append(dict(target=label, measured="n/a (not installed)", verdict="n/a"))
        return out
    tr, br = by[torch_name], by[base_name]
    conv_ok = res["torch_convention"]["match"]
    faster = br["ms"] < tr["ms"]
    eq_err = br["err_db"] <= tr["err_db"] if conv_ok else None
    out.append(
        dict(
            target=label,
            measured=f"{tr['ms'] / br['ms']:.1f}x faster; error {br['err_db']:.1f} dB vs "
            + (f"{tr['err_db']:.1f} dB" if conv_ok else "n/a (conventions)"),
            verdict=("met" if faster and eq_err else "MISSED")
            if conv_ok
            else ("met (time only)" if faster else "MISSED"),
        )
    )
    if not conv_ok:
        tr["err_db"] = None
        res["notes"].append("torch-fourier-slice: conventions not matched; error reported as n/a")
    return out


def report(res: dict) -> str:
    """The Markdown of ``peers.md``."""
    size, noise = res["size"], res["noise"]
    md = common.header_md("Peers on the same work (bench.peers)", res["command"], res["machine"])
    md += (
        f"Volume: {res['volume']}; output {size[0]}x{size[1]} (pixel = 1 voxel); {res['views']} random views (seed 3), all "
        f"methods alternated per view (a method's block repeated, up to 3 times, while other processes used > 20 % of "
        f"the cores: {noise.get('retries', 0)} retries in {noise.get('blocks', 0)} blocks, {noise.get('still_disturbed', 0)} "
        f"still disturbed); error = worst of {res['error_views']} views against the exact reference.\n\n"
    )
    md += common.md_table(
        res["rows"],
        ["method", "ms", "times_vs_balanced", "err_db", "held_MB", "rss_growth_MB", "held_what"],
        ["method", "ms / view (median)", "x balanced", "error dB", "held MB", "RSS growth MB", "what is held"],
    )
    md += "\n" + common.md_table(res["targets"], ["target", "measured", "verdict"])
    if "torch_convention" in res:
        tc = res["torch_convention"]
        md += (
            f"\ntorch-fourier-slice convention check (32^3 asymmetric phantom): axis view vs `volume.sum(axis=0)` "
            f"{tc['axis_view_vs_sum_db']:.1f} dB (flipped rows {tc['axis_view_flipped_rows_db']:.1f}, flipped columns "
            f"{tc['axis_view_flipped_cols_db']:.1f}, transposed {tc['axis_view_transposed_db']:.1f}); rotated view vs "
            f"fvr `high` on its grid: R {tc['rotated_R_vs_fvr_high_db']:.1f} dB, R.T {tc['rotated_R.T_vs_fvr_high_db']:.1f} dB "
            f"-> {'matched' if tc['match'] else 'NOT matched'}.  "
        )
        if "torch_project_3d_to_2d_full_call_ms" in res:
            md += (
                f"One plain `project_3d_to_2d` call (3D FFT every call) takes "
                f"{res['torch_project_3d_to_2d_full_call_ms']:.0f} ms.\n"
            )
    g = res["scipy_axis_view_vs_sum_db"]
    md += (
        "\nscipy route geometry check: axis view vs `volume.sum(axis=0)` "
        + ("identical" if not np.isfinite(g) else f"{g:.1f} dB")
        + ".\n"
    )
    for n_ in res["notes"]:
        md += f"\nNote: {n_}\n"
    return md


def main(argv=None):
    with common.frozen_heap():  # its collections between methods scan only what it makes
        return _main(_parse(argv))


def _main(args):
    quick = args.quick
    mach = common.start(args.quick)
    vol, name = common.paper_volume(quick)
    size, nviews, nerr = ((48, 48), 2, 1) if quick else ((512, 512), args.views, args.error_views)
    views = common.random_views(nviews, seed=3)
    res = {
        "machine": mach,
        "command": COMMAND + (" --quick" if quick else ""),
        "volume": name,
        "shape": list(vol.shape),
        "size": list(size),
        "views": nviews,
        "error_views": nerr,
        "notes": [],
    }
    methods, torch_m = make_methods(vol, size, views[0], res, torch=not args.no_torch, quick=quick)
    base = methods[1]
    assert base.name == "fvr-numba balanced"
    errs = measure_errors(vol, methods, torch_m, views[:nerr], size)
    # the naive route agrees with the geometry: on the axis view it is volume.sum(axis=0)
    ax = affine_project(vol, np.eye(3), vol.shape[1:])
    res["scipy_axis_view_vs_sum_db"] = db(ax, vol.sum(axis=0))
    noise = {}
    times = time_methods(methods, torch_m, views, size, quick, noise)
    res["noise"] = noise
    if torch_m is not None:
        res["torch_project_3d_to_2d_full_call_ms"] = _torch_full_call_ms(torch_m, vol, views[0], quick)
    res["rows"] = _rows(methods, times, errs, common.med_ms(times[base.name]))
    res["targets"] = targets(res, base.name, None if torch_m is None else torch_m.name)
    common.finish(mach)
    md = report(res)
    common.save_to(args.out, "peers" + ("-quick" if quick else ""), res, md)
    print(md)
    return res


if __name__ == "__main__":
    main()
