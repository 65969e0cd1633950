"""Turntables (fvr_numba.turntable): the one implementation behind ``fvr turntable`` and the
service's ``turntable.gif``/``.webp`` -- the views, the frames (render_many), one window for the
film, animated GIF and WebP, bounds and the time limit; and the command line's
``render --json`` orientation."""

import io
import json
import math
import time

import numpy as np
import pytest
from PIL import Image

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba import turntable as tt

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def spec():
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (18, 20, 22)], indexing="ij")
    v = ((x / 0.8) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1) * 100.0
    v += ((np.abs(x - 0.4) < 0.15) & (np.abs(y) < 0.2)) * 80.0  # off-centre: the film changes
    return fvr.prepare(v.astype(np.float32), quality="fast")


def _frames(data):
    im = Image.open(io.BytesIO(data))
    out = []
    for i in range(getattr(im, "n_frames", 1)):
        im.seek(i)
        out.append(np.asarray(im.convert("L"), dtype=int))
    return im, out


def test_views_turn_about_the_screens_vertical_axis():
    v0 = fvr.View(30, 15, 10)
    views = tt.turntable_views(v0, 8)
    assert len(views) == 8 and np.allclose(views[0].matrix, v0.matrix)
    for i, v in enumerate(views):
        assert np.allclose(v.W, v0.W)  # the screen's vertical stays put
        assert math.degrees(math.acos(np.clip(np.dot(v.V, v0.V), -1, 1))) == pytest.approx(
            min(45 * i, 360 - 45 * i), abs=1e-6
        )
    # a quarter turn brings the view direction to where the image's right was
    assert np.allclose(tt.turntable_views(v0, 4)[1].V, v0.U)


def test_frames_are_render_many_and_gif_webp(spec):
    views = tt.turntable_views(fvr.View(20, 10, 0), 5)
    frames = tt.render_turntable(spec, fvr.View(20, 10, 0), 5, (32, 30))
    assert frames.shape == (5, 32, 30)  # (rows, columns), as everywhere
    assert np.array_equal(frames, fvr.render_many(spec, views, (32, 30)))
    frames = tt.render_turntable(spec, fvr.View(20, 10, 0), 5, (32, 32))
    assert np.array_equal(frames, fvr.render_many(spec, views, (32, 32)))
    seen = []
    data, media, info = tt.turntable(
        spec, fvr.View(20, 10, 0), 5, (32, 32), fmt="gif", fps=10, progress=lambda i, n, stage: seen.append((i, n))
    )
    assert media == "image/gif" and info["frames"] == 5 and info["size"] == (32, 32)
    assert seen[-1] == (5, 5) and all(n == 5 for _, n in seen)
    old = []
    with pytest.warns(DeprecationWarning, match="progress"):  # the old (done, total) still works
        tt.turntable(spec, fvr.View(20, 10, 0), 5, (8, 8), progress=lambda i, n: old.append((i, n)))
    assert old[-1] == (5, 5)
    im, px = _frames(data)
    assert im.format == "GIF" and im.n_frames == 5 and im.info["duration"] == 100
    # one window for the film: frame i is frame i's floats through the film's window
    lo, hi = info["window"]
    assert (lo, hi) == pytest.approx(imaging.auto_window(frames))
    for f, p in zip(frames, px):
        want = imaging.to_uint8(f, window=(lo, hi))[0]
        assert np.abs(p - want).max() <= 1
    assert np.abs(px[0] - px[2]).mean() > 0.5  # it turns
    data, media, _ = tt.turntable(spec, fvr.View(20, 10, 0), 4, (32, 32), fmt="webp")
    im, px = _frames(data)
    assert media == "image/webp" and im.format == "WEBP" and im.n_frames == 4 and im.is_animated
    # lit films are RGB
    data, _, _ = tt.turntable(
        fvr.prepare(np.pad(np.ones((6, 6, 6), np.float32), ((3, 3), (3, 3), (2, 4))), shading=True),  # no symmetry
        fvr.View(0, 0, 0),
        3,
        (24, 24),
        lights=[fvr.Light((1, 1, 1), (1, 0.5, 0.5))],
        ambient=0.2,
    )
    assert Image.open(io.BytesIO(data)).n_frames == 3


