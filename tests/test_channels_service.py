"""Channel volumes over HTTP and on the command line (issue 22): uploads with materials=auto, a
labels field or basis; views with weights / channel / transfer / channels=all / kvp; refusals."""

from __future__ import annotations

import importlib.util
import io
import json

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import filters
from fvr_numba.testing.http import npy_bytes, upload, wait_status
from fvr_numba.testing.reference import db

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("channels", demo=False)


def _hu():
    hu = np.full((20, 22, 24), -1000, np.int16)
    hu[4:16, 5:17, 3:11] = 40
    hu[6:14, 7:15, 13:21] = 1100
    return hu


def _seg():
    s = np.zeros((20, 22, 24), np.uint8)
    s[4:16, 5:17, 3:11] = 2
    s[6:14, 7:15, 13:21] = 5
    return s


def _npy(resp):
    assert resp.status_code == 200, resp.text
    return np.load(io.BytesIO(resp.content), allow_pickle=False)


@pytest.fixture(scope="module")
def mat_id(client):
    r = upload(client, "ct.npy", npy_bytes(_hu()), units="hu", materials="auto")
    assert r.status_code == 202, r.text
    rec = wait_status(client, r.json()["id"])
    assert rec["channels"]["kind"] == "materials" and rec["channels"]["names"] == ["air", "soft", "bone"]
    assert rec["shading"] is False
    return rec["id"]


@pytest.fixture(scope="module")
def seg_id(client):
    files = {
        "file": ("v.npy", npy_bytes(np.ones((20, 22, 24), np.float32)), "application/octet-stream"),
        "labels": ("seg.npy", npy_bytes(_seg()), "application/octet-stream"),
    }
    r = client.post("/api/volumes", files=files)
    assert r.status_code == 202, r.text
    rec = wait_status(client, r.json()["id"])
    assert rec["channels"] == {"kind": "labels", "names": ["2", "5"], "label_mode": "mask", "values": [2, 5]}
    return rec["id"]


Q = {"size": 32}


def test_materials_views(client, mat_id):
    core = fvr.prepare(_hu(), units="hu", materials="auto")
    r = client.get(f"/api/volumes/{mat_id}/view.npy", params={**Q, "channels": "all"})
    imgs = _npy(r)
    assert imgs.shape == (3, 32, 32) and r.headers["x-fvr-channels"] == "air,soft,bone"
    assert r.headers["x-fvr-size"] == "32x32"
    ref = fvr.render(core, fvr.View(), 32, pixel_size=float(r.headers["x-fvr-pixel-size"]), channels=True)
    assert np.allclose(imgs, ref, atol=1e-4 * np.abs(ref).max())
    w = _npy(client.get(f"/api/volumes/{mat_id}/view.npy", params={**Q, "weights": "bone:1,soft:0.2"}))
    px = float(r.headers["x-fvr-pixel-size"])
    want = fvr.render(core, fvr.View(), 32, pixel_size=px, weights={"bone": 1, "soft": 0.2})
    assert np.allclose(w, want, atol=1e-5 * np.abs(w).max())
    # (the combination takes its own FFT tail, the channel images the widest of the channels')
    assert db(w, imgs[2] + 0.2 * imgs[1]) <= filters.BOUND_DB["balanced"]
    one = _npy(client.get(f"/api/volumes/{mat_id}/view.npy", params={**Q, "channel": "bone"}))
    want = fvr.render(core, fvr.View(), 32, pixel_size=px, weights={"bone": 1})
    assert np.allclose(one, want, atol=1e-5 * np.abs(one).max())
    assert db(one, imgs[2]) <= filters.BOUND_DB["balanced"]
    r1 = client.get(f"/api/volumes/{mat_id}/view.png", params={**Q, "weights": "bone:1"})
    r2 = client.get(f"/api/volumes/{mat_id}/view.png", params={**Q, "weights": "bone:2"})
    assert r1.status_code == r2.status_code == 200 and r1.headers["etag"] != r2.headers["etag"]
    again = client.get(f"/api/volumes/{mat_id}/view.png", params={**Q, "weights": "bone:1"})
    assert again.headers["etag"] == r1.headers["etag"] and "hit" in again.headers["server-timing"]


