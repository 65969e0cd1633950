"""Batches: render_many in threads (bit for bit the loop of render, into numpy or zarr), and
fvr_numba.batch on a 2-worker Dask LocalCluster: same images, a killed worker, an interrupted
batch resumed chunk by chunk, and bad input refused before any work; the ``fvr batch`` CLI."""

import functools
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import batch, poses
from fvr_numba.testing import batch_hooks, phantoms

zarr = pytest.importorskip("zarr")
distributed = pytest.importorskip("distributed")

SIZE = (26, 30)


@pytest.fixture(scope="module")
def ct():
    return phantoms.ct_box((20, 22, 24), seed=9)


@pytest.fixture(scope="module")
def spec(ct):
    return fvr.prepare(ct, units="hu", quality="fast", spacing=(1.0, 0.9, 0.8), shading=True)


@pytest.fixture(scope="module")
def spec_path(spec, tmp_path_factory):
    return spec.save(tmp_path_factory.mktemp("spec") / "ct.fvr")


@pytest.fixture(scope="module")
def R():
    return poses.random_rotations(45, seed=5)


# ---------------------------------------------------------------------------- render_many
@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(drr=True, mu_water=0.03, clip=True),
        dict(ambient=0.2, lights=fvr.Light()),
        dict(preview=True, depth_cue=0.4, depth_cue_mode="sine"),
    ],
    ids=["plain", "drr", "lit", "preview"],
)
def test_render_many_threads_bit_for_bit(spec, R, kw):
    views = fvr.View.from_matrices(R[:12])
    ref = np.stack([fvr.render(spec, v, SIZE, **kw) for v in views])
    for th in (1, 2, 3):
        got = fvr.render_many(spec, views, SIZE, threads=th, **kw)
        assert got.dtype == np.float32 and np.array_equal(got, ref), th
    assert np.array_equal(fvr.render_many(spec, R[:12], SIZE, **kw), ref)  # (N, 3, 3) directly
    assert np.array_equal(fvr.render_many(spec, R[:12], SIZE, threads=2, kernel_threads=1, **kw), ref)


def test_render_many_outputs(spec, R, tmp_path):
    views = fvr.View.from_matrices(R)
    ref = np.stack([fvr.render(spec, v, SIZE, drr=True) for v in views])
    out = np.full((len(R),) + SIZE, np.nan, np.float32)
    seen = []
    got = fvr.render_many(
        spec, views, SIZE, threads=2, out=out, drr=True, progress=lambda d, n, stage: seen.append((d, n))
    )
    assert got is out and np.array_equal(out, ref)
    assert sorted(seen) == [(k, len(R)) for k in range(1, len(R) + 1)]
    mm = np.lib.format.open_memmap(tmp_path / "m.npy", mode="w+", dtype=np.float32, shape=ref.shape)
    fvr.render_many(spec, views, SIZE, out=mm, drr=True)
    assert np.array_equal(np.load(tmp_path / "m.npy"), ref)
    z = zarr.create_array(store=str(tmp_path / "z.zarr"), shape=ref.shape, chunks=(8,) + SIZE, dtype="float32")
    writes = []

    class Spy:  # a chunked output: whole chunks are written, each once
        shape, dtype, chunks = z.shape, z.dtype, z.chunks

        def __setitem__(self, key, value):
            writes.append((key.start, key.stop))
            z[key] = value

    fvr.render_many(spec, views, SIZE, threads=3, out=Spy(), drr=True)
    assert sorted(writes) == [(c, min(c + 8, len(R))) for c in range(0, len(R), 8)]
    assert np.array_equal(z[:], ref)
    # angles, a pose file and a scipy Rotation name the same views
    np.save(tmp_path / "p.npy", R)
    assert np.array_equal(fvr.render_many(spec, tmp_path / "p.npy", SIZE, drr=True), ref)
    a = poses.to_angles(R[:3])
    assert np.allclose(fvr.render_many(spec, a, SIZE), fvr.render_many(spec, R[:3], SIZE), atol=1e-2)


