"""No record breaks the list or the start-up, and resource faults are never taken for corruption
(issue 23 items 2 and 3): the store and the app in process, with small volumes."""

from __future__ import annotations

import errno
import gc
import io
import json
import os
import zipfile

import numpy as np
import pytest

from fvr_numba.service.settings import Settings
from fvr_numba.testing.containers import raw_nrrd
from fvr_numba.testing.http import npy_bytes, upload, wait_status

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")


def _phantom(shape=(10, 9, 8), seed=0):
    rng = np.random.default_rng(seed)
    v = np.zeros(shape, np.float32)
    v[2:-2, 2:-2, 2:-2] = 50 + rng.random((shape[0] - 4, shape[1] - 4, shape[2] - 4)).astype(np.float32)
    return v


def _volume_files(data) -> list[str]:
    return sorted(p.name for p in data.iterdir() if p.is_file() and p.name != ".lock")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    """An in-process app (its lifespan: store, warm-up) without the demo, and its data directory."""
    from fastapi.testclient import TestClient

    from fvr_numba.service.app import create_app

    data = tmp_path_factory.mktemp("faults") / "data"
    app = create_app(Settings(data_dir=data, demo=False))
    with TestClient(app) as c:
        yield c, data, app


def _ome_zarr_zip(vol, scale, unit) -> bytes:
    zarr = pytest.importorskip("zarr")
    buf = io.BytesIO()
    store_dir = {}
    g = zarr.open_group(store=store_dir, mode="w", zarr_format=2)
    a = g.create_array("0", shape=vol.shape, chunks=vol.shape, dtype=vol.dtype)
    a[:] = vol
    g.attrs["multiscales"] = [
        {
            "version": "0.4",
            "axes": [{"name": n, "type": "space", "unit": unit} for n in "zyx"],
            "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": list(scale)}]}],
        }
    ]
    with zipfile.ZipFile(buf, "w") as zf:
        for key, value in store_dir.items():
            zf.writestr(key, value.to_bytes() if hasattr(value, "to_bytes") else bytes(value))
    return buf.getvalue()


# ---------------------------------------------------------------------------- item 2: geometry at upload
def test_absurd_spacings_are_422_and_store_nothing(api):
    c, data, _ = api
    v = _phantom()
    before = _volume_files(data)
    listed = c.get("/api/volumes").json()
    cases = [
        ("q.npy", npy_bytes(v), {"spacing": "1e-320,1,1"}),
        ("n.nrrd", raw_nrrd(v, "1e160 1 1"), {}),
        ("z.zip", _ome_zarr_zip(v, (1e150, 1.0, 1.0), "parsec"), {"format": "zarr"}),
    ]
    for name, body, params in cases:
        r = upload(c, name, body, quality="fast", shading="false", **params)
        assert r.status_code == 422, (name, r.status_code, r.text)
        detail = r.json()["detail"]
        assert detail.startswith("spacing: ") and "upload-" not in detail and str(data) not in detail, detail
        assert _volume_files(data) == before and not list((data / "tmp").iterdir()), name
        assert c.get("/api/volumes").json() == listed
    # the same files with a sane spacing given (or cubic voxels) are accepted
    ok = upload(c, "n.nrrd", raw_nrrd(v, "1e160 1 1"), quality="fast", shading="false", physical="false")
    assert ok.status_code == 202, ok.text
    rec = wait_status(c, ok.json()["id"])
    assert rec["spacing"] == [1.0, 1.0, 1.0] and rec["default_size"] == [16, 16]
    assert c.get("/api/volumes").status_code == 200


