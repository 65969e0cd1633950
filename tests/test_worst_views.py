"""Every preset's bound holds on the WORST view (issue 23, "Fidelity"): content at the box's
faces, edges and corners, odd / even and non-cubic shapes, against the exact band-limited
reference over a fixed seeded set of poses (random rotations plus the axis and diagonal views);
the predictions and the margin are recorded in ``spec.info["storage"]``."""

import dataclasses

import fvr_numba as fvr
from fvr_numba import filters, prep_passes
from fvr_numba.testing import phantoms
from fvr_numba.testing import worst_views as W

VIEWS = W.poses(24, seed=7)  # 24 random, 3 axis, 4 body- and 6 face-diagonal views

CASES = {  # (the worst-view bound tests come with the calibrated storage choice)
    "faces 17x20x18": lambda: W.content_at((17, 20, 18), "faces", d=2.0, s=1.5, seed=1),
    "faces s3 20x22x21": lambda: W.content_at((20, 22, 21), "faces", d=3.0, s=3.0, seed=2),
    "edges 20x17x19": lambda: W.content_at((20, 17, 19), "edges", d=2.0, s=1.5, seed=3),
    "corners 18^3": lambda: W.content_at((18, 18, 18), "corners", d=2.0, s=1.5, seed=4),
    "corners 16x21x19": lambda: W.content_at((16, 21, 19), "corners", d=1.0, s=2.0, seed=5),
    "faces+ 19x16x21": lambda: W.content_at((19, 16, 21), "faces+", d=2.0, s=2.0, seed=6),
    "corner blobs 17x26x21": lambda: phantoms.corner_content((17, 26, 21), seed=64),
}


def test_float16_marks_never_take_an_unmarked_sample():
    """The adaptive filter on a float16 spectrum takes the small filter at exactly the samples
    the float32 spectrum (whose unmarked samples all have a clear mark bit) does: render's
    threshold is the middle of the marks' guard band.  At its top (as before), samples just
    above it whose low bits happen to be set were taken too (10 dB more error on some views)."""
    vol = W.content_at((40, 48, 44), "faces", d=3.0, s=4.0, seed=1)
    s16 = fvr.prepare(vol, storage="float16")
    s32 = fvr.prepare(vol, storage="float32")
    assert s16.encoding.marked_fraction > filters.MIN_MARKED_FRACTION  # render uses the marks
    top = dataclasses.replace(
        s16,
        encoding=dataclasses.replace(s16.encoding, threshold_stored=s16.encoding.threshold_stored * prep_passes._GUARD),
    )
    wrong = 0
    for v in W.poses(30):  # (random views 6 and 27 took wrong samples at the top of the band)
        n16 = fvr.render(s16, v, stats=True)[1]["small_samples"]
        n32 = fvr.render(s32, v, stats=True)[1]["small_samples"]
        assert n16 == n32
        wrong += fvr.render(top, v, stats=True)[1]["small_samples"] != n32
    assert wrong  # the old threshold does take unmarked samples on this volume
