"""The demo's spectrum kept for the next run (fvr_numba.demo_cache): read back only when intact
and made from the same inputs, and then rendering exactly what a fresh prepare renders."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import cli, demo_cache
from fvr_numba.io import load_demo
from fvr_numba.testing.kernel_counts import PRELUDE


@pytest.fixture(scope="module")
def demo():
    vol, meta = load_demo()
    return vol, dict(quality="balanced", spacing=tuple(meta["spacing"]))


def _files(folder):
    return sorted(p for p in folder.iterdir() if p.suffix == ".fvr")


@pytest.fixture(scope="module")
def kept(demo, tmp_path_factory):
    """The demo's spectrum (``demo``'s keywords) prepared once, and the file cached_prepare kept
    of it: tests that need a kept file start from a copy instead of preparing again."""
    vol, kw = demo
    folder = tmp_path_factory.mktemp("kept")
    spec, cached = demo_cache.cached_prepare(vol, folder=folder, **kw)
    assert not cached
    (path,) = _files(folder)
    return spec, path


def _seed(folder, kept):
    """``folder`` holding a copy of the kept file (as after a first cached_prepare there)."""
    shutil.copy2(kept[1], folder / kept[1].name)
    return kept[0]


def _same_spectrum(a, b):
    assert (a.shape, a.padded, a.filter, a.quality, a.storage) == (b.shape, b.padded, b.filter, b.quality, b.storage)
    assert (a.scale, a.grad_scale, a.background, a.adaptive_db) == (b.scale, b.grad_scale, b.background, b.adaptive_db)
    assert tuple(a.spacing) == tuple(b.spacing) and a.encoding == b.encoding
    assert np.array_equal(a.data, b.data)
    assert (a.grad is None) == (b.grad is None)
    if a.grad is not None:
        assert np.array_equal(a.grad, b.grad)


@pytest.mark.parametrize("shading", [False, True])
def test_kept_spectrum_renders_what_a_fresh_prepare_renders(tmp_path, demo, shading):
    vol, kw = demo
    fresh = fvr.prepare(vol, shading=shading, **kw)
    first, cached1 = demo_cache.cached_prepare(vol, folder=tmp_path, shading=shading, **kw)
    again, cached2 = demo_cache.cached_prepare(vol, folder=tmp_path, shading=shading, **kw)
    assert (cached1, cached2) == (False, True)
    assert len(_files(tmp_path)) == 1
    _same_spectrum(fresh, again)
    lights = [fvr.Light((1, 1, 1), (1, 0.5, 0.5))] if shading else None
    for view in (fvr.View(30, 15, 0), fvr.View(0, 90, 10)):
        want = fvr.render(fresh, view, 96, lights=lights)
        assert np.array_equal(fvr.render(again, view, 96, lights=lights), want)
        assert np.array_equal(fvr.render(first, view, 96, lights=lights), want)


def test_hu_demo_is_kept_apart_and_renders_the_same_drr(tmp_path):
    vol, meta = load_demo(units="hu")
    kw = dict(spacing=tuple(meta["spacing"]), units="hu")
    fresh = fvr.prepare(vol, **kw)
    demo_cache.cached_prepare(vol, folder=tmp_path, **kw)
    again, cached = demo_cache.cached_prepare(vol, folder=tmp_path, **kw)
    assert cached
    view = fvr.View(90, 0, 0)
    assert np.array_equal(fvr.render(again, view, 64, drr=True), fvr.render(fresh, view, 64, drr=True))


@pytest.mark.parametrize("where", ["data", "header", "truncated"])
def test_a_corrupt_file_is_recomputed_and_replaced(tmp_path, demo, kept, where):
    vol, kw = demo
    fresh = _seed(tmp_path, kept)
    (path,) = _files(tmp_path)
    raw = bytearray(path.read_bytes())
    if where == "data":
        raw[-5000] ^= 0x40
    elif where == "header":  # a digit of the scale: the arrays' CRCs still match
        i = raw.index(b'"scale": ') + len(b'"scale": ') + 2
        raw[i] = ord("7") if raw[i] != ord("7") else ord("3")
    else:
        raw = raw[: len(raw) // 2]
    path.write_bytes(bytes(raw))
    spec, cached = demo_cache.cached_prepare(vol, folder=tmp_path, **kw)
    assert not cached
    _same_spectrum(spec, fresh)
    (repl,) = _files(tmp_path)
    again, cached = demo_cache.cached_prepare(vol, folder=tmp_path, **kw)
    assert cached and repl.read_bytes() != bytes(raw)
    _same_spectrum(again, fresh)


def test_other_inputs_or_sources_are_another_key(tmp_path, demo, kept, monkeypatch):
    vol, kw = demo
    _seed(tmp_path, kept)
    assert demo_cache.cached_prepare(vol, folder=tmp_path, **kw)[1]
    assert not demo_cache.cached_prepare(vol, folder=tmp_path, **dict(kw, quality="fast"))[1]
    other = vol.copy()
    other[40, 30, 30] += 1
    assert not demo_cache.cached_prepare(other, folder=tmp_path, **kw)[1]
    key = demo_cache.spectrum_key(vol, kw)
    monkeypatch.setattr(demo_cache, "sources_digest", lambda: "edited sources")
    assert demo_cache.spectrum_key(vol, kw) != key
    assert not demo_cache.cached_prepare(vol, folder=tmp_path, **kw)[1]
    monkeypatch.setattr(demo_cache, "_platform", lambda: {"cpu": "another"})
    assert not demo_cache.cached_prepare(vol, folder=tmp_path, **kw)[1]


def test_sources_digest_follows_a_source_edit(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg"
    (pkg / "kernels").mkdir(parents=True)
    (pkg / "service").mkdir()
    for rel in ("demo_cache.py", "kernels/slice.py", "service/app.py"):
        (pkg / rel).write_text("x = 1\n")
    monkeypatch.setattr(demo_cache, "__file__", str(pkg / "demo_cache.py"))
    digests = []
    for rel, text in ((None, None), ("kernels/slice.py", "x = 2\n"), ("service/app.py", "y = 3\n")):
        if rel:
            (pkg / rel).write_text(text)
        demo_cache.sources_digest.cache_clear()
        digests.append(demo_cache.sources_digest())
    demo_cache.sources_digest.cache_clear()
    assert digests[0] != digests[1]  # a kernel's source is part of the key
    assert digests[1] == digests[2]  # the service's is not


def test_an_unwritable_folder_only_keeps_nothing(tmp_path, demo):
    vol, kw = demo
    folder = tmp_path / "a file"
    folder.write_text("not a folder")
    spec, cached = demo_cache.cached_prepare(vol, folder=folder, **kw)
    assert not cached and spec.shape == vol.shape
    assert not demo_cache.cached_prepare(vol, folder=folder, **kw)[1]
    assert [p.name for p in tmp_path.iterdir()] == ["a file"]


def test_the_folder_keeps_the_most_recently_used(tmp_path, monkeypatch):
    monkeypatch.setattr(demo_cache, "KEEP", 2)
    vol = np.zeros((10, 9, 8), np.float32)
    vol[3:7, 2:6, 2:6] = 1.0
    for sp in ((1.0, 1.0, 1.0), (2.0, 1.0, 1.0), (1.0, 1.0, 2.0)):
        demo_cache.cached_prepare(vol, folder=tmp_path, spacing=sp)
    assert len(_files(tmp_path)) == 2
    assert not demo_cache.cached_prepare(vol, folder=tmp_path, spacing=(1.0, 1.0, 1.0))[1]  # the oldest went
    assert demo_cache.cached_prepare(vol, folder=tmp_path, spacing=(1.0, 1.0, 2.0))[1]


def test_bad_keywords_are_refused(tmp_path):
    vol = np.zeros((4, 4, 4), np.float32)
    with pytest.raises(TypeError, match="progress"):
        demo_cache.cached_prepare(vol, folder=tmp_path, progress=lambda *a: None)
    with pytest.raises(TypeError, match="key"):
        demo_cache.cached_prepare(vol, folder=tmp_path, background=np.zeros(2))
    with pytest.raises(TypeError, match="volume"):
        demo_cache.spectrum_key([[[0.0]]], {})
    assert list(tmp_path.iterdir()) == []


def test_cli_demo_keeps_its_spectrum(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(demo_cache, "cache_folder", lambda: tmp_path / "kept")
    outs = [tmp_path / "a.png", tmp_path / "b.png"]
    for out in outs:
        assert cli.main(["render", "demo", "--size", "64", "-o", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert "kept from an earlier run" not in err[0] and "kept from an earlier run" in err[1]
    assert outs[0].read_bytes() == outs[1].read_bytes()
    assert len(_files(tmp_path / "kept")) == 1
    # the channel spectra are not kept (a labels volume would be part of the key)
    assert cli.main(["render", "demo", "--size", "32", "--materials", "-o", str(tmp_path / "m.png")]) == 0
    assert len(_files(tmp_path / "kept")) == 1


_SECOND_RUN = (
    PRELUDE
    + """
