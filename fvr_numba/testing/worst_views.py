"""Worst-view accuracy: fixed, seeded sets of poses and content at the box's faces, edges and
corners (issue 23, "Fidelity").  Used by ``python -m bench.worst_views`` (the calibration of
``prepare``'s predictions) and by the tests that hold every preset's bound on the worst view.
"""

from __future__ import annotations

import numpy as np

from ..poses import from_directions, random_rotations
from ..view import View
from .reference import _odd_len, db, reference_projection


def poses(n_random: int = 60, seed: int = 2023) -> list:
    """``n_random`` Haar-random rotations (seeded), then the three axis views, the four body
    diagonals and the six face diagonals (rolled by 17 degrees), and the three axis views at
    roll 0 (the box's edges along the image's axes, where its band-limited tails ring most):
    (n_random + 16) views."""
    axes = [(1, 0, 0), (0, 1, 0), (0, 0, 1)]
    dirs = axes + [(1, sy, sz) for sy in (1, -1) for sz in (1, -1)]
    dirs += [(1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1)]
    R = list(random_rotations(n_random, seed)) if n_random else []
    R += list(from_directions(np.array(dirs, np.float64), roll=17.0))
    R += list(from_directions(np.array(axes, np.float64), roll=0.0))
    return [View.from_matrix(r) for r in R]


def _blob(shape, centre, s):
    z, y, x = [np.arange(n, dtype=np.float64) for n in shape]
    return np.exp(
        -(
            (z[:, None, None] - centre[0]) ** 2
            + (y[None, :, None] - centre[1]) ** 2
            + (x[None, None, :] - centre[2]) ** 2
        )
        / (2 * s * s)
    )


def content_at(shape, where: str = "faces", d: float = 3.0, s: float = 1.5, seed: int = 0) -> np.ndarray:
    """Smooth Gaussian blobs (sigma ``s`` voxels) centred ``d`` voxels inside the box, at
    ``where``: "faces" (one at the centre of each of the six faces), "edges" (the twelve edge
    midpoints), "corners" (the eight corners), or "faces+" (the faces' blobs plus a random
    smooth interior).  Amplitudes in [0.5, 1.5) from ``seed``."""
    rng = np.random.default_rng(seed)
    n = np.array(shape, np.float64)
    lo, mid, hi = np.full(3, d), (n - 1) / 2.0, n - 1 - d
    centres = []
    if where in ("faces", "faces+"):
        for a in range(3):
            for side in (lo, hi):
                c = mid.copy()
                c[a] = side[a]
                centres.append(c)
    elif where == "edges":
        for a in range(3):  # the edges along axis a
            for u in (lo, hi):
                for w in (lo, hi):
                    c = u.copy()
                    b, e = [k for k in range(3) if k != a]
                    c[a], c[b], c[e] = mid[a], u[b], w[e]
                    centres.append(c)
    elif where == "corners":
        for cz in (lo[0], hi[0]):
            for cy in (lo[1], hi[1]):
                for cx in (lo[2], hi[2]):
                    centres.append(np.array([cz, cy, cx]))
    else:
        raise ValueError(f"where must be 'faces', 'faces+', 'edges' or 'corners', got {where!r}")
    v = np.zeros(tuple(int(k) for k in shape))
    for c in centres:
        v += rng.uniform(0.5, 1.5) * _blob(v.shape, c, s)
    if where == "faces+":
        from .phantoms import smooth_blobs

        v += smooth_blobs(v.shape, seed=seed)
    return v


def view_errors(vol, spec, views, refs=None, **render_kw) -> np.ndarray:
    """dB error of ``fvr.render(spec, view)`` against the exact reference of ``vol - background``
    for each view (``refs``: the references, when computed already)."""
    from ..rendering import render

    out = []
    for k, v in enumerate(views):
        img = render(spec, v, **render_kw)
        ref = (
            refs[k] if refs is not None else reference(vol, spec, v, img.shape, pixel_size=render_kw.get("pixel_size"))
        )
        out.append(db(img, ref))
    return np.array(out)


