"""Make the README's figures from the real data in ../shared/data:

* docs/fig6_cthead.png — the paper's figure 6 on the CThead (the paper's own head, CT of a
  cadaver, voxels 1 x 1 x 2 mm): (a) projection, (b) linear depth cue, (c) directional
  shading, (d) shading with depth cue; top row frequency domain (fvr.render), bottom row the
  spatial-domain ray marcher (fvr.render_spatial) of the same view.
* docs/fig8_teapot.png — the paper's figure 8: the CT teapot lit by a red (right), a green
  (upper left) and a blue (lower left) light, perpendicular to the viewer and 120 degrees apart;
  frequency domain left, spatial domain right.

    python docs/make_figures.py
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import fvr_numba as fvr  # noqa: E402
from bench import common  # noqa: E402
from fvr_numba.imaging import to_uint8  # noqa: E402


def rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def label(img: np.ndarray, text: str) -> np.ndarray:
    im = Image.fromarray(img if img.ndim == 3 else np.stack([img] * 3, -1))
    d = ImageDraw.Draw(im)
    d.rectangle([0, 0, 8 + 7 * len(text), 18], fill=(0, 0, 0))
    d.text((4, 3), text, fill=(255, 255, 255))
    return np.asarray(im)


def shared_window(a, b):
    """One window for a pair of images, so frequency and spatial panels compare by eye."""
    lo = min(np.percentile(a, 0.5), np.percentile(b, 0.5))
    hi = max(np.percentile(a, 99.8), np.percentile(b, 99.8))
    return (float(lo), float(hi))


def fig6():
    vol = common.load_cthead()
    if vol is None:
        print("CThead not found in ../shared/data; skipping figure 6")
        return
    spacing = (2.0, 1.0, 1.0)
    spec = fvr.prepare(vol, quality="balanced", shading=True, spacing=spacing)
    view = fvr.View.from_matrix(rz(-25) @ fvr.View(0, 90, 0).matrix)  # frontal, turned 25 degrees
    size = (300, 300)
    light = [fvr.Light(direction=(1, 0, 0.3), color=(1, 1, 1))]
    panels = [
        ("(a) projection", dict()),
        ("(b) linear depth cue", dict(depth_cue=0.8)),
        ("(c) shading", dict(ambient=0.15, lights=light)),
        ("(d) shading + depth cue", dict(ambient=0.15, lights=light, depth_cue=0.8)),
    ]
    top, bottom = [], []
    for name, kw in panels:
        t = time.perf_counter()
        a = fvr.render(spec, view, size, **kw)
        ta = time.perf_counter() - t
        t = time.perf_counter()
        b = fvr.render_spatial(vol, view, size, spacing=spacing, **kw)
        tb = time.perf_counter() - t
        win = shared_window(a, b)
        top.append(label(to_uint8(a, window=win)[0], f"{name}  freq {ta * 1e3:.0f} ms"))
        bottom.append(label(to_uint8(b, window=win)[0], f"spatial {tb * 1e3:.0f} ms"))
    Image.fromarray(np.vstack([np.hstack(top), np.hstack(bottom)])).save(ROOT / "docs" / "fig6_cthead.png")
    print("wrote docs/fig6_cthead.png")


def fig8():
    vol = common.load_teapot()
    if vol is None:
        print("teapot not found in ../shared/data; skipping figure 8")
        return
    spec = fvr.prepare(vol, quality="balanced", shading=True)
    lights = [
        fvr.Light(direction=(1, 0, 0), color=(1.0, 0.15, 0.15)),
        fvr.Light(direction=(-0.5, 0.866, 0), color=(0.15, 1.0, 0.15)),
        fvr.Light(direction=(-0.5, -0.866, 0), color=(0.15, 0.15, 1.0)),
    ]
    view = fvr.View(30, 20, 0)
    size = (360, 360)
    t = time.perf_counter()
    a = fvr.render(spec, view, size, lights=lights, ambient=0.05, depth_cue=0.5)
    ta = time.perf_counter() - t
    t = time.perf_counter()
    b = fvr.render_spatial(vol, view, size, lights=lights, ambient=0.05, depth_cue=0.5)
    tb = time.perf_counter() - t
    win = shared_window(a, b)
    row = [
        label(to_uint8(a, window=win)[0], f"frequency domain {ta * 1e3:.0f} ms"),
        label(to_uint8(b, window=win)[0], f"spatial domain {tb * 1e3:.0f} ms"),
    ]
    Image.fromarray(np.hstack(row)).save(ROOT / "docs" / "fig8_teapot.png")
    print("wrote docs/fig8_teapot.png")


if __name__ == "__main__":
    fig6()
    fig8()