def test_geometry_is_checked_and_bounded():
    from fvr_numba.service.store.records import MAX_DEFAULT_SIDE, geometry

    g = geometry([93, 64, 64], [1.5, 1.0, 1.0])
    assert g["default_size"] == [167, 167] and g["pixel_size"] == 1.0 and g["extent"] == [139.5, 64.0, 64.0]
    for sp in ([1e-320, 1, 1], [1e160, 1, 1], [float("nan"), 1, 1], [1e-9, 1, 1], [0.0, 1, 1]):
        with pytest.raises(ValueError, match="^spacing: "):
            geometry([16, 16, 16], sp)
    side = geometry([16, 16, 16], [0.005, 1, 1])["default_size"][0]  # anisotropic, still renderable
    assert 4000 < side <= MAX_DEFAULT_SIDE
    with pytest.raises(TypeError, match="shape"):
        geometry("abc", [1, 1, 1])


# ---------------------------------------------------------------------------- item 2: records at start
def _record_dict(vid, **kw):
    d = {
        "id": vid,
        "name": "v",
        "shape": [10, 9, 8],
        "dtype": "float32",
        "format": "npy",
        "spacing": [1.0, 1.0, 1.0],
        "quality": "fast",
        "shading": False,
        "status": "ready",
    }
    d.update(kw)
    return d


def test_records_that_cannot_load_are_set_aside_and_the_app_starts(tmp_path):
    """Hand-corrupted records on disk: each is renamed with its spectrum and named with its error
    in the start-up report; the app starts and lists the good volume, which still renders."""
    from fastapi.testclient import TestClient

    from fvr_numba.service.app import create_app
    from fvr_numba.service.store import Record, Store

    data = tmp_path / "data"
    store = Store(Settings(data_dir=data, demo=False))
    v = _phantom()
    good = Record(**_record_dict("a" * 24, status="preparing"))
    store.submit(good, v, wait=True)
    assert good.status == "ready"
    store.close()
    spectrum = (data / f"{good.id}.fvr").read_bytes()
    bad = {
        "1" * 24: json.dumps(_record_dict("1" * 24, spacing=[1e-320, 1.0, 1.0])),  # overflows default_size
        "2" * 24: json.dumps(_record_dict("2" * 24, spacing=[1e160, 1.0, 1.0])),
        "3" * 24: '{"id": "' + "3" * 24 + '", "shape": [1, 2',  # cut short
        "4" * 24: json.dumps(_record_dict("4" * 24, shape="abc")),
    }
    for vid, text in bad.items():
        (data / f"{vid}.json").write_text(text)
        (data / f"{vid}.fvr").write_bytes(spectrum)  # a spectrum beside it: set aside too, not deleted
    # NaN (no JSON answer may carry it) is listed as null, not a 500 for everyone
    nan = "6" * 24
    (data / f"{nan}.json").write_text(
        json.dumps(_record_dict(nan, status="failed", progress=float("nan"), created=4e9))
    )
    app = create_app(Settings(data_dir=data, demo=False))
    with TestClient(app) as c:
        listing = c.get("/api/volumes")
        assert listing.status_code == 200 and [r["id"] for r in listing.json()] == [good.id, nan]
        assert listing.json()[1]["progress"] is None
        assert c.get(f"/api/volumes/{good.id}/view.png", params={"size": 32}).status_code == 200
        report = app.state.store.startup_report
        assert sorted(e["id"] for e in report["set_aside"]) == sorted(bad)
        for e in report["set_aside"]:
            assert len(e["renamed"]) == 2 and all(".bad-" in n for n in e["renamed"]), e
            assert str(data) not in e["error"]
        errors = {e["id"]: e["error"] for e in report["set_aside"]}
        assert errors["1" * 24].startswith("ValueError: spacing: ") and "spacing" in errors["2" * 24]
        health = c.get("/api/health").json()
        assert len(health["startup"]["set_aside"]) == len(bad)
    names = _volume_files(data)
    aside = sorted(n for e in report["set_aside"] for n in e["renamed"])
    assert [n for n in names if not n.startswith((good.id, nan))] == aside
    # a second start finds nothing more to set aside, and the good volume is still there
    again = Store(Settings(data_dir=data, demo=False))
    assert again.load_persisted() == 1 and again.startup_report["set_aside"] == [] and again.get(nan) is not None
    assert _volume_files(data) == names
    again.close()