from fvr_numba import cli
assert cli.main(["render", "demo", "--size", "48", "-o", sys.argv[1]]) == 0
n["refreshed_typing"] = "numba.np.linalg" in sys.modules
print(json.dumps(n))
"""
)


def test_second_demo_run_loads_only_the_render_kernels(tmp_path):
    """With the kernels and the demo's spectrum kept (the suite's kernel cache: the first run
    fills what is missing), the next run compiles nothing, reads the render's kernels only,
    and leaves Numba's registries alone (no context refresh)."""
    runs = []
    for name in ("a.png", "b.png"):
        r = subprocess.run(
            [sys.executable, "-c", _SECOND_RUN, str(tmp_path / name)], capture_output=True, text=True, timeout=600
        )
        assert r.returncode == 0, r.stderr[-2000:]
        runs.append(json.loads(r.stdout.splitlines()[-1]))
    assert runs[1]["compiled"] == 0 and 0 < runs[1]["loaded"] <= 3
    assert runs[1]["refreshed_typing"] is False
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_bench_startup_removes_the_kept_spectrum_folder():
    from bench import startup

    assert startup.DEMO_FOLDER == demo_cache.FOLDER


def test_tail_prediction_reuses_each_axis_grid(demo, monkeypatch):
    """The demo's tail prediction computes each periodic kernel once per grid (an axis is the rows
    of two views and the columns of two), with the same figures as without keeping them."""
    from fvr_numba import aliasing

    vol, kw = demo
    proj = aliasing.Projections.of(vol, float(vol.min()))
    calls = []
    real = aliasing._periodic
    monkeypatch.setattr(aliasing, "_periodic", lambda *a: calls.append((a[0].shape,) + a[1:]) or real(*a))
    for t in (0.0, 0.5):
        calls.clear()
        fig = aliasing.axis_tail_db(proj, kw["spacing"], t)
        # 6 views x 2 parities x (rows, columns) = 24 kernels, each grid of them computed once
        assert len(calls) == len(set(calls)) < 24
        with monkeypatch.context() as m:  # no grids kept: each view's kernels computed, the same figure
            kernels = aliasing._kernels
            m.setattr(aliasing, "_kernels", lambda *a: kernels(*a[:7]))
            calls.clear()
            assert aliasing.axis_tail_db(proj, kw["spacing"], t) == fig
            assert len(calls) == 24