def test_render_many_bad_input(spec, R):
    views = fvr.View.from_matrices(R[:4])
    for out, msg in [(np.zeros((4,) + SIZE, np.float64), "float32"), (np.zeros((3,) + SIZE, np.float32), "shape")]:
        with pytest.raises(ValueError, match=msg):
            fvr.render_many(spec, views, SIZE, out=out)
    with pytest.raises(ValueError, match="threads"):
        fvr.render_many(spec, views, SIZE, threads=0)
    with pytest.raises(ValueError, match="kernel_threads"):
        fvr.render_many(spec, views, SIZE, kernel_threads=10**6)
    with pytest.raises(TypeError, match="unknown render options"):
        fvr.render_many(spec, views, SIZE, colour=1)
    bad = R[:4].copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"poses\[2\]"):
        fvr.render_many(spec, bad, SIZE)

    class Broken:
        shape, dtype, chunks = (4,) + SIZE, np.dtype("float32"), (2,)

        def __setitem__(self, key, value):
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fvr.render_many(spec, views, SIZE, threads=2, out=Broken())


def test_render_many_threads_on_workqueue_layer():
    """Numba's workqueue layer is not thread-safe: the kernels are serialised, images equal."""
    code = textwrap.dedent("""
        import numpy as np, numba, fvr_numba as fvr
        from fvr_numba import poses
        spec = fvr.prepare(np.random.default_rng(0).random((14, 16, 18)), shading=True)
        R = poses.random_rotations(16, seed=1)
        ref = np.stack([fvr.render(spec, v, 20, clip=True, ambient=0.1, lights=fvr.Light()) for v in fvr.View.from_matrices(R)])
        got = fvr.render_many(spec, R, 20, threads=4, clip=True, ambient=0.1, lights=fvr.Light())
        print("LAYER", numba.threading_layer(), "EQUAL", bool(np.array_equal(got, ref)))
    """)
    env = dict(os.environ, NUMBA_THREADING_LAYER="workqueue")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "LAYER workqueue EQUAL True" in r.stdout


# ---------------------------------------------------------------------------- Dask
@pytest.fixture(scope="module")
def client():
    import logging

    from fvr_numba._jit import EnvironKept

    kept = EnvironKept()  # the nannies' OMP_NUM_THREADS etc. must not reach the later tests' servers
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.CRITICAL
    )
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()
    kept.close()


def _reference(spec, R, **kw):
    return fvr.render_many(spec, R, SIZE, threads=1, **kw)


def test_dask_batch_equals_render_many(client, spec, spec_path, R, tmp_path):
    out = tmp_path / "v.zarr"
    res = batch.render(spec_path, R, out, client=client, chunk=8, size=SIZE, drr=True, progress=None)
    assert (res.chunks_total, res.chunks_rendered, res.chunks_skipped, res.views_rendered) == (6, 6, 0, 45)
    arr, P, done = batch.open_views(out)
    assert arr.shape == (45,) + SIZE and arr.chunks == (8,) + SIZE and arr.dtype == np.float32
    assert np.array_equal(arr[:], _reference(spec, R, drr=True)) and np.array_equal(P, R) and done == set(range(6))
    assert {t["pid"] for t in res.tasks} <= set(client.run(os.getpid).values())
    # each worker process memory-mapped the spectrum once
    assert sum(t["loaded_spectrum"] for t in res.tasks) <= 2
    again = batch.render(spec_path, R, out, client=client, size=SIZE, drr=True, progress=None)
    assert (again.chunks_rendered, again.chunks_skipped) == (0, 6)
    # lit RGB views, other chunking
    out2 = tmp_path / "lit.zarr"
    kw = dict(ambient=0.3, lights=[fvr.Light((1, 1, 0), (1, 0.5, 0.2))], depth_cue=0.3)
    batch.render(spec_path, R[:10], out2, client=client, chunk=4, size=SIZE, progress=None, **kw)
    assert np.array_equal(zarr.open_array(str(out2), mode="r")[:], _reference(spec, R[:10], **kw))


def test_dask_batch_survives_a_killed_worker(client, spec, spec_path, R, tmp_path):
    marker = tmp_path / "killed"
    out = tmp_path / "k.zarr"
    hook = functools.partial(batch_hooks.die_once, str(marker), 2)
    res = batch._render(spec_path, R, out, client=client, chunk=8, size=SIZE, view_options={"drr": True}, hook=hook)
    assert marker.exists()  # the worker did die, after writing chunk 2's data and before its marker
    assert res.chunks_rendered == 6 and batch.done_chunks(out) == set(range(6))
    assert np.array_equal(zarr.open_array(str(out), mode="r")[:], _reference(spec, R, drr=True))
    client.wait_for_workers(2, timeout=60)