# ---------------------------------------------------------------------------- item 3: resource faults
def _ready_volume(c, seed, shading="false"):
    r = upload(c, f"v{seed}.npy", npy_bytes(_phantom(seed=seed) * (seed + 1)), quality="fast", shading=shading)
    assert r.status_code == 202, r.text
    return wait_status(c, r.json()["id"])["id"]


def _snapshot(data, vid):
    return (data / f"{vid}.fvr").read_bytes(), (data / f"{vid}.json").read_bytes()


def _raise_oserror(code):
    def fake(*args, **kwargs):
        raise OSError(code, os.strerror(code), "/srv/secret/data/x.fvr")

    return fake


@pytest.mark.parametrize("where", ["header", "memmap", "remap"])
@pytest.mark.parametrize("code", [errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.EAGAIN, errno.EIO])
def test_resource_faults_are_503_and_leave_the_volume_alone(api, monkeypatch, code, where):
    """An OSError opening a spectrum (the header's open, np.memmap's, or the descriptor-free
    remap) is a 503 with Retry-After naming the volume, never a path; the file and the record
    stay byte-identical and ready, and the next view renders."""
    import fvr_numba.spectrum as spectrum_mod
    from fvr_numba.service.store import mapping

    c, data, app = api
    store = app.state.store
    vid = _ready_volume(c, 1)
    store.spectra.pop(vid)  # not mapped yet: the next view opens the file
    before = _snapshot(data, vid)
    target = {"header": (spectrum_mod, "open"), "memmap": (spectrum_mod.np, "memmap"), "remap": (mapping.os, "open")}
    obj, name = target[where]
    monkeypatch.setattr(obj, name, _raise_oserror(code), raising=False)
    r = c.get(f"/api/volumes/{vid}/view.png", params={"size": 32})
    monkeypatch.undo()
    assert r.status_code == 503, (r.status_code, r.text)
    detail = r.json()["detail"]
    assert r.headers["retry-after"] == "2" and vid in detail and "try again" in detail
    assert errno.errorcode[code] in detail and "/srv" not in detail and "x.fvr" not in detail, detail
    assert _snapshot(data, vid) == before and store.get(vid).status == "ready"
    assert c.get(f"/api/volumes/{vid}").json()["status"] == "ready"
    assert not [p for p in data.iterdir() if ".corrupt-" in p.name]
    assert c.get(f"/api/volumes/{vid}/view.png", params={"size": 32}).status_code == 200


def test_corrupt_spectrum_is_quarantined_not_deleted(api):
    c, data, app = api
    store = app.state.store
    vid = _ready_volume(c, 2)
    store.spectra.pop(vid)
    path = data / f"{vid}.fvr"
    raw = bytearray(path.read_bytes())
    raw[len(raw) - 100] ^= 0xFF  # inside the last array: only its checksum can tell
    path.write_bytes(bytes(raw))
    r = c.get(f"/api/volumes/{vid}/view.png", params={"size": 32})
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "checksum" in detail and "unreadable" in detail and vid in detail and str(data) not in detail
    assert not path.exists()
    kept = [p for p in data.iterdir() if p.name.startswith(f"{vid}.fvr.corrupt-")]
    assert len(kept) == 1 and kept[0].read_bytes() == bytes(raw)  # set aside as it was
    on_disk = json.loads((data / f"{vid}.json").read_text())
    assert on_disk["status"] == "failed" and "checksum" in on_disk["error"]
    assert c.get(f"/api/volumes/{vid}/view.png").status_code == 409  # failed: nothing of it is served
    assert c.delete(f"/api/volumes/{vid}").status_code == 204
    assert not [p for p in data.iterdir() if p.name.startswith(vid)]  # deleting removes the quarantined file


