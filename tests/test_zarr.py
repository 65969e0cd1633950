"""Zarr and OME-Zarr input: plain arrays (v2, v3), OME 0.4 / 0.5 pyramids, zipped stores, bad stores."""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")

from fvr_numba.io import VolumeError, VolumeTooLargeError, read_volume  # noqa: E402
from fvr_numba.io.zarr import LazyVolume, read_zarr  # noqa: E402


def _vol(shape=(9, 12, 10), seed=3):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 4000, size=shape, dtype=np.uint16)


def _plain(path, vol, fmt, chunks=(4, 5, 3)):
    a = zarr.create_array(store=str(path), shape=vol.shape, chunks=chunks, dtype=vol.dtype, zarr_format=fmt)
    a[:] = vol
    return path


def _pyramid(path, vol, version: str, *, axes=None, unit="micrometer", scale0=(2.0, 0.5, 0.5), channel=False):
    """A 3-level OME pyramid (each level halves every spatial axis)."""
    fmt = 2 if version == "0.4" else 3
    g = zarr.open_group(str(path), mode="w", zarr_format=fmt)
    axes = axes or ([{"name": "c", "type": "channel"}] if channel else []) + [
        {"name": n, "type": "space", "unit": unit} for n in "zyx"
    ]
    datasets, levels = [], []
    lev = vol
    for i in range(3):
        data = lev[None] if channel else lev
        a = g.create_array(str(i), shape=data.shape, chunks=tuple(min(4, s) for s in data.shape), dtype=data.dtype)
        a[:] = data
        s = [float(v * 2**i) for v in scale0]
        datasets.append(
            {"path": str(i), "coordinateTransformations": [{"type": "scale", "scale": ([1.0] if channel else []) + s}]}
        )
        levels.append(lev)
        lev = lev[::2, ::2, ::2]
    ms = [{"version": version, "name": "img", "axes": axes, "datasets": datasets}]
    if version == "0.4":
        g.attrs["multiscales"] = ms
    else:
        g.attrs["ome"] = {"version": "0.5", "multiscales": [{k: v for k, v in ms[0].items() if k != "version"}]}
    return path, levels


@pytest.mark.parametrize("fmt", [2, 3])
def test_plain_array_round_trip_and_lazy_slices(tmp_path, fmt):
    vol = _vol()
    p = _plain(tmp_path / "v.zarr", vol, fmt)
    lazy, meta = read_zarr(p)
    assert isinstance(lazy, LazyVolume) and lazy.shape == vol.shape and lazy.dtype == vol.dtype
    assert meta["zarr_format"] == fmt and meta["spacing"] == (1.0, 1.0, 1.0) and meta["missing_chunks"] == 0
    np.testing.assert_array_equal(np.asarray(lazy), vol)
    np.testing.assert_array_equal(lazy[2:5], vol[2:5])
    np.testing.assert_array_equal(lazy[3], vol[3])
    np.testing.assert_array_equal(lazy[:, 1:7, ::2], vol[:, 1:7, ::2])
    full, _ = read_volume(p)  # through the format table, read whole
    np.testing.assert_array_equal(np.asarray(full), vol)


@pytest.mark.parametrize("version", ["0.4", "0.5"])
def test_ome_pyramid_levels_spacing_and_limits(tmp_path, version):
    vol = _vol((16, 20, 12))
    p, levels = _pyramid(tmp_path / "img.ome.zarr", vol, version)
    v0, m0 = read_zarr(p)
    assert m0["ome_version"] == version and m0["level"] == 0
    assert m0["levels"] == [list(lv.shape) for lv in levels]
    assert m0["spacing"] == pytest.approx((2e-3, 0.5e-3, 0.5e-3))  # micrometres -> mm
    np.testing.assert_array_equal(np.asarray(v0), vol)
    # the finest level that fits the limit
    v1, m1 = read_zarr(p, max_voxels=levels[1].size)
    assert m1["level"] == 1 and m1["spacing"] == pytest.approx((4e-3, 1e-3, 1e-3))
    np.testing.assert_array_equal(np.asarray(v1), levels[1])
    v2, m2 = read_zarr(p, level=2)
    np.testing.assert_array_equal(np.asarray(v2), levels[2])
    with pytest.raises(VolumeTooLargeError, match="every one of its 3 levels"):
        read_zarr(p, max_voxels=levels[2].size - 1)
    with pytest.raises(VolumeTooLargeError, match="level 0"):
        read_zarr(p, level=0, max_voxels=levels[1].size)
    with pytest.raises(VolumeError, match="level must be"):
        read_zarr(p, level=3)