def test_dask_batch_resumes_only_missing_chunks(client, spec, spec_path, R, tmp_path):
    out = tmp_path / "r.zarr"
    hook = functools.partial(batch_hooks.fail, {1, 4}, {3})
    with pytest.raises(batch.BatchError, match="3 of 6 chunks failed") as ei:
        batch._render(spec_path, R, out, client=client, chunk=8, size=SIZE, retries=0, hook=hook)
    assert ei.value.result.chunks_rendered == 3
    # chunk 3's data is there, but without its marker it is not done
    assert batch.done_chunks(out) == {0, 2, 5}
    res = batch.render(spec_path, R, out, client=client, size=SIZE, progress=None)
    assert (res.chunks_rendered, res.chunks_skipped, res.views_rendered) == (3, 3, 24)
    assert sorted(t["chunk"] for t in res.tasks) == [1, 3, 4]
    assert np.array_equal(zarr.open_array(str(out), mode="r")[:], _reference(spec, R))


def test_dask_batch_bad_input_before_any_work(client, spec_path, R, tmp_path):
    out = tmp_path / "bad.zarr"
    bad = R.copy()
    bad[7] = np.diag([1.0, 1.0, -1.0])
    nan = R.copy()
    nan[3, 1, 1] = np.nan
    for poses_, msg in [
        (bad, r"poses\[7\].*reflection"),
        (nan, r"poses\[3\].*NaN"),
        (R[:, :2], r"\(N, 3, 3\)"),
        (np.zeros((5, 4)), r"\(N, 3\)"),
    ]:
        with pytest.raises(ValueError, match=msg):
            batch.render(spec_path, poses_, out, client=client, size=SIZE, progress=None)
    with pytest.raises(ValueError, match="depth_cue"):
        batch.render(spec_path, R, out, client=client, size=SIZE, drr=True, depth_cue=0.5, progress=None)
    with pytest.raises(ValueError, match="no such spectrum"):
        batch.render(tmp_path / "none.fvr", R, out, client=client, size=SIZE)
    assert not out.exists()
    # an unreachable scheduler: refused within the timeout, nothing written
    with pytest.raises(batch.SchedulerUnreachable, match="127.0.0.1:9"):
        batch.render(spec_path, R, out, client="tcp://127.0.0.1:9", timeout=1.0, size=SIZE, progress=None)
    assert not out.exists()
    # an existing output of another shape, chunking or batch is left alone
    other = zarr.create_array(store=str(out), shape=(45, 10, 10), chunks=(8, 10, 10), dtype="float32")
    other[:] = 7.0
    with pytest.raises(ValueError, match=r"exists with shape \(45, 10, 10\)"):
        batch.render(spec_path, R, out, client=client, size=SIZE, progress=None)
    assert (zarr.open_array(str(out), mode="r")[:] == 7.0).all()
    ok = tmp_path / "ok.zarr"
    batch.render(spec_path, R[:9], ok, client=client, chunk=8, size=SIZE, progress=None)
    with pytest.raises(ValueError, match="chunks of 8"):
        batch.render(spec_path, R[:9], ok, client=client, chunk=4, size=SIZE, progress=None)
    with pytest.raises(ValueError, match="another spectrum, other poses or other view options"):
        batch.render(spec_path, R[1:10], ok, client=client, size=SIZE, progress=None)
    with pytest.raises(ValueError, match="another spectrum, other poses or other view options"):
        batch.render(spec_path, R[:9], ok, client=client, size=SIZE, clip=True, progress=None)
    res = batch.render(spec_path, R[1:10], ok, client=client, chunk=8, size=SIZE, overwrite=True, progress=None)
    assert res.chunks_rendered == 2
    (tmp_path / "file.zarr").write_text("not zarr")
    with pytest.raises(ValueError, match="not a zarr array"):
        batch.render(spec_path, R, tmp_path / "file.zarr", client=client, size=SIZE, progress=None)


