"""Agreement with plastimatch's exact DRR (issue 22), for each voxel model, and what each costs.

The volume: the CThead (Stanford, CT numbers; voxels 1 x 1 x 2 mm) calibrated to HU
(:func:`fvr_numba.drr.calibrate_hu`), stored as h = max(HU + 1000, 0) (``drr.hu_to_h``) in a
MetaImage file for plastimatch (``-P none``: it integrates the values as given), prepared once
with ``units="hu"`` for us.  Parallel beams: plastimatch ``drr -i exact`` (Siddon's ray sum
through box voxels) with a source at 5e5 mm (plastimatch 1.9.4 returns an all-zero image at
1e6 mm) and the detector at twice that (magnification 2: the detector's pixels are twice ours).
The geometry is checked first on the AP view (the detector's normal is our V, its up vector our
W, its rows run against W, its unit is 1/10 of ours: the fitted gain is printed).

Views: AP, lateral and two obliques (45 degrees about the body axis; 30 degrees and tilted 20
degrees out of the axial plane, whose rays cross the scan's cut faces) at 256^2 (1.25 mm pixels,
a 320 mm field) and 512^2 (0.625 mm).  For each model: 20 log10(|ours - plastimatch| /
|plastimatch|) of the line integrals P and of the DRR I/I0 = exp(-mu P / 1000) (60 keV water),
Pearson's r of the DRRs, the same after a Gaussian blur of sigma 2.5 pixels, and the DRR's error
in the rows within 4 pixels of the projected cut faces (AP and lateral) against the rest.  The
cost: ms per view of each model (after a warm-up, 3 rounds with the models alternated, the
median; one run, after waiting for a quiet machine), its ratio to bandlimited and
``Renderer.cost(view).seconds``, the prediction the service admits it by.

Run: ``python -m bench.plastimatch`` (``--quick``: 256^2 only, two views).  Skips cleanly (exit
0, a message) when plastimatch is not installed.  Writes plastimatch.json / plastimatch.md.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import add_common_args, alternate, finish, header_md, load_cthead, med_ms, save_to, start, table

SAD = 5e5  # mm; 1e6 gives an all-zero image with plastimatch 1.9.4
MU = 0.02059  # water at 60 keV, per mm
MODELS = ("bandlimited", "trilinear", "voxel")


def _rot(U, W) -> np.ndarray:
    U, W = np.asarray(U, float), np.asarray(W, float)
    U, W = U / np.linalg.norm(U), W / np.linalg.norm(W)
    return np.stack([U, W, np.cross(U, W)], axis=1)


def views() -> dict:
    """name -> R (columns U, W, V in world x, y, z); z is the body axis (slice 1 at the top)."""
    c, s = np.cos(np.radians(45)), np.sin(np.radians(45))
    c3, s3 = np.cos(np.radians(30)), np.sin(np.radians(30))
    t = np.radians(20)
    U3 = np.array([c3, s3, 0.0])
    V3 = np.cross(U3, [0, 0, 1.0])
    return {
        "AP": _rot([1, 0, 0], [0, 0, 1]),
        "lateral": _rot([0, 1, 0], [0, 0, 1]),
        "oblique 45": _rot([c, s, 0], [0, 0, 1]),
        "oblique 30, tilt 20": _rot(U3, np.cos(t) * np.array([0, 0, 1.0]) + np.sin(t) * V3),
    }


def write_mha(path: Path, vol: np.ndarray, spacing) -> None:
    """A MetaImage of ``vol`` (z, y, x) float32, centred on the origin (our world frame)."""
    nz, ny, nx = vol.shape
    sp = np.array([spacing[2], spacing[1], spacing[0]], float)
    origin = -(np.array([nx, ny, nz]) - 1) / 2.0 * sp
    hdr = (
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
        f"DimSize = {nx} {ny} {nz}\nElementSpacing = {sp[0]} {sp[1]} {sp[2]}\n"
        f"Offset = {origin[0]} {origin[1]} {origin[2]}\nTransformMatrix = 1 0 0 0 1 0 0 0 1\n"
        "ElementType = MET_FLOAT\nElementDataFile = LOCAL\n"
    )
    with open(path, "wb") as f:
        f.write(hdr.encode())
        f.write(np.ascontiguousarray(vol, "<f4").tobytes())


def read_pfm(path: Path) -> np.ndarray:
    b = path.read_bytes()
    magic, dims, scale, data = b.split(b"\n", 3)
    w, h = map(int, dims.split())
    a = np.frombuffer(data[: 4 * w * h], "<f4" if float(scale) < 0 else ">f4").reshape(h, w)
    return a.astype(np.float64)


def plastimatch_drr(mha: Path, R, M: int, p: float, work: Path, tag: str) -> tuple[np.ndarray, float]:
    """plastimatch's exact parallel-beam line integrals (M, M) in our image layout, and the seconds."""
    W, V = R[:, 1], R[:, 2]  # the detector's columns run along vup x n = W x V = U
    c = (M - 1) / 2.0
    cmd = ["plastimatch", "drr", "-i", "exact", "-P", "none", "--sad", f"{SAD:g}", "--sid", f"{2 * SAD:g}"]
    cmd += ["-r", f"{M} {M}", "-z", f"{2 * M * p:.9g} {2 * M * p:.9g}", "-c", f"{c:g} {c:g}"]
    cmd += ["-n", " ".join(f"{v:.12g}" for v in V), "--vup", " ".join(f"{v:.12g}" for v in W)]
    cmd += ["-o", "0 0 0", "-t", "pfm", "-O", str(work / tag), str(mha)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    sec = time.perf_counter() - t0
    a = read_pfm(work / f"{tag}0000.pfm")
    return a[::-1] * 10.0, sec


def db(a, b) -> float:
    return float(20 * np.log10(np.linalg.norm(a - b) / np.linalg.norm(b)))


def corr(a, b) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def face_rows(R, shape, spacing, M, p) -> np.ndarray | None:
    """AP and lateral: a mask of the rows within 4 pixels of the projected cut faces (z = 0, nz - 1)."""
    if abs(R[2, 1]) < 0.999:
        return None
    half = shape[0] * spacing[0] / 2.0
    rows = np.arange(M)
    w = (rows - (M - 1) / 2.0) * p * np.sign(R[2, 1])
    near = (np.abs(np.abs(w) - half) <= 4 * p)[:, None]
    return np.broadcast_to(near, (M, M))


def run(quick: bool, out) -> dict:
    import fvr_numba as fvr
    from fvr_numba import drr

    if shutil.which("plastimatch") is None:
        print("bench.plastimatch: plastimatch is not installed (apt-get install plastimatch): skipped")
        return {"skipped": "plastimatch not installed"}
    from scipy.ndimage import gaussian_filter

    raw = load_cthead()
    if raw is None:
        raise SystemExit("CThead not found in ../shared/data")
    hu, cal = drr.calibrate_hu(raw)
    spacing = (2.0, 1.0, 1.0)
    h = drr.hu_to_h(hu)
    spec = fvr.prepare(hu, units="hu", spacing=spacing)
    mach = start(quick)
    vs = views()
    if quick:
        vs = {k: vs[k] for k in ("AP", "oblique 30, tilt 20")}
    sizes = [(256, 1.25)] if quick else [(256, 1.25), (512, 0.625)]
    rows, cost_rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        mha = work / "ct.mha"
        write_mha(mha, h, spacing)
        for M, p in sizes:
            for name, R in vs.items():
                ref, pm_sec = plastimatch_drr(mha, R, M, p, work, f"v{M}")
                Iref = np.exp(-MU * np.maximum(ref, 0) / 1000)
                face = face_rows(R, h.shape, spacing, M, p)
                rs = {m: fvr.Renderer(spec, M, pixel_size=p, model=m) for m in MODELS}
                imgs = {m: rs[m](R).astype(np.float64) for m in MODELS}  # also the warm-up
                ts = alternate({m: (lambda m=m: rs[m](R)) for m in MODELS}, 3)
                for model in MODELS:
                    P = imgs[model]
                    I = np.exp(-MU * np.maximum(P, 0) / 1000)
                    row = {
                        "size": M,
                        "view": name,
                        "model": model,
                        "P dB": db(P, ref),
                        "DRR dB": db(I, Iref),
                        "DRR r": corr(I, Iref),
                        "blur DRR dB": db(gaussian_filter(I, 2.5), gaussian_filter(Iref, 2.5)),
                        "gain": float((P * ref).sum() / (ref * ref).sum()),
                        "ms": med_ms(ts[model]),
                        "ratio": med_ms(ts[model]) / med_ms(ts["bandlimited"]),
                        "predicted ms": rs[model].cost(R).seconds * 1e3,
                        "blocks": len(rs[model].plan(R).blocks),
                        "plastimatch s": pm_sec,
                    }
                    if face is not None:
                        d = (I - Iref) ** 2
                        row["face rows dB"] = float(10 * np.log10(d[face].sum() / (Iref[face] ** 2).sum()))
                        row["other rows dB"] = float(10 * np.log10(d[~face].sum() / (Iref[~face] ** 2).sum()))
                    rows.append(row)
                    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
        for M, _ in sizes:
            for model in MODELS:
                sel = [x for x in rows if x["size"] == M and x["model"] == model]
                cost_rows.append(
                    {
                        "size": M,
                        "model": model,
                        "ms (median over views)": float(np.median([x["ms"] for x in sel])),
                        "ratio (median)": float(np.median([x["ratio"] for x in sel])),
                        "ratio (max)": max(x["ratio"] for x in sel),
                        "DRR dB (worst view)": max(x["DRR dB"] for x in sel),
                    }
                )
    finish(mach)
    cols = ["size", "view", "model", "P dB", "DRR dB", "DRR r", "blur DRR dB", "face rows dB", "other rows dB"]
    cols += ["gain", "blocks", "ms", "ratio", "predicted ms"]
    cmd = "python -m bench.plastimatch" + (" --quick" if quick else "")
    md = header_md("bench.plastimatch: agreement with plastimatch's exact DRR (issue 22)", cmd, mach)
    md += table(rows, cols) + "\n" + table(cost_rows, list(cost_rows[0]))
    payload = {"machine": mach, "calibration": cal, "sad_mm": SAD, "rows": rows, "summary": cost_rows}
    save_to(out, "plastimatch", payload, md)
    print(md)
    return payload


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_args(ap)
    args = ap.parse_args(argv)
    run(args.quick, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