def test_materials_drr_kvp(client, mat_id):
    for extra in ("spekpy", "xraydb"):  # the server imports them: here only whether they are installed
        if importlib.util.find_spec(extra) is None:  # (importing spekpy here took 1.4 s of CPU)
            pytest.skip(f"{extra} is not installed")
    q = {**Q, "mode": "drr"}
    a = _npy(client.get(f"/api/volumes/{mat_id}/view.npy", params={**q, "kvp": 80}))
    b = _npy(client.get(f"/api/volumes/{mat_id}/view.npy", params={**q, "kvp": 140, "filtration": "al:2.5,cu:0.1"}))
    mono = _npy(client.get(f"/api/volumes/{mat_id}/view.npy", params={**q, "kev": 70}))
    assert a.shape == b.shape == mono.shape == (32, 32) and 0 < a.min() < 1 and a.max() <= 1
    assert b.min() > a.min()  # a harder beam passes more
    # (80 kV: the server has its tube spectrum and nodes already; a new beam costs it 1 s of spekpy)
    r = client.get(f"/api/volumes/{mat_id}/view.png", params={**q, "kvp": 80, "detector": "counting"})
    assert r.status_code == 200


def test_labels_views(client, seg_id):
    s = _seg()
    r = client.get(
        f"/api/volumes/{seg_id}/view.npy", params={"width": 24, "height": 22, "pixel_size": 1.0, "channels": "all"}
    )
    imgs = _npy(r)
    for i, k in enumerate((2, 5)):
        ref = (s == k).sum(axis=0).astype(np.float32)
        assert 10 * np.log10(((imgs[i] - ref) ** 2).sum() / (ref**2).sum()) < -40


@pytest.mark.parametrize(
    "params, word",
    [
        ({"weights": "femur:1"}, "weights: unknown channel 'femur'"),
        ({"weights": "bone"}, "weights must be key:value"),
        ({"channel": "bone", "weights": "soft:1"}, "weights or channel"),
        ({"transfer": "0:0,1:1"}, "transfer needs a volume prepared with basis"),
        ({"kvp": 120}, "kvp applies to DRRs"),
        ({"mode": "drr", "kvp": 900}, "kvp must be within spekpy's range"),
        ({"mode": "drr", "kvp": 120, "kev": 60}, "give kev or kvp, not both"),
        ({"mode": "drr", "mu_water": 0.02}, "mu_water"),
        ({"channels": "all"}, "view.npy"),
    ],
)
def test_bad_view_params(client, mat_id, params, word):
    r = client.get(f"/api/volumes/{mat_id}/view.png", params={**Q, **params})
    assert r.status_code == 422 and word in r.text, r.text


def test_bad_uploads(client):
    n = len(client.get("/api/volumes").json())
    r = upload(client, "v.npy", npy_bytes(_hu()), materials="auto")
    assert r.status_code == 422 and "units='hu'" in r.text
    files = {
        "file": ("v.npy", npy_bytes(np.ones((20, 22, 24), np.float32)), "application/octet-stream"),
        "labels": ("seg.npy", npy_bytes(_seg()[:, :-1]), "application/octet-stream"),
    }
    r = client.post("/api/volumes", files=files)
    assert r.status_code == 422 and "labels: shape" in r.text
    files["labels"] = ("seg.npy", npy_bytes(_seg().astype(np.float32)), "application/octet-stream")
    r = client.post("/api/volumes", files=files)
    assert r.status_code == 422 and "labels must hold integers" in r.text
    r = upload(client, "v.npy", npy_bytes(np.ones((20, 22, 24), np.float32)), basis="1,0,3")
    assert r.status_code == 422 and "basis: the knots must be strictly increasing" in r.text
    r = upload(client, "v.npy", npy_bytes(np.ones((20, 22, 24), np.float32)), label_mode="value")
    assert r.status_code == 422 and "label_mode" in r.text
    assert len(client.get("/api/volumes").json()) == n  # nothing registered, nothing prepared


