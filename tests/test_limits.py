"""Limits from the model: the memory budget, the voxel and upload limits derived from it, the
admission of uploads (413 from the header, 507 over the budget or the disk), the queue of
preparations within the budget, and the plain spectrum served before the gradient part."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba.service import memory
from fvr_numba.service.settings import Settings
from fvr_numba.testing.http import npy_bytes, upload, wait_status

MEMORY_MB = 150  # a budget a 100^3 volume at quality=high with shading (163 MB) does not fit


def _phantom(shape=(40, 44, 48), seed=0):
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    v = ((x / 0.7) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1).astype(np.float32) * 100
    v[(np.abs(x - 0.3) < 0.15) & (np.abs(y) < 0.2)] += 50 + seed
    return v + np.random.default_rng(seed).random(shape).astype(np.float32)


def _detail(r, status):
    assert r.status_code == status, (r.status_code, r.text[:400])
    return r.json()["detail"]


# ---------------------------------------------------------------------------- settings (no server)
def test_defaults_accept_a_clinical_ct_on_a_24_gb_machine(monkeypatch):
    monkeypatch.setattr(memory, "machine_memory_bytes", lambda: 24 * 10**9)
    s = Settings(demo=False)
    assert s.memory_mb == pytest.approx(0.75 * 24e9 / 2**20, abs=0.1)
    assert set(s.derived) == {"memory_mb", "max_voxels", "max_upload_mb"}
    for z in (400, 1000):  # 210 MB and 0.5 GB of int16
        need = memory.volume_need((z, 512, 512), "int16", quality="balanced", shading=True)
        assert z * 512 * 512 <= s.max_voxels and need.memory_bytes <= s.memory_bytes, (z, need.public())
    assert s.max_upload_mb >= 2048 and s.max_upload_bytes > 2 * 1000 * 512 * 512
    assert "memory budget" in s.source("max_voxels") and "FVR_MAX_VOXELS" in s.source("max_voxels")


def test_environment_overrides_and_derived_limits(monkeypatch):
    for k in ("FVR_MAX_VOXELS", "FVR_MAX_UPLOAD_MB"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("FVR_MEMORY_MB", str(MEMORY_MB))
    s = Settings.from_env(demo=False)
    assert s.memory_mb == MEMORY_MB and s.derived == ("max_voxels", "max_upload_mb")
    assert s.max_voxels == memory.derived_max_voxels(MEMORY_MB << 20) and s.max_upload_mb == 2048
    assert s.source("memory_mb") == "FVR_MEMORY_MB"
    monkeypatch.setenv("FVR_MAX_VOXELS", "1000")
    monkeypatch.setenv("FVR_MAX_UPLOAD_MB", "3")
    s = Settings.from_env(demo=False)
    assert (s.max_voxels, s.max_upload_mb, s.derived) == (1000, 3.0, ())
    # the derived limit grows with the budget, and what it admits fits
    limits = [memory.derived_max_voxels(mb << 20) for mb in (100, 1000, 4000)]
    assert limits == sorted(limits) and limits[0] > 500_000
    side = round(limits[1] ** (1 / 3))
    assert memory.volume_need((side,) * 3, "float32", quality="balanced", shading=True).memory_bytes <= 1000 << 20
    assert memory.machine_memory_bytes() > 1 << 28 and memory.default_memory_mb() > 0


def test_ledger_waits_times_out_and_is_cancelled():
    led = memory.MemoryLedger(100)
    a = led.reserve(70, "a")
    assert led.used == 70 and led.reserve(40, "b", timeout=0.05) is None
    flag = []
    assert led.reserve(40, "c", cancelled=lambda: flag.append(1) or len(flag) > 2) is None
    got = {}
    t = threading.Thread(target=lambda: got.update(tok=led.reserve(40, "d")))
    t.start()
    time.sleep(0.1)
    assert "tok" not in got  # waits for room
    led.release(a)
    t.join(5)
    assert got["tok"] is not None and led.used == 40
    assert led.snapshot()["held"] == [{"what": "d", "bytes": 40}]
    led.release(got["tok"])
    assert led.reserve(500, "more than the budget, alone") is not None  # capped at the budget


def test_header_is_enough(tmp_path):
    from fvr_numba import io as fio

    np.save(tmp_path / "v.npy", np.zeros((5, 6, 7), ">i2"))
    assert fio.read_header(tmp_path / "v.npy") == {"format": "npy", "shape": [5, 6, 7], "dtype": "int16", "voxels": 210}
    (tmp_path / "v.raw").write_bytes(b"\0" * 420)
    assert fio.read_header(tmp_path / "v.raw", shape="5,6,7", dtype="uint16")["shape"] == [5, 6, 7]
    assert fio.read_header(tmp_path / "v.raw") is None  # no layout given
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    assert fio.read_header(tmp_path / "bad.npy") is None  # the reader will say what is wrong


# ---------------------------------------------------------------------------- the store (no server)
def _record(k, v, shading=False, quality="fast"):
    from fvr_numba.service.store import Record

    return Record(
        id=f"{k:024x}",
        name=f"v{k}",
        shape=list(v.shape),
        dtype=str(v.dtype),
        format="npy",
        spacing=[1.0, 1.0, 1.0],
        quality=quality,
        shading=shading,
    )


def _until(pred, timeout=60):
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.02)


def test_preparations_wait_for_the_memory_reads_hold(tmp_path):
    """Memory held (by an upload being read) is accounted: the preparations wait, queued, their
    volumes parked on disk, and run one after the other once it is released."""
    from fvr_numba.service.store import Store

    store = Store(Settings(data_dir=tmp_path, demo=False, memory_mb=256))
    try:
        held = store.memory.reserve(store.memory.total, "an upload being read")
        recs = [_record(k, _phantom(seed=k)) for k in range(2)]
        for rec in recs:
            store.submit(rec, _phantom(seed=int(rec.id, 16)))
        time.sleep(0.3)
        pub = [store.public(r) for r in recs]
        assert [(p["status"], p["stage"], p["queue_position"]) for p in pub] == [
            ("preparing", "queued", 1),
            ("preparing", "queued", 2),
        ], pub
        assert pub[0]["estimate"]["memory_bytes"] > 0
        parked = sorted(p.name for p in store.tmp_dir.iterdir())
        assert len(parked) == 2 and all(n.startswith("park-") and n.endswith(".npy") for n in parked)
        assert [j["id"] for j in store.status()["queue"]] == [r.id for r in recs]
        store.memory.release(held)
        _until(lambda: all(r.status == "ready" for r in recs))
        store.wait_idle(60)  # the queue has drained
        assert all(store.public(r)["queue_position"] is None for r in recs)
        assert not list(store.tmp_dir.iterdir()) and store.memory.used == 0
        for rec in recs:
            spec = fvr.Spectrum.load(tmp_path / f"{rec.id}.fvr", verify=True)
            assert spec.info["volume_id"] == rec.id  # named for its volume in the header
    finally:
        store.close()


def test_refused_before_anything_is_stored(tmp_path, monkeypatch):
    import shutil

    from fvr_numba.service.errors import status_for
    from fvr_numba.service.store import DiskFull, InsufficientMemory, Store

    store = Store(Settings(data_dir=tmp_path, demo=False, memory_mb=MEMORY_MB))
    try:
        v = np.zeros((100, 100, 100), np.uint8)
        with pytest.raises(InsufficientMemory) as exc:
            store.submit(_record(1, v, shading=True, quality="high"), v)
        msg = str(exc.value)
        need = memory.volume_need(v.shape, v.dtype, quality="high", shading=True).memory_bytes
        assert status_for(exc.value) == 507 and need > MEMORY_MB << 20
        assert "100x100x100 uint8" in msg and f"needs {memory.gb(need)}" in msg
        assert "budget is 157.3 MB (FVR_MEMORY_MB)" in msg
        monkeypatch.setattr(shutil, "disk_usage", lambda p: type("U", (), {"free": 1000})())
        with pytest.raises(DiskFull, match="of disk in the data directory") as exc:
            store.submit(_record(2, v[:20]), v[:20])
        assert status_for(exc.value) == 507
        assert store.list() == [] and sorted(p.name for p in tmp_path.iterdir()) == [".lock", "tmp"]
    finally:
        store.close()


@pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
def test_plain_views_first_then_the_gradient_part(tmp_path, monkeypatch):
    """The plain spectrum is served first; lit views answer 409 with the gradient part's
    progress until it replaces the file; then the views' ETags change and lights render."""
    from fastapi.testclient import TestClient

    from fvr_numba.service.app import create_app

    app = create_app(Settings(data_dir=tmp_path, demo=False, memory_mb=256))
    with TestClient(app) as c:
        store = app.state.store
        v = _phantom()
        need = memory.volume_need(v.shape, v.dtype, quality="fast", shading=True)
        plain, full = need.parts["plain"]["peak_bytes"], need.parts["full"]["peak_bytes"]
        # what is left of the budget fits the plain part, not the gradient part: it waits
        held = store.memory.reserve(store.memory.total - plain - (full - plain) // 2, "test")
        r = upload(c, "p.npy", npy_bytes(v), quality="fast")
        assert r.status_code == 202, r.text
        vid = r.json()["id"]
        rec = wait_status(c, vid, parts=False)
        assert rec["parts"] == {"plain": True, "shading": False} and rec["shading"] is True
        assert rec["shading_progress"] == 0.0 and rec["queue_position"] == 1 and rec["progress"] == 1.0
        url = f"/api/volumes/{vid}/view.png"
        first = c.get(url, params={"size": 64, "azimuth": 20})
        assert first.status_code == 200
        d = _detail(c.get(url, params={"size": 64, "lights": "right", "ambient": 0.2}), 409)
        assert "shading spectrum is still being prepared (0 %)" in d and "without lights render" in d
        _detail(c.get(f"/api/volumes/{vid}/turntable.gif", params={"n": 2, "lights": "top"}), 409)
        assert c.get(url, params={"size": 64, "ambient": 0.3}).status_code == 200  # ambient needs no gradient
        assert c.get("/api/health").json()["preparation"]["queue"] == [{"id": vid, "part": "shading"}]
        store.memory.release(held)
        rec = wait_status(c, vid)
        assert rec["parts"] == {"plain": True, "shading": True} and rec["shading_progress"] == 1.0
        assert rec["shading_seconds"] > 0 and rec["prepare_seconds"] > 0
        again = c.get(url, params={"size": 64, "azimuth": 20}, headers={"If-None-Match": first.headers["etag"]})
        assert again.status_code == 200 and again.headers["etag"] != first.headers["etag"]  # a new spectrum
        lit = c.get(url, params={"size": 64, "lights": "right", "ambient": 0.2})
        assert lit.status_code == 200
        spec = fvr.Spectrum.load(tmp_path / f"{vid}.fvr", verify=True)
        assert spec.shading and spec.info["volume_id"] == vid
        assert json.loads((tmp_path / f"{vid}.json").read_text())["parts"] == {"plain": True, "shading": True}
        store.wait_idle(60)  # the job has finished (and removed the parked volume)
        assert not list((tmp_path / "tmp").iterdir())
        # an upload the data directory has no room for: 507 before a byte is stored
        from fvr_numba.service import upload as upload_mod

        monkeypatch.setattr(upload_mod.shutil, "disk_usage", lambda p: type("U", (), {"free": 1000})())
        d = _detail(upload(c, "q.npy", npy_bytes(_phantom(seed=5))), 507)
        assert "does not fit" in d and not list((tmp_path / "tmp").iterdir())


# ---------------------------------------------------------------------------- a live server with a small budget
@pytest.fixture(scope="module")
def small(live_server):
    return live_server("small", env={"FVR_MEMORY_MB": str(MEMORY_MB)}, demo=False)


def test_small_budget_refuses_queues_and_keeps_serving(small):
    with httpx.Client(base_url=small.url, timeout=120) as c:
        limits = c.get("/api/health").json()["limits"]
        assert limits["memory_mb"] == MEMORY_MB and limits["max_upload_mb"] == 2048
        assert limits["max_voxels"] == memory.derived_max_voxels(MEMORY_MB << 20)
        assert set(limits["derived"]) == {"max_voxels", "max_upload_mb"}
        ready = wait_status(c, upload(c, "a.npy", npy_bytes(_phantom(seed=1)), quality="fast").json()["id"])
        ref = c.get(f"/api/volumes/{ready['id']}/view.png", params={"size": 48, "lights": "top", "ambient": 0.1})
        assert ref.status_code == 200
        # over the voxel limit: refused from the header (a tiny body claiming 8 M voxels)
        head = npy_bytes(np.zeros((1, 1, 1), np.uint8)).replace(b"(1, 1, 1)", b"(200, 200, 200)")
        d = _detail(upload(c, "huge.npy", head), 413)
        assert f"limit of {limits['max_voxels']:,} voxels" in d and "memory budget" in d and "FVR_MAX_VOXELS" in d
        # under it, but over the budget at quality=high with shading: 507 naming the need and the budget
        d = _detail(upload(c, "high.npy", npy_bytes(np.zeros((100, 100, 100), np.uint8)), quality="high"), 507)
        need = memory.volume_need((100, 100, 100), "uint8", quality="high", shading=True).memory_bytes
        assert f"needs {memory.gb(need)}" in d and "the memory budget is 157.3 MB (FVR_MEMORY_MB)" in d, d
        assert [r["id"] for r in c.get("/api/volumes").json()] == [ready["id"]]
        # two uploads at once: both ready, one prepared after the other
        vols = [_phantom((64, 64, 64), seed=s) for s in (2, 3)]
        ids, seen = [None, None], []

        def send(i):
            with httpx.Client(base_url=small.url, timeout=120) as ci:
                ids[i] = upload(ci, f"b{i}.npy", npy_bytes(vols[i]), quality="fast").json()["id"]

        threads = [threading.Thread(target=send, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        while True:
            held = c.get("/api/health").json()["preparation"]["memory"]["held"]  # one snapshot
            seen.append([h["what"] for h in held if h["what"].startswith("preparing")])
            recs = [c.get(f"/api/volumes/{i}").json() for i in ids]
            if all(r["status"] == "ready" and r["parts"]["shading"] for r in recs):
                break
            assert len(seen) < 3000, recs
            time.sleep(0.01)
        assert max(len(s) for s in seen) <= 1, seen  # never two preparations at once
        # the volume ready before still renders, identically
        again = c.get(f"/api/volumes/{ready['id']}/view.png", params={"size": 48, "lights": "top", "ambient": 0.1})
        assert again.status_code == 200 and again.content == ref.content
        _until(lambda: c.get("/api/health").json()["preparation"]["memory"]["used_bytes"] == 0, 10)
    _until(lambda: not list((small.data_dir / "tmp").iterdir()), 10)  # parked volumes removed