def test_cli_batch(client, ct, tmp_path, capsys):
    from fvr_numba import cli

    np.save(tmp_path / "ct.npy", ct.astype(np.float32))
    out = tmp_path / "orbit.zarr"
    addr = client.scheduler.address
    argv = [
        "batch",
        str(tmp_path / "ct.npy"),
        "--orbit",
        "10",
        "-o",
        str(out),
        "--size",
        "24",
        "--scheduler",
        addr,
        "--chunk",
        "4",
        "--drr",
        "--kev",
        "80",
        "--png-dir",
        str(tmp_path / "png"),
        "--gif",
        str(tmp_path / "t.gif"),
        "--quality",
        "fast",
    ]
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    assert "prepared" in err and "3 chunks rendered" in err
    spec = fvr.Spectrum.load(tmp_path / "orbit.fvr")
    assert spec.info["units"] == "hu"
    ref = fvr.render_many(
        spec,
        poses.orbit(10),
        24,
        drr=True,
        mu_water=fvr.drr.mu_water_at(80),
        pixel_size=min(spec.spacing) * fvr.default_size(spec.shape)[0] / 24,
    )
    assert np.array_equal(zarr.open_array(str(out), mode="r")[:], ref)
    assert len(list((tmp_path / "png").glob("view_*.png"))) == 10 and (tmp_path / "t.gif").read_bytes()[:3] == b"GIF"
    assert cli.main(argv) == 0  # again: nothing to do, the spectrum reused
    err = capsys.readouterr().err
    assert "reusing" in err and "0 chunks rendered, 3 already there" in err
    # a spectrum as the source, poses from a CSV file
    (tmp_path / "p.csv").write_text("azimuth,elevation,roll\n0,0,0\n90,0,0\n")
    assert (
        cli.main(
            [
                "batch",
                str(tmp_path / "orbit.fvr"),
                "--poses",
                str(tmp_path / "p.csv"),
                "-o",
                str(tmp_path / "two.zarr"),
                "--size",
                "16",
                "--scheduler",
                addr,
                "-q",
            ]
        )
        == 0
    )
    assert zarr.open_array(str(tmp_path / "two.zarr"), mode="r").shape == (2, 16, 16)
    # bad input is a clean error (exit 2), nothing written
    (tmp_path / "bad.csv").write_text("azimuth,elevation,roll\n0,nan,0\n")
    assert (
        cli.main(
            [
                "batch",
                str(tmp_path / "orbit.fvr"),
                "--poses",
                str(tmp_path / "bad.csv"),
                "-o",
                str(tmp_path / "bad.zarr"),
                "--scheduler",
                "tcp://127.0.0.1:9",
            ]
        )
        == 2
    )
    assert "line 2" in capsys.readouterr().err and not (tmp_path / "bad.zarr").exists()
    assert (
        cli.main(
            [
                "batch",
                str(tmp_path / "orbit.fvr"),
                "--random",
                "3",
                "-o",
                str(tmp_path / "u.zarr"),
                "--scheduler",
                "tcp://127.0.0.1:9",
                "--timeout",
                "1",
            ]
        )
        == 2
    )
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err and not (tmp_path / "u.zarr").exists()
    assert (
        cli.main(
            ["batch", str(tmp_path / "orbit.fvr"), "--orbit", "3", "-o", str(tmp_path / "m.zarr"), "--mu-water", "0.02"]
        )
        == 2
    )
    assert "--mu-water and --kev need --drr" in capsys.readouterr().err


def test_cli_batch_local_workers(ct, tmp_path, capsys):
    """Without --scheduler: a LocalCluster of --workers processes, started and closed by the call
    (one worker: the module's cluster has the two-process cases), which leaves its caller's
    environment as it was (Dask's nannies write OMP_NUM_THREADS and others into it)."""
    import os

    from fvr_numba import cli

    environ = dict(os.environ)
    np.save(tmp_path / "ct.npy", ct.astype(np.float32))
    assert (
        cli.main(
            [
                "batch",
                str(tmp_path / "ct.npy"),
                "--random",
                "6",
                "-o",
                str(tmp_path / "v.zarr"),
                "--size",
                "16",
                "--workers",
                "1",
                "--chunk",
                "2",
                "--quality",
                "fast",
            ]
        )
        == 0
    )
    assert "3 chunks rendered" in capsys.readouterr().err
    assert dict(os.environ) == environ
    arr, P, done = batch.open_views(tmp_path / "v.zarr")
    spec = fvr.Spectrum.load(tmp_path / "v.fvr")
    assert done == {0, 1, 2} and np.array_equal(P, poses.random_rotations(6, seed=0))
    ref = fvr.render_many(
        spec, P, 16, pixel_size=min(spec.spacing) * fvr.default_size(spec.shape, 1.0, spec.spacing)[0] / 16
    )
    assert np.array_equal(arr[:], ref)