def test_cli_channels(tmp_path, forked):
    def _fvr(*args):  # a fresh process forked from one that imported fvr_numba (testing.forked)
        return forked.run(["-m", "fvr_numba.cli", *args], timeout=600)

    ct = tmp_path / "ct.npy"
    np.save(ct, _hu())
    seg = tmp_path / "seg.npy"
    np.save(seg, _seg())
    out = tmp_path / "ch.npy"
    r = _fvr("render", str(ct), "-o", str(out), "--materials", "--all-channels", "--size", "32", "--json")
    assert r.returncode == 0, r.stderr
    imgs = np.load(out)
    assert imgs.shape == (3, 32, 32) and json.loads(r.stdout)["channels"] == ["air", "soft", "bone"]
    out2 = tmp_path / "w.npy"
    r = _fvr("render", str(ct), "-o", str(out2), "--labels", str(seg), "--weights", "2:1,5:1", "--size", "32")
    assert r.returncode == 0, r.stderr
    assert np.load(out2).shape == (32, 32)
    r = _fvr("render", str(ct), "-o", str(out2), "--basis", "4", "--transfer", "0:0,-5:1", "--size", "32")
    assert r.returncode != 0 and "transfer" in r.stderr
    r = _fvr("turntable", str(ct), "-o", str(tmp_path / "t.gif"), "--materials", "-n", "3", "--size", "32", "-q")
    assert r.returncode == 0 and (tmp_path / "t.gif").read_bytes()[:3] == b"GIF", r.stderr
    r = _fvr("turntable", str(ct), "-o", str(tmp_path / "t.gif"), "--materials", "--weights", "femur:1", "-n", "3")
    assert r.returncode != 0 and "--weights: unknown channel 'femur'" in r.stderr


def test_turntable_channels(client, mat_id):
    q = {**Q, "n": 3}
    a = client.get(f"/api/volumes/{mat_id}/turntable.gif", params={**q, "channel": "bone"})
    b = client.get(f"/api/volumes/{mat_id}/turntable.gif", params={**q, "channel": "soft"})
    assert a.status_code == b.status_code == 200 and a.content[:3] == b"GIF", a.text
    assert a.headers["etag"] != b.headers["etag"] and a.content != b.content
    r = client.get(f"/api/volumes/{mat_id}/turntable.gif", params={**q, "channels": "all"})
    assert r.status_code == 422 and "channels=all" in r.text
    r = client.get(f"/api/volumes/{mat_id}/turntable.gif", params={**q, "weights": "femur:1"})
    assert r.status_code == 422 and "unknown channel 'femur'" in r.text
    # a materials DRR film: kev (one energy) and, with the drr extra, a tube spectrum
    r = client.get(f"/api/volumes/{mat_id}/turntable.gif", params={**q, "mode": "drr", "kev": 70})
    assert r.status_code == 200, r.text
    if importlib.util.find_spec("spekpy") and importlib.util.find_spec("xraydb"):
        r = client.get(f"/api/volumes/{mat_id}/turntable.webp", params={**q, "mode": "drr", "kvp": 80})
        assert r.status_code == 200 and r.headers["content-type"] == "image/webp", r.text


def test_cli_demo_materials_is_in_hu():
    """``--materials`` on the demo loads it in Hounsfield units (as --drr does), for every command."""
    from fvr_numba import cli

    for argv in (["render", "demo", "-o", "x.npy"], ["turntable", "demo", "-o", "x.gif"]):
        args = cli.build_parser().parse_args(argv + ["--materials"])
        vol, _ = cli._load(args)
        assert float(vol.min()) <= -900.0, argv  # air in HU, not the scanner's raw numbers