def test_ome_axis_order_and_singleton_channel(tmp_path):
    """Axes stored x, y, z come back in numpy order z, y, x; a channel axis of length 1 is dropped."""
    vol = _vol((6, 8, 10))
    g = zarr.open_group(str(tmp_path / "xyz.zarr"), mode="w", zarr_format=2)
    stored = np.transpose(vol, (2, 1, 0))[None]  # (c, x, y, z)
    a = g.create_array("0", shape=stored.shape, chunks=(1, 4, 4, 4), dtype=stored.dtype)
    a[:] = stored
    g.attrs["multiscales"] = [
        {
            "version": "0.4",
            "axes": [
                {"name": "c", "type": "channel"},
                {"name": "x", "type": "space", "unit": "millimeter"},
                {"name": "y", "type": "space", "unit": "millimeter"},
                {"name": "z", "type": "space", "unit": "millimeter"},
            ],
            "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 0.3, 0.4, 1.5]}]}],
        }
    ]
    v, m = read_zarr(tmp_path / "xyz.zarr")
    assert v.shape == vol.shape and m["spacing"] == pytest.approx((1.5, 0.4, 0.3))
    np.testing.assert_array_equal(np.asarray(v), vol)
    np.testing.assert_array_equal(v[1:4, 2], vol[1:4, 2])


def test_zipped_store_with_a_root_folder(tmp_path):
    vol = _vol((8, 9, 7))
    p, _ = _pyramid(tmp_path / "img.zarr", vol, "0.4")
    z = tmp_path / "upload.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for root, _, files in os.walk(p):
            for f in files:
                full = os.path.join(root, f)
                zf.write(full, os.path.relpath(full, tmp_path))  # members img.zarr/...
    v, m = read_zarr(z)
    np.testing.assert_array_equal(np.asarray(v), vol)
    full, meta = read_volume(z)
    assert meta["format"] == "zarr"
    np.testing.assert_array_equal(np.asarray(full), vol)


def test_bad_stores(tmp_path):
    vol = _vol()
    # a chunk that fails to decode
    p = _plain(tmp_path / "bad.zarr", vol, 2)
    chunk = next(f for f in sorted(os.listdir(p)) if f[0].isdigit())
    (p / chunk).write_bytes(b"\x00garbage")
    lazy, _ = read_zarr(p)
    with pytest.raises(VolumeError, match="could not be read"):
        np.asarray(lazy)
    # metadata that is not JSON
    p2 = _plain(tmp_path / "json.zarr", vol, 2)
    (p2 / ".zarray").write_text("{not json")
    with pytest.raises(VolumeError, match="unreadable zarr metadata"):
        read_zarr(p2)
    # a declared shape over the limit: refused from the metadata, before any chunk is read
    big = zarr.create_array(
        store=str(tmp_path / "big.zarr"), shape=(4096, 4096, 4096), chunks=(64, 64, 64), dtype="uint16", zarr_format=3
    )
    del big
    with pytest.raises(VolumeTooLargeError, match="more than the limit"):
        read_zarr(tmp_path / "big.zarr", max_voxels=1 << 27)
    # OME without usable axes
    q, _ = _pyramid(tmp_path / "noaxes.zarr", vol, "0.4", axes=[{"name": "a"}, {"name": "b"}, {"name": "c"}])
    with pytest.raises(VolumeError, match="spatial axes"):
        read_zarr(q)
    r, _ = _pyramid(tmp_path / "chan.zarr", vol, "0.4")
    attrs = json.loads((r / ".zattrs").read_text())
    attrs["multiscales"][0]["axes"][0]["unit"] = "furlong"
    (r / ".zattrs").write_text(json.dumps(attrs))
    with pytest.raises(VolumeError, match="unknown space unit"):
        read_zarr(r)
    # two channels cannot be rendered
    g = zarr.open_group(str(tmp_path / "two.zarr"), mode="w", zarr_format=2)
    a = g.create_array("0", shape=(2, 4, 4, 4), chunks=(1, 4, 4, 4), dtype="uint8")
    a[:] = 1
    g.attrs["multiscales"] = [
        {
            "version": "0.4",
            "axes": [{"name": "c", "type": "channel"}] + [{"name": n, "type": "space"} for n in "zyx"],
            "datasets": [{"path": "0"}],
        }
    ]
    with pytest.raises(VolumeError, match="one channel"):
        read_zarr(tmp_path / "two.zarr")
    # a 2D array, a group of several 3D arrays, a zip without a store
    _plain(tmp_path / "flat.zarr", np.zeros((4, 4), np.uint8), 2, chunks=(2, 2))
    with pytest.raises(VolumeError, match="3 axes"):
        read_zarr(tmp_path / "flat.zarr")
    g = zarr.open_group(str(tmp_path / "many.zarr"), mode="w")
    for n in ("a", "b"):
        g.create_array(n, shape=(3, 3, 3), dtype="f4")[:] = 1
    with pytest.raises(VolumeError, match="give array=NAME"):
        read_zarr(tmp_path / "many.zarr")
    v, m = read_zarr(tmp_path / "many.zarr", array="b")
    assert v.shape == (3, 3, 3) and m["array"] == "b"
    with zipfile.ZipFile(tmp_path / "x.zip", "w") as zf:
        zf.writestr("readme.txt", "hello")
    with pytest.raises(VolumeError, match="no zarr store"):
        read_zarr(tmp_path / "x.zip")