# ---------------------------------------------------------------------------- channels (issue 22)
@pytest.fixture(scope="module")
def mat(ct):
    return fvr.prepare(ct, units="hu", materials="auto", quality="fast", spacing=(1.0, 0.9, 0.8))


@pytest.fixture(scope="module")
def mat_path(mat, tmp_path_factory):
    return mat.save(tmp_path_factory.mktemp("mat") / "mat.fvr")


def _has_drr_extra() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("spekpy", "xraydb"))


def test_dask_batch_channels_equal_views(client, mat, mat_path, R, tmp_path):
    R = R[:10]
    views = fvr.View.from_matrices(R)
    w = {"bone": 1.0, "soft": 0.2}
    out = tmp_path / "w.zarr"
    res = batch.render(mat_path, R, out, client=client, chunk=4, size=SIZE, weights=w, progress=None)
    got = zarr.open_array(str(out), mode="r")[:]
    per_view = np.stack([fvr.render(mat, v, SIZE, weights=w) for v in views])
    assert res.shape == (10,) + SIZE and np.array_equal(got, per_view)
    assert np.array_equal(got, fvr.render_many(mat, R, SIZE, threads=1, weights=w))  # Dask == in memory
    # the same weights in another order resume the batch; other weights are refused, nothing mixed
    again = batch.render(mat_path, R, out, client=client, size=SIZE, weights={"soft": 0.2, "bone": 1.0}, progress=None)
    assert (again.chunks_rendered, again.chunks_skipped) == (0, 3)
    for other in ({"bone": 1.0, "soft": 0.3}, {"bone": 1.0}):
        with pytest.raises(ValueError, match="other view options"):
            batch.render(mat_path, R, out, client=client, size=SIZE, weights=other, progress=None)
    with pytest.raises(ValueError, match="other view options"):
        batch.render(mat_path, R, out, client=client, size=SIZE, progress=None)  # the default view
    assert np.array_equal(zarr.open_array(str(out), mode="r")[:], per_view)
    # channels=True: (N, C, H, W)
    out2 = tmp_path / "c.zarr"
    batch.render(mat_path, R, out2, client=client, chunk=4, size=SIZE, channels=True, progress=None)
    arr = zarr.open_array(str(out2), mode="r")
    assert arr.shape == (10, 3) + SIZE and arr.chunks == (4, 3) + SIZE
    assert np.array_equal(arr[:], np.stack([fvr.render(mat, v, SIZE, channels=True) for v in views]))
    with pytest.raises(ValueError, match="channel images"):
        batch.export_frames(out2, png_dir=tmp_path / "png")
    # bad channel options: refused on the client, before any work
    bad = tmp_path / "bad.zarr"
    for kw, msg in [
        (dict(weights={"femur": 1}), "unknown channel 'femur'"),
        (dict(weights={"bone": 1}, transfer=[(0, 0), (1, 1)]), "give one of"),
        (dict(kvp=120), "kvp applies to DRRs"),
    ]:
        with pytest.raises(ValueError, match=msg):
            batch.render(mat_path, R, bad, client=client, size=SIZE, progress=None, **kw)
    assert not bad.exists()


@pytest.mark.skipif(not _has_drr_extra(), reason="the drr extra (spekpy, xraydb)")
def test_dask_batch_polyenergetic(client, mat, mat_path, R, tmp_path):
    R = R[:6]
    kw = dict(drr=True, kvp=100, filtration={"Al": 2.5})
    out = tmp_path / "p.zarr"
    batch.render(mat_path, R, out, client=client, chunk=6, size=SIZE, progress=None, **kw)
    ref = np.stack([fvr.render(mat, v, SIZE, **kw) for v in fvr.View.from_matrices(R)])
    assert np.array_equal(zarr.open_array(str(out), mode="r")[:], ref)
    for other in (dict(kw, kvp=120), dict(kw, detector="counting"), dict(kw, filtration={"Al": 2.5, "Cu": 0.1})):
        with pytest.raises(ValueError, match="other view options"):
            batch.render(mat_path, R, out, client=client, size=SIZE, progress=None, **other)