def test_a_failed_record_write_leaves_the_old_state_on_disk(api, monkeypatch):
    """Condemning a spectrum writes the record first: when that write fails, nothing is renamed
    and the record on disk still describes the file beside it (a restart checks both again)."""
    c, data, app = api
    store = app.state.store
    vid = _ready_volume(c, 3)
    store.spectra.pop(vid)
    path = data / f"{vid}.fvr"
    raw = bytearray(path.read_bytes())
    raw[len(raw) - 100] ^= 0xFF
    path.write_bytes(bytes(raw))
    record = (data / f"{vid}.json").read_bytes()
    monkeypatch.setattr(store, "persist", _raise_oserror(errno.ENOSPC))
    r = c.get(f"/api/volumes/{vid}/view.png", params={"size": 32})
    monkeypatch.undo()
    assert r.status_code == 409 and store.get(vid).status == "failed"  # not served
    assert (data / f"{vid}.json").read_bytes() == record and path.read_bytes() == bytes(raw)
    assert not [p for p in data.iterdir() if ".corrupt-" in p.name]


def test_the_spectrum_cache_is_bounded_by_count(tmp_path):
    from fvr_numba.service.store import LRU, Record, Store

    lru = LRU(10**9, max_items=2)
    for k in range(4):
        lru.put(k, k, 1)
    assert len(lru) == 2 and lru.get(0) is None and lru.get(3) == 3
    store = Store(Settings(data_dir=tmp_path, demo=False, cache_count=2))
    try:
        ids = []
        for k in range(4):
            rec = Record(**_record_dict(f"{k + 10:024x}", status="preparing"))
            store.submit(rec, _phantom(seed=k), wait=True)
            assert rec.status == "ready", rec.error
            ids.append(rec.id)
            assert len(store.spectra) == min(k + 1, 2)
        for vid in ids:
            store.spectrum(vid)
            assert len(store.spectra) <= 2
    finally:
        store.close()


def test_mapped_spectra_hold_no_file_descriptor(tmp_path):
    """Each spectrum (with shading: two arrays) costs a descriptor per array with np.memmap; once
    mapped by the store it costs none, and renders the same."""
    import fvr_numba as fvr
    from fvr_numba.service.store import Record, Store, mapping

    if mapping.open_descriptors() is None:
        pytest.skip("no /proc/self/fd")
    assert not mapping.HOLDS_DESCRIPTORS
    store = Store(Settings(data_dir=tmp_path, demo=False))
    try:
        ids = []
        for k in range(6):
            rec = Record(**_record_dict(f"{k + 20:024x}", status="preparing", shading=True))
            store.submit(rec, _phantom(seed=k), wait=True)
            assert rec.status == "ready", rec.error
            ids.append(rec.id)
        for vid in ids:
            store.spectra.pop(vid)
        gc.collect()
        n0 = mapping.open_descriptors()
        specs = [store.spectrum(vid)[1] for vid in ids]
        n1 = mapping.open_descriptors()
        assert all(s.shading for s in specs)
        assert n1 - n0 <= 2, (n0, n1)  # np.memmap: 12 more
        maps = open("/proc/self/maps").read()
        assert all(f"{vid}.fvr" in maps for vid in ids)  # mapped all the same
        ref = fvr.render(
            fvr.Spectrum.load(tmp_path / f"{ids[0]}.fvr"), fvr.View(20, 10, 0), lights=[fvr.Light((1, 1, 1))]
        )
        img = fvr.render(specs[0], fvr.View(20, 10, 0), lights=[fvr.Light((1, 1, 1))])
        np.testing.assert_array_equal(img, ref)
        del specs, img
        for vid in ids:
            store.spectra.pop(vid)
        gc.collect()
        assert not any(f"{vid}.fvr" in open("/proc/self/maps").read() for vid in ids)  # unmapped when dropped
    finally:
        store.close()