def test_bad_input_and_time_limit(spec):
    for kw, exc, match in (
        ({"n": 0}, ValueError, "at least 1"),
        ({"n": 2.5}, TypeError, "integer"),
        ({"fmt": "png"}, ValueError, "gif or webp"),
        ({"fps": 0}, ValueError, "fps"),
        ({"fps": float("nan")}, ValueError, "fps"),
    ):
        args = dict(n=3, fmt="gif", fps=12.0) | kw
        with pytest.raises(exc, match=match):
            tt.turntable(spec, fvr.View(0, 0, 0), args.pop("n"), (16, 16), **args)
    with pytest.raises(ValueError, match="finite"):
        tt.turntable(spec, fvr.View(float("nan"), 0, 0), 3, (16, 16))
    # a deadline the plan's prediction already misses: refused before the first frame
    calls = []
    with pytest.raises(tt.TurntableTimeout, match="fewer frames"):
        tt.turntable(
            spec,
            fvr.View(0, 0, 0),
            4 * tt.CHUNK,
            (16, 16),
            deadline=time.monotonic(),
            progress=lambda i, n, stage: calls.append(i),
        )
    assert calls == []


def test_time_limit_after_the_first_chunk(spec, monkeypatch):
    """A film the plan predicts in time but whose first chunk shows it will not be: refused
    after that chunk, before the rest is rendered."""
    monkeypatch.setattr(tt, "film_cost", lambda renderer, views: (0, 0.0))

    class Clock:  # a second per reading: the first chunk "takes" 1 s, the film 4 s
        t = -1.0

        @classmethod
        def monotonic(cls):
            cls.t += 1.0
            return cls.t

    monkeypatch.setattr(tt, "time", Clock)
    calls = []
    with pytest.raises(tt.TurntableTimeout, match="fewer frames"):
        tt.render_turntable(
            spec,
            fvr.View(0, 0, 0),
            4 * tt.CHUNK,
            (16, 16),
            deadline=2.5,
            progress=lambda i, n, stage: calls.append((i, n, stage)),
        )
    assert calls == [(tt.CHUNK, 4 * tt.CHUNK, "frames")]


def test_film_cost_is_the_plans(spec):
    """The film's predicted bytes and time are those of its frames' plans."""
    r = fvr.Renderer(spec, (16, 18))
    views = tt.turntable_views(fvr.View(10, 20, 0), 5)
    nbytes, seconds = tt.film_cost(r, views)
    costs = [r.cost(v) for v in views]
    assert seconds == pytest.approx(sum(c.seconds for c in costs)) and seconds > 0
    assert nbytes == 5 * 16 * 18 * 4 + tt.frames_in_flight(5) * max(c.nbytes for c in costs)
    assert tt.frames_in_flight(1) == 1 and tt.frames_in_flight(100) <= tt.CHUNK


def _cli(forked, *args):
    return forked.run(["-m", "fvr_numba.cli", *map(str, args)], timeout=240)


def test_cli_turntable_webp_and_render_json(tmp_path, forked):
    pytest.importorskip("pydicom")
    from fvr_numba.testing.dicom import series, zip_series

    z = tmp_path / "series.zip"
    z.write_bytes(zip_series(series()))
    out = tmp_path / "t.webp"
    r = _cli(forked, "turntable", z, "-n", 4, "-o", out, "--size", 24, "--quality", "fast", "-q")
    assert r.returncode == 0, r.stderr
    im = Image.open(out)
    assert im.format == "WEBP" and im.n_frames == 4
    bad = _cli(forked, "turntable", z, "-n", 4, "-o", tmp_path / "t.png", "--size", 24)
    assert bad.returncode == 2 and ".gif or .webp" in bad.stderr
    r = _cli(
        forked,
        "render",
        z,
        "-o",
        tmp_path / "v.png",
        "--size",
        24,
        "--quality",
        "fast",
        "--json",
        "--azimuth",
        30,
        "--elevation",
        20,
    )
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["frame"] == "LPS" and info["patient_orientation"] == "LF\\PH" and info["axes"] == "+x-z\\+y+z"
    assert info["size"] == [24, 24]
    np.save(tmp_path / "v.npy", np.ones((6, 7, 8), np.float32))
    info = json.loads(_cli(forked, "render", tmp_path / "v.npy", "-o", tmp_path / "w.png", "--json").stdout)
    assert info["frame"] is None and info["patient_orientation"] is None and info["axes"] == "+x\\+y"
    assert json.loads(_cli(forked, "info", z, "--json").stdout)["frame"] == "LPS"