def test_cli_batch_and_turntable_channels(client, ct, tmp_path, capsys):
    from fvr_numba import cli

    np.save(tmp_path / "ct.npy", ct.astype(np.int16))
    out = tmp_path / "bone.zarr"
    base = ["batch", str(tmp_path / "ct.npy"), "--orbit", "6", "--size", "24", "--scheduler", client.scheduler.address]
    base += ["--chunk", "4", "--quality", "fast", "--materials", "-q"]
    assert cli.main(base + ["-o", str(out), "--channel", "bone", "--png-dir", str(tmp_path / "png")]) == 0
    spec = fvr.Spectrum.load(tmp_path / "bone.fvr")
    assert spec.channels == ("air", "soft", "bone")
    pixel = min(spec.spacing) * fvr.default_size(spec.shape)[0] / 24
    ref = fvr.render_many(spec, poses.orbit(6), 24, weights={"bone": 1.0}, pixel_size=pixel)
    assert np.array_equal(zarr.open_array(str(out), mode="r")[:], ref)
    assert len(list((tmp_path / "png").glob("view_*.png"))) == 6
    # the same command with other weights into the same output: refused, the images kept
    capsys.readouterr()
    assert cli.main(base + ["-o", str(out), "--weights", "bone:1,soft:0.5"]) == 2
    assert "other view options" in capsys.readouterr().err
    # every channel image into (N, C, H, W); a spectrum prepared with labels is another spectrum
    out3 = tmp_path / "all.zarr"
    assert cli.main(base + ["-o", str(out3), "--all-channels"]) == 0
    assert zarr.open_array(str(out3), mode="r").shape == (6, 3, 24, 24)
    # bad options, in the command line's words
    for extra, word in [
        (["--weights", "femur:1"], "--weights: unknown channel 'femur'"),
        (["--weights", "bone"], "--weights must be key:number pairs"),
        (["--kvp", "120"], "--kvp applies to DRRs: pass --drr"),
        (["--drr", "--kvp", "900"], "--kvp must be within spekpy's range"),
        (["--all-channels", "--gif", str(tmp_path / "x.gif")], "--all-channels writes (N, C, H, W)"),
    ]:
        capsys.readouterr()
        assert cli.main(base + ["-o", str(tmp_path / "bad.zarr")] + extra) == 2
        err = capsys.readouterr().err
        assert word in err and "weights=" not in err and "kvp=" not in err, err
    # the turntable: a channel's film; --all-channels refused
    gif = tmp_path / "bone.gif"
    tt = ["turntable", str(tmp_path / "ct.npy"), "-n", "4", "--size", "24", "--quality", "fast", "--materials", "-q"]
    assert cli.main(tt + ["-o", str(gif), "--channel", "bone"]) == 0 and gif.read_bytes()[:3] == b"GIF"
    capsys.readouterr()
    assert cli.main(tt + ["-o", str(gif), "--all-channels"]) == 2
    assert "a turntable's frame is one image" in capsys.readouterr().err


def test_turntable_channels(mat):
    from fvr_numba import turntable as tt

    v = fvr.View(20, 10)
    frames = tt.render_turntable(mat, v, 4, SIZE, weights={"bone": 1.0})
    ref = np.stack([fvr.render(mat, f, SIZE, weights={"bone": 1.0}) for f in tt.turntable_views(v, 4)])
    assert np.array_equal(frames, ref)
    data, media, info = tt.turntable(mat, v, 3, SIZE, weights={"soft": 1.0})
    assert media == "image/gif" and info["frames"] == 3
    with pytest.raises(ValueError, match="one image"):
        tt.turntable(mat, v, 3, SIZE, channels=True)
    with pytest.raises(ValueError, match="unknown channel"):
        tt.render_turntable(mat, v, 3, SIZE, weights={"femur": 1.0})


def test_environ_kept_puts_back_what_a_cluster_writes(monkeypatch):
    """_jit.EnvironKept: the variables added since are removed, those changed or removed set back."""
    import os

    from fvr_numba._jit import EnvironKept

    monkeypatch.setenv("FVR_TEST_KEEP", "a")
    monkeypatch.setenv("FVR_TEST_GONE", "x")
    monkeypatch.delenv("FVR_TEST_NEW", raising=False)
    before = dict(os.environ)
    kept = EnvironKept()
    monkeypatch.setenv("FVR_TEST_NEW", "1")  # as a nanny's OMP_NUM_THREADS
    monkeypatch.setenv("FVR_TEST_KEEP", "b")
    monkeypatch.delenv("FVR_TEST_GONE")
    assert dict(os.environ) != before
    kept.close()
    assert dict(os.environ) == before