#: The reference's grid, in multiples of the image (and of the volume's diagonal): the exact
#: band-limited projection of content cut by the faces rings without end, and a reference on
#: the default grid (twice the image) wraps its own tails: at -52 dB on real volumes, above the
#: error of the spectra it checks at ``high`` (bench.worst_views --tails).
REFERENCE_GRID = 6
#: The reference's grid for views zoomed below the voxel: there the reference's own wrapped
#: tails ring on every pixel too, and a 6x grid is not converged (its roll-0 axis views of the
#: block-averaged MRI: 6x against 12x -64 dB, 2x against 12x -54 dB; the error of the grid falls
#: ~6 dB per doubling).  16x: 12x against 24x measured -75 dB or below on content at the faces
#: (tests/test_zoom_tails.py).
ZOOM_REFERENCE_GRID = 16
#: The reference's grid for the worst views of a preset whose bound lies near the 6x grid's own
#: error (``high``'s -60 dB; the 6x reference's wrapped tails measured -67 to -75 dB from a 40x
#: one on content cut by the faces, enough to move a -60 dB error by 2-3 dB either way).
LONG_REFERENCE_GRID = 24
#: :func:`long_worst` measures again the views within this of the worst against the 6x reference
#: (an error of the 6x reference 7 dB below the view's own moves it by at most ~4 dB) ...
LONG_WITHIN_DB = 6.0
#: ... at most this many, worst first.
LONG_VIEWS = 16


def reference(vol, spec, view, size, grid: int | None = None, pixel_size: float | None = None):
    """The exact band-limited projection of ``vol - spec.background`` for ``view``, on a grid of
    ``grid`` times the image (and the volume's diagonal) per axis (default
    :data:`REFERENCE_GRID`, or :data:`ZOOM_REFERENCE_GRID` for a ``pixel_size`` below the
    smallest spacing; ``pixel_size`` default: the smallest spacing, render's)."""
    p = min(spec.spacing) if pixel_size is None else float(pixel_size)
    if grid is None:
        grid = ZOOM_REFERENCE_GRID if p < min(spec.spacing) else REFERENCE_GRID
    diag = float(np.sqrt(sum((n * d) ** 2 for n, d in zip(np.shape(vol), spec.spacing)))) / p
    L = tuple(_odd_len(grid * max(m, diag) + 8) for m in size)
    return reference_projection(
        np.asarray(vol, np.float64) - spec.background,
        view.matrix,
        size,
        pixel_size=p,
        spacing=spec.spacing,
        L=L,
    )


def one_tail(spec, tail: float | None = None):
    """``spec`` rendering every view with one FFT tail, ``tail`` (default its own): without the
    zoomed views' table and the channel views' own tails (as files from before them)."""
    import dataclasses

    enc = dataclasses.replace(spec.encoding, tail=spec.encoding.tail if tail is None else float(tail), zoom_tails=())
    meta = spec.channel_meta and {k: v for k, v in spec.channel_meta.items() if k != "tails"}
    return dataclasses.replace(spec, encoding=enc, channel_meta=meta)


def long_worst(vol, spec, views, imgs, errors, grid: int = LONG_REFERENCE_GRID, gap: bool = False) -> dict:
    """The worst view's error against the reference on ``grid`` (default
    :data:`LONG_REFERENCE_GRID`), measured again on the views within :data:`LONG_WITHIN_DB` of
    the worst of ``errors`` (their errors against the 6x reference; at most :data:`LONG_VIEWS`,
    worst first) from their rendered ``imgs`` (None: rendered here, the default view of each):
    ``worst`` (dB), ``view`` (its index), ``views`` (how many were measured) and with ``gap``,
    ``ref_gap``: on that view, the reference on half the grid against it (dB; the longer one's
    own error is smaller still)."""
    from ..rendering import render

    e = np.asarray(errors, np.float64)
    order = [int(k) for k in np.argsort(e)[::-1][:LONG_VIEWS] if e[k] >= e.max() - LONG_WITHIN_DB]
    imgs = {k: render(spec, views[k]) for k in order} if imgs is None else imgs
    errs, refs = [], {}
    for k in order:
        refs[k] = reference(vol, spec, views[k], imgs[k].shape, grid=grid)
        errs.append(db(imgs[k], refs[k]))
    w = order[int(np.argmax(errs))]
    out = {"worst": float(max(errs)), "view": w, "views": len(order)}
    if gap:
        half = reference(vol, spec, views[w], imgs[w].shape, grid=grid // 2)
        out["ref_gap"] = round(db(half, refs[w]), 2)
    return out