def test_missing_chunks_are_counted(tmp_path):
    vol = np.zeros((8, 8, 8), np.uint16)
    vol[:4] = 7  # zarr writes no chunk that is all fill value
    p = _plain(tmp_path / "sparse.zarr", vol, 3, chunks=(4, 8, 8))
    v, m = read_zarr(p)
    assert m["missing_chunks"] == 1
    np.testing.assert_array_equal(np.asarray(v), vol)


def test_cli_renders_an_ome_zarr_directory(tmp_path, forked):
    """`fvr info` and `fvr render` take a store directory (the OME scale is the spacing), run as
    ``python -m fvr_numba.cli`` in a process of its own (forked)."""
    vol = np.zeros((12, 16, 20), np.int16)
    vol[3:9, 4:12, 5:15] = 100
    p, _ = _pyramid(tmp_path / "box.zarr", vol, "0.5", unit="millimeter", scale0=(2.0, 1.0, 1.0))
    run = ["-m", "fvr_numba.cli"]
    r = forked.run([*run, "info", p, "--json"], timeout=240)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["format"] == "zarr" and info["shape_zyx"] == [12, 16, 20] and info["spacing_zyx"] == [2.0, 1.0, 1.0]
    out = tmp_path / "box.npy"
    r = forked.run([*run, "render", p, "-o", out, "--size", "40"], timeout=240)
    assert r.returncode == 0, r.stderr
    img = np.load(out)
    # the line integral through the box's middle is its depth (6 slices x 2 mm) x 100
    assert img.shape == (40, 40) and img[20, 20] == pytest.approx(6 * 2.0 * 100, rel=0.02)


def test_lazy_store_feeds_the_streaming_prepare(tmp_path):
    """A chunked store read lazily prepares, slab by slab, the very spectrum of the array in RAM."""
    import fvr_numba as fvr
    from fvr_numba.preparation import Budgets

    vol = _vol((13, 12, 10)).astype(np.int16)
    p, _ = _pyramid(tmp_path / "s.zarr", vol, "0.4")
    lazy, meta = read_volume(p, lazy=True)
    assert isinstance(lazy, LazyVolume)
    streamed = fvr.prepare(
        lazy, spacing=meta["spacing"], budgets=Budgets(slab_bytes=32 << 10)
    )  # a few planes at a time
    in_ram = fvr.prepare(vol, spacing=meta["spacing"])
    assert np.array_equal(np.asarray(streamed.data), np.asarray(in_ram.data))
    view = fvr.View(30, 20, 0)
    assert np.array_equal(fvr.render(streamed, view), fvr.render(in_ram, view))
