"""The HTTP service against a live uvicorn on 127.0.0.1 (a subprocess, as users run it)."""

import gzip
import io
import threading
import time

import httpx
import numpy as np
import pytest
from PIL import Image

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba import io as fio
from fvr_numba.testing.http import npy_bytes as _npy_bytes
from fvr_numba.testing.http import upload as _upload
from fvr_numba.testing.http import wait_status as _wait_ready

pytestmark = pytest.mark.timeout(600)

MAX_UPLOAD_MB = 6
MAX_VOXELS = 2_000_000


@pytest.fixture(scope="module")
def server(live_server):
    return live_server(
        "svc", env={"FVR_MAX_UPLOAD_MB": str(MAX_UPLOAD_MB), "FVR_MAX_VOXELS": str(MAX_VOXELS), "FVR_CACHE_MB": "64"}
    )


def _phantom(shape=(24, 28, 20), dtype=np.float32):
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    v = ((x / 0.7) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1).astype(np.float32) * 100
    v[(np.abs(x - 0.3) < 0.15) & (np.abs(y) < 0.2)] += 50  # an off-centre rod: views differ
    return v.astype(dtype)


def _png(resp):
    assert resp.status_code == 200, resp.text
    return np.asarray(Image.open(io.BytesIO(resp.content)))


def _data_files(server):
    return sorted(p.name for p in server.data_dir.iterdir() if p.is_file())


# ---------------------------------------------------------------------------- basics
def test_health_page_docs_and_headers(client):
    h = client.get("/api/health").json()
    assert h["status"] == "ok" and h["demo"] and h["limits"]["max_voxels"] == MAX_VOXELS
    page = client.get("/")
    assert page.status_code == 200 and "fvr-numba" in page.text
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "blob:" in csp
    assert page.headers["x-content-type-options"] == "nosniff"
    for asset in ("/static/app.js", "/static/style.css", "/static/favicon.svg"):
        assert client.get(asset).status_code == 200, asset
    docs = client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    assert "cdn." not in docs.text  # the page must work offline
    spec = client.get("/openapi.json").json()
    for path in ("/api/volumes", "/api/volumes/{vid}", "/api/volumes/{vid}/view.{fmt}"):
        assert path in spec["paths"], path


@pytest.fixture(scope="module")
def demo_spec():
    """The core's spectrum of the demo volume, as the service prepares it (prepared once)."""
    vol, meta = fio.load_demo()
    return fvr.prepare(vol, quality="balanced", shading=True, spacing=meta["spacing"])


def test_demo_view_matches_the_core(client, demo_spec):
    demo = client.get("/api/health").json()["demo"]
    rec = client.get(f"/api/volumes/{demo}").json()
    assert rec["status"] == "ready" and rec["source"] == "demo" and rec["shape"] == [93, 64, 64]
    got = _png(client.get(f"/api/volumes/{demo}/view.png", params={"azimuth": 0, "elevation": 0, "roll": 0}))
    assert rec["spacing"] == [1.5, 3.2, 3.2]
    spec = demo_spec
    img = fvr.render(spec, fvr.View(0, 0, 0))
    want, _ = imaging.to_uint8(img)
    assert got.shape == want.shape == tuple(rec["default_size"])
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 1


def test_view_npy_returns_the_line_integrals(client, demo_spec):
    """view.npy: the float32 line integrals the PNG is made from (value x mm), equal to the core's
    render of the same volume; display parameters do not touch them; previews and lit views too."""
    demo = client.get("/api/health").json()["demo"]
    spec = demo_spec
    r = client.get(f"/api/volumes/{demo}/view.npy", params={"azimuth": 30, "elevation": 10})
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    assert r.headers["content-disposition"].startswith("attachment;") and "x-fvr-window" not in r.headers
    got = np.load(io.BytesIO(r.content), allow_pickle=False)
    want = fvr.render(spec, fvr.View(30, 10, 0))
    assert got.dtype == np.float32 and got.shape == want.shape
    assert f"{got.shape[1]}x{got.shape[0]}" == r.headers["x-fvr-size"]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * float(np.abs(want).max()))
    # the PNG of the same view is this image windowed
    png = _png(client.get(f"/api/volumes/{demo}/view.png", params={"azimuth": 30, "elevation": 10}))
    assert np.abs(png.astype(int) - imaging.to_uint8(got)[0].astype(int)).max() <= 1
    same = client.get(
        f"/api/volumes/{demo}/view.npy",
        params={"azimuth": 30, "elevation": 10, "window": "0,1", "gamma": 2, "invert": "true", "mode": "xray"},
    )
    assert same.content == r.content
    prev = np.load(
        io.BytesIO(
            client.get(
                f"/api/volumes/{demo}/view.npy", params={"azimuth": 30, "elevation": 10, "preview": "true"}
            ).content
        )
    )
    assert prev.shape == ((want.shape[0] + 1) // 2, (want.shape[1] + 1) // 2)
    lit = np.load(
        io.BytesIO(
            client.get(
                f"/api/volumes/{demo}/view.npy", params={"azimuth": 30, "lights": "right:ff8080", "ambient": 0.2}
            ).content
        )
    )
    assert lit.dtype == np.float32 and lit.shape == want.shape + (3,)


def test_voxel_units_view_is_the_sum_along_z(client):
    """View(0,0,0) in voxel units at size (ny, nx) is volume.sum(axis=0) (projection-slice)."""
    v = _phantom()
    r = _upload(client, "sum.npy", _npy_bytes(v), quality="balanced", shading="false")
    vid = _wait_ready(client, r.json()["id"])["id"]
    nz, ny, nx = v.shape
    direct = v.astype(np.float64).sum(axis=0)
    lo, hi = float(direct.min()), float(direct.max())
    got = _png(
        client.get(
            f"/api/volumes/{vid}/view.png",
            params={
                "width": nx,
                "height": ny,
                "zoom": fvr.default_size(v.shape)[0] / min(ny, nx),
                "window": f"{lo},{hi}",
            },
        )
    )
    want, _ = imaging.to_uint8(direct, window=(lo, hi))
    assert got.shape == (ny, nx)
    assert np.corrcoef(got.ravel(), want.ravel())[0, 1] > 0.98


# ---------------------------------------------------------------------------- formats
def _format_payloads(tmp_path):
    v = _phantom(dtype=np.int16)
    nz, ny, nx = v.shape
    out = {"npy": ("p.npy", _npy_bytes(v), {})}
    bio = io.BytesIO()
    np.savez_compressed(bio, other=np.zeros(3), vol=v)
    out["npz"] = ("p.npz", bio.getvalue(), {"array": "vol"})
    hdr = f"NRRD0004\ntype: short\ndimension: 3\nsizes: {nx} {ny} {nz}\nendian: little\nencoding: gzip\nspacings: 1 1 1\n\n"
    out["nrrd"] = ("p.nrrd", hdr.encode() + gzip.compress(v.astype("<i2").tobytes()), {})
    out["raw"] = (
        "p.raw",
        v.astype(">i2").tobytes(),
        {"shape": f"{nz},{ny},{nx}", "dtype": "int16", "byteorder": "big"},
    )
    nib = pytest.importorskip("nibabel")
    # voxels in the readers' LPS order: i to the left, j posterior (NIfTI's world is RAS)
    nib.save(nib.Nifti1Image(v.transpose(2, 1, 0).copy(), np.diag([-1.0, -1.0, 1.0, 1.0])), tmp_path / "p.nii.gz")
    out["nii.gz"] = ("p.nii.gz", (tmp_path / "p.nii.gz").read_bytes(), {})
    mrcfile = pytest.importorskip("mrcfile")
    with mrcfile.new(tmp_path / "p.mrc") as m:
        m.set_data(v)
    out["mrc"] = ("p.mrc", (tmp_path / "p.mrc").read_bytes(), {})
    return v, out


def test_upload_every_format_and_view(client, tmp_path):
    v, payloads = _format_payloads(tmp_path)
    ids = {}
    for fmt, (name, data, params) in payloads.items():
        r = _upload(client, name, data, quality="fast", **params)
        assert r.status_code == 202, (fmt, r.text)
        body = r.json()
        for key in ("id", "shape", "dtype", "status", "progress", "error"):
            assert key in body
        assert body["shape"] == list(v.shape), fmt
        assert body["status"] in ("preparing", "ready")
        ids[fmt] = body["id"]
    images = {}
    for fmt, vid in ids.items():
        rec = _wait_ready(client, vid)
        assert rec["format"] == fmt and rec["dtype"] == "int16"
        # what prepare chose is in the record (the storage and the filter, with their predictions;
        # the marks)
        pr = rec["prepared"]
        fc, st = pr["filter_choice"], pr["storage"]
        assert fc["bound_db"] == st["bound_db"] == -25.0 and isinstance(fc["upgraded"], bool), fmt
        assert fc["filter"].startswith("kaiser-bessel") and st["stored"] in ("float16", "float32"), fmt
        assert pr["filter"] == fc["filter"] and isinstance(pr["marks"]["computed"], bool), fmt
        images[fmt] = _png(client.get(f"/api/volumes/{vid}/view.png", params={"azimuth": 30, "elevation": 10}))
    ref = images["npy"]
    for fmt, img in images.items():  # the same voxels give the same picture whatever the container
        assert img.shape == ref.shape and np.abs(img.astype(int) - ref.astype(int)).max() <= 1, fmt
    listed = {r["id"] for r in client.get("/api/volumes").json()}
    assert set(ids.values()) <= listed


def test_record_shows_the_filter_upgrade(client):
    """Corner content makes fast take its stronger filter; the volume's record says so."""
    from fvr_numba.testing import phantoms

    vol = phantoms.corner_content((26, 24, 28), seed=1).astype(np.float32)
    rec = _wait_ready(client, _upload(client, "c.npy", _npy_bytes(vol), quality="fast").json()["id"])
    fc = rec["prepared"]["filter_choice"]
    assert fc["upgraded"] is True and fc["predicted_db"] > fc["bound_db"] == -25.0
    assert fc["filter"] == fvr.prepare(vol, quality="fast").filter.name
    got = client.get(f"/api/volumes/{rec['id']}").json()
    assert got["prepared"] == rec["prepared"]


def test_upload_slice_stacks(client, tmp_path):
    """Slice stacks as people publish them: a .tar.gz of raw big-endian slices and an atlas
    PNG (the service asks for their layout, then reads them), a .zip of 16-bit PNGs and a
    multi-page TIFF all give the picture of the same voxels uploaded as .npy."""
    import tarfile
    import zipfile

    v = _phantom(dtype=np.uint16)
    nz, ny, nx = v.shape
    tgz = io.BytesIO()
    with tarfile.open(fileobj=tgz, mode="w:gz") as tf:
        for k in range(nz):
            data = v[k].astype(">u2").tobytes()
            ti = tarfile.TarInfo(f"ct/ct.{k + 1}")  # unpadded numbers: natural order
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    r = _upload(client, "ct.tar.gz", tgz.getvalue(), quality="fast")
    assert r.status_code == 400 and "raw slices need shape" in r.json()["detail"]
    zbio = io.BytesIO()
    with zipfile.ZipFile(zbio, "w") as zf:
        for k in range(nz):
            b = io.BytesIO()
            Image.fromarray(v[k]).save(b, format="PNG")
            zf.writestr(f"slices/img{k:02d}.png", b.getvalue())
    pages = [Image.fromarray(s) for s in v]
    tif = io.BytesIO()
    pages[0].save(tif, format="TIFF", save_all=True, append_images=pages[1:])
    atlas = np.zeros((ny * 4, nx * 6), np.uint16)  # 24 tiles, row by row
    for k in range(nz):
        r, c = divmod(k, 6)
        atlas[r * ny : (r + 1) * ny, c * nx : (c + 1) * nx] = v[k]
    apng = io.BytesIO()
    Image.fromarray(atlas).save(apng, format="PNG")
    r = _upload(client, "atlas.png", apng.getvalue(), quality="fast")
    assert r.status_code == 400 and "atlas needs shape" in r.json()["detail"]
    ups = {
        "npy": ("p.npy", _npy_bytes(v), {}),
        "atlas": ("atlas.png", apng.getvalue(), {"shape": f"{nz},{ny},{nx}"}),
        "raw slices": (
            "ct.tar.gz",
            tgz.getvalue(),
            {"shape": f"{nz},{ny},{nx}", "dtype": "uint16", "byteorder": "big"},
        ),
        "png zip": ("slices.zip", zbio.getvalue(), {}),
        "tiff": ("pages.tif", tif.getvalue(), {}),
    }
    images = {}
    for what, (name, data, params) in ups.items():
        r = _upload(client, name, data, quality="fast", **params)
        assert r.status_code == 202, (what, r.text)
        rec = _wait_ready(client, r.json()["id"])
        assert rec["shape"] == [nz, ny, nx] and rec["dtype"] == "uint16", what
        images[what] = _png(client.get(f"/api/volumes/{rec['id']}/view.png", params={"azimuth": 30, "elevation": 10}))
    for what, img in images.items():
        assert np.array_equal(img, images["npy"]), what


def test_reoriented_files_render_the_same_picture(client, tmp_path):
    """One chiral object (LPS voxel order) stored three ways -- as is (.npy), in the usual RAS
    order of a NIfTI whose affine says so, and axis-swapped and flipped in a NRRD whose space
    directions say so -- gives one picture: the service never shows a mirror image; the record
    says what the reader did."""
    nib = pytest.importorskip("nibabel")
    v = _phantom(dtype=np.int16)
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in v.shape], indexing="ij")
    v[(x + 0.2) ** 2 + (y + 0.3) ** 2 + (z - 0.4) ** 2 < 0.05] += 70  # no mirror symmetry left
    xyz = v.transpose(2, 1, 0)
    nii = nib.Nifti1Image(np.ascontiguousarray(xyz[::-1, ::-1]), np.eye(4))  # RAS: i right, j anterior
    nib.save(nii, tmp_path / "ras.nii")
    stored = np.ascontiguousarray(v[::-1].transpose(1, 0, 2))  # axes (y, z, x), z reversed
    ny, nz, nx = stored.shape
    hdr = (
        f"NRRD0005\ntype: short\ndimension: 3\nsizes: {nx} {nz} {ny}\nendian: little\nencoding: raw\n"
        "space: left-posterior-superior\nspace directions: (1,0,0) (0,0,-1) (0,1,0)\n\n"
    ).encode()
    payloads = {
        "npy": ("c.npy", _npy_bytes(v)),
        "nii": ("ras.nii", (tmp_path / "ras.nii").read_bytes()),
        "nrrd": ("c.nrrd", hdr + stored.astype("<i2").tobytes()),
    }
    images, recs = {}, {}
    for fmt, (name, data) in payloads.items():
        r = _upload(client, name, data, quality="fast")
        assert r.status_code == 202, (fmt, r.text)
        recs[fmt] = _wait_ready(client, r.json()["id"])
        images[fmt] = _png(
            client.get(f"/api/volumes/{recs[fmt]['id']}/view.png", params={"azimuth": 35, "elevation": 20, "roll": 10})
        )
    assert recs["npy"]["reoriented"] == "" and recs["nii"]["reoriented"] == "flipped x, y"
    assert "flipped" in recs["nrrd"]["reoriented"] and "->" in recs["nrrd"]["reoriented"]
    for fmt in ("nii", "nrrd"):
        assert recs[fmt]["shape"] == list(v.shape)
        assert np.abs(images[fmt].astype(int) - images["npy"].astype(int)).max() <= 1, fmt
    # ... and a mirror image would have been caught: the x-flipped voxels look different
    r = _upload(client, "mirror.npy", _npy_bytes(np.ascontiguousarray(v[:, :, ::-1])), quality="fast")
    mirrored = _png(
        client.get(
            f"/api/volumes/{_wait_ready(client, r.json()['id'])['id']}/view.png",
            params={"azimuth": 35, "elevation": 20, "roll": 10},
        )
    )
    assert np.abs(mirrored.astype(int) - images["npy"].astype(int)).max() > 20


def test_same_upload_same_id_at_once(client):
    data = _npy_bytes(_phantom())
    a = _upload(client, "same.npy", data, quality="fast")
    assert a.status_code == 202
    _wait_ready(client, a.json()["id"])
    t0 = time.perf_counter()
    b = _upload(client, "renamed.npy", data, quality="fast")
    assert b.status_code == 202 and b.json()["id"] == a.json()["id"] and b.json()["status"] == "ready"
    assert time.perf_counter() - t0 < 2.0
    c = _upload(client, "same.npy", data, quality="fast", shading="false")
    assert c.json()["id"] != a.json()["id"]  # settings are part of the id
    _wait_ready(client, c.json()["id"])
    raw = client.post(
        "/api/volumes",
        params={"quality": "fast", "filename": "same.npy"},
        content=data,
        headers={"content-type": "application/octet-stream"},
    )
    assert raw.status_code == 202 and raw.json()["id"] == a.json()["id"]


# ---------------------------------------------------------------------------- views
@pytest.fixture(scope="module")
def vid(client):
    r = _upload(client, "phantom.npy", _npy_bytes(_phantom()), quality="fast")
    assert r.status_code == 202
    return _wait_ready(client, r.json()["id"])["id"]


def test_view_clip(client, vid):
    """clip=true: the pixels outside the volume's outline are black, the others unchanged."""
    params = {"azimuth": 40, "elevation": 25, "roll": 5, "size": 96, "window": "0,3000"}
    plain = client.get(f"/api/volumes/{vid}/view.png", params=params)
    clipped = client.get(f"/api/volumes/{vid}/view.png", params=dict(params, clip="true"))
    assert clipped.headers["etag"] != plain.headers["etag"]
    a, b = _png(plain), _png(clipped)
    pixel = float(clipped.headers["x-fvr-pixel-size"])
    spec = fvr.prepare(_phantom(), quality="fast")  # the same shape: the same outline
    m = fvr.footprint_mask(spec, fvr.View(40, 25, 5), (96, 96), pixel_size=pixel)
    assert 0.2 < m.mean() < 0.9
    assert (b[~m] == 0).all() and np.array_equal(b[m], a[m])


def test_view_formats_sizes_and_preview(client, vid):
    url = f"/api/volumes/{vid}/view"
    a = _png(client.get(url + ".png", params={"size": 96}))
    assert a.shape == (96, 96) and a.dtype == np.uint8 and a.max() > 200
    b = client.get(url + ".png", params={"width": 80, "height": 48})
    assert _png(b).shape == (48, 80)
    p = client.get(url + ".jpg", params={"size": 96, "preview": "true"})
    assert p.headers["content-type"] == "image/jpeg"
    assert Image.open(io.BytesIO(p.content)).size == (48, 48)
    w = client.get(url + ".webp", params={"size": 64})
    assert w.headers["content-type"] == "image/webp" and Image.open(io.BytesIO(w.content)).size == (64, 64)
    turned = _png(client.get(url + ".png", params={"size": 96, "azimuth": 90}))
    assert np.abs(turned.astype(int) - a.astype(int)).mean() > 3  # the view moved
    assert "render;dur=" in b.headers["server-timing"]
    lo, hi = map(float, b.headers["x-fvr-window"].split(","))
    assert lo < hi


def test_lit_xray_window_and_depth_cue(client, vid):
    url = f"/api/volumes/{vid}/view.png"
    lit = _png(client.get(url, params={"size": 64, "lights": "right:ff3333,top:33ff33", "ambient": 0.2}))
    assert lit.shape == (64, 64, 3)
    amb = _png(client.get(url, params={"size": 64, "ambient": 0.5}))
    assert amb.shape == (64, 64, 3)
    xr = _png(client.get(url, params={"size": 64, "mode": "xray"}))
    assert xr[0, 0] > 200 and xr[32, 32] < xr[0, 0]  # background transmits, the object attenuates
    inv = _png(client.get(url, params={"size": 64, "mode": "xray", "invert": "true"}))
    assert inv[0, 0] < 50
    win = _png(client.get(url, params={"size": 64, "window": "0,100", "gamma": 2}))
    assert win.shape == (64, 64)
    dc = _png(client.get(url, params={"size": 64, "depth_cue": 0.8}))
    assert dc.shape == (64, 64)


def test_etag_round_trip(client, vid):
    url = f"/api/volumes/{vid}/view.png"
    params = {"size": 64, "azimuth": 12.5}
    a = client.get(url, params=params)
    etag = a.headers["etag"]
    assert a.status_code == 200 and etag.startswith('"')
    b = client.get(url, params=params, headers={"If-None-Match": etag})
    assert b.status_code == 304 and b.headers["etag"] == etag and not b.content
    c = client.get(url, params=params)
    assert c.content == a.content and c.headers["etag"] == etag
    d = client.get(url, params={"size": 64, "azimuth": 13})
    assert d.headers["etag"] != etag


def test_concurrent_views_are_safe(client, vid, server):
    results, errors = {}, []
    start = threading.Barrier(12)

    def worker(i):
        try:
            start.wait(30)  # the twelve requests leave together, each on its own connection of the pool
            r = pool.get(f"/api/volumes/{vid}/view.png", params={"size": 80, "azimuth": 7 * (i % 4), "elevation": 3.3})
            results[i] = (r.status_code, r.content)
        except Exception as exc:  # pragma: no cover
            errors.append(exc)

    # one client shared by the threads (a client per thread built twelve SSL contexts: 0.5 s of CPU)
    pool = httpx.Client(base_url=server.url, timeout=60, limits=httpx.Limits(max_connections=12))
    threads = [threading.Thread(target=worker, args=(i,)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    pool.close()
    assert not errors and len(results) == 12
    assert all(code == 200 for code, _ in results.values())
    for i in range(4, 12):
        assert results[i][1] == results[i % 4][1]
    assert server.alive()


# ---------------------------------------------------------------------------- errors
def _detail(r, status):
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert isinstance(body.get("detail"), str) and body["detail"], body
    assert "Traceback" not in r.text
    return body["detail"]


def test_view_parameter_errors(client, vid):
    url = f"/api/volumes/{vid}/view.png"
    bad = [
        {"azimuth": "nan"},
        {"elevation": "inf"},
        {"roll": "abc"},
        {"size": 0},
        {"size": 100000},
        {"width": 5},
        {"depth_cue": 2},
        {"ambient": -1},
        {"gamma": 0},
        {"lights": ",".join(["right:ffffff"] * 9)},
        {"lights": "right:ggg"},
        {"lights": "up:12345"},
        {"lights": "nowhere"},
        {"window": "5,1"},
        {"window": "x"},
        {"mode": "mip"},
        {"preview": "maybe"},
        {"zoom": 0},
        {"k": -1},
    ]
    for params in bad:
        _detail(client.get(url, params=params), 422)
    _detail(client.get(f"/api/volumes/{vid}/view.gif"), 422)


def test_id_errors(client):
    for vid in ("not-an-id", "../../etc/passwd", "ABCDEF0123456789abcdef01", "0" * 25):
        r = client.get(f"/api/volumes/{vid}")
        assert r.status_code in (404, 422), vid
        assert "detail" in r.json()
    _detail(client.get("/api/volumes/" + "0" * 24), 404)
    _detail(client.get("/api/volumes/" + "0" * 24 + "/view.png"), 404)
    _detail(client.delete("/api/volumes/" + "0" * 24), 404)


def test_lights_need_shading(client):
    r = _upload(client, "flat.npy", _npy_bytes(_phantom() + 1), quality="fast", shading="false")
    vid = _wait_ready(client, r.json()["id"])["id"]
    d = _detail(client.get(f"/api/volumes/{vid}/view.png", params={"lights": "right"}), 422)
    assert "shading" in d
    assert client.get(f"/api/volumes/{vid}/view.png", params={"ambient": 0.3}).status_code == 200


def test_409_while_preparing(client):
    v = (np.random.default_rng(1).random((100, 110, 120)) * 255).astype(np.uint8)  # 1.3 M voxels, 'high'
    r = _upload(client, "slow.npy", _npy_bytes(v), quality="high", shading="true")
    assert r.status_code == 202
    vid = r.json()["id"]
    assert r.json()["status"] == "preparing"
    v1 = client.get(f"/api/volumes/{vid}/view.png")
    assert v1.status_code == 409 and "preparing" in v1.json()["detail"]
    seen = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        rec = client.get(f"/api/volumes/{vid}").json()
        seen.append(rec["progress"])
        if rec["status"] != "preparing":
            break
        time.sleep(0.05)
    assert rec["status"] == "ready" and seen[-1] == 1.0
    assert any(0.1 < p < 1.0 for p in seen), seen  # progress was reported in between
    assert all(a <= b + 1e-9 for a, b in zip(seen, seen[1:]))  # progress only grows
    assert client.get(f"/api/volumes/{vid}/view.png", params={"size": 32}).status_code == 200
    assert client.delete(f"/api/volumes/{vid}").status_code == 204


def test_upload_errors_store_nothing(client, server, tmp_path):
    before_files = _data_files(server)
    before_ids = {r["id"] for r in client.get("/api/volumes").json()}
    v = _phantom()
    good = _npy_bytes(v)
    obj = io.BytesIO()
    np.save(obj, np.empty((2, 2, 2), dtype=object), allow_pickle=True)
    huge_hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(huge_hdr, {"descr": "<f4", "fortran_order": False, "shape": (200, 200, 200)})
    lie_hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(lie_hdr, {"descr": "<u1", "fortran_order": False, "shape": (100, 100, 100)})
    bomb_hdr = b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 32 32 32\nencoding: gzip\n\n"
    nib = pytest.importorskip("nibabel")
    nib.save(nib.Nifti1Image(v, np.eye(4)), tmp_path / "a.nii")
    nii = (tmp_path / "a.nii").read_bytes()
    cases = [
        ("trunc.npy", good[: len(good) // 3], {}, 400, "truncated"),
        ("pickle.npy", obj.getvalue(), {}, 400, "pickle"),
        ("flat.npy", _npy_bytes(np.zeros((8, 8), np.float32)), {}, 400, "3D"),
        ("four.npy", _npy_bytes(np.zeros((2, 3, 4, 5), np.float32)), {}, 400, "3D"),
        ("empty.npy", _npy_bytes(np.zeros((0, 3, 3), np.float32)), {}, 400, ""),
        ("complex.npy", _npy_bytes(np.zeros((3, 3, 3), np.complex64)), {}, 400, "complex"),
        ("nan.npy", _npy_bytes(np.full((3, 3, 3), np.nan, np.float32)), {}, 400, "NaN"),
        ("inf.npy", _npy_bytes(np.full((3, 3, 3), np.inf, np.float32)), {}, 400, "Inf"),
        ("huge.npy", huge_hdr.getvalue() + b"\0" * 64, {}, 413, "voxels"),
        ("lie.npy", lie_hdr.getvalue() + b"\0" * 64, {}, 400, "truncated"),
        ("bad.npz", b"PK\x03\x04" + b"\0" * 100, {}, 400, ""),
        ("bad.nrrd", b"NRRD0004\ntype: short\n", {}, 400, ""),
        ("bomb.nrrd", bomb_hdr + gzip.compress(b"\0" * (32 << 20), compresslevel=1), {}, 400, "bomb"),
        ("trunc.nii", nii[:600], {}, 400, "truncated"),
        ("bomb.nii.gz", gzip.compress(nii + b"\0" * (32 << 20), compresslevel=1), {}, 400, "bomb"),
        ("size.raw", b"\0" * 1000, {"shape": "10,10,10", "dtype": "uint16"}, 400, "exactly"),
        ("noshape.raw", b"\0" * 1000, {}, 422, "shape"),
        ("shape.raw", b"\0" * 1000, {"shape": "0,10,10"}, 422, "shape"),
        ("shape2.raw", b"\0" * 1000, {"shape": "-5,10,10"}, 422, "shape"),
        ("shape3.raw", b"\0" * 1000, {"shape": "99999,99999,99999", "dtype": "uint8"}, 413, "voxels"),
        ("notes.txt", b"just some text, not a volume" * 10, {}, 415, "unsupported"),
        ("empty.npy", b"", {}, 400, "empty"),
        ("good.npy", good, {"quality": "ultra"}, 422, ""),
        ("good.npy", good, {"spacing": "1,nan,1"}, 422, ""),
    ]
    for name, data, params, status, match in cases:
        d = _detail(_upload(client, name, data, **params), status)
        assert match.lower() in d.lower(), (name, d)
    # wrong content type, missing field
    _detail(client.post("/api/volumes", content=b"hello", headers={"content-type": "text/plain"}), 415)
    _detail(client.post("/api/volumes", files={"other": ("a.npy", good)}), 422)
    broken = client.post(
        "/api/volumes", content=b"--x\r\nbroken", headers={"content-type": "multipart/form-data; boundary=x"}
    )
    _detail(broken, broken.status_code if broken.status_code in (400, 422) else 400)
    # hostile file names are never paths: the upload is stored by content hash only
    _detail(_upload(client, "y" * 9000 + ".npy", good), 400)  # over the multipart header limit
    for name in ("../../../../tmp/evil.npy", "a\x00b.npy", "..\\..\\win.npy", "x" * 1000 + ".npy"):
        r = _upload(client, name, _npy_bytes(v + len(name)), quality="fast")
        assert r.status_code == 202, r.text
        rec = _wait_ready(client, r.json()["id"])
        assert "/" not in rec["name"] and "\x00" not in rec["name"] and len(rec["name"]) <= 100
        assert client.delete(f"/api/volumes/{rec['id']}").status_code == 204
    assert _data_files(server) == before_files
    assert {r["id"] for r in client.get("/api/volumes").json()} == before_ids
    assert not list((server.data_dir / "tmp").iterdir())
    assert server.alive() and client.get("/api/health").status_code == 200


def test_upload_limit_enforced_while_streaming(client, server):
    limit = MAX_UPLOAD_MB << 20
    # a declared Content-Length over the limit is refused before reading the body
    big = b"\0" * (limit + (1 << 20))
    _detail(_upload(client, "big.npy", big), 413)

    # a chunked upload with no length, over a raw socket: the 413 arrives once the limit is
    # passed, while we are still sending (the server does not wait for the end of the body)
    import select
    import socket

    sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    sock.sendall(
        b"POST /api/volumes HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
        b"Content-Type: multipart/form-data; boundary=B\r\n\r\n"
    )

    def chunk(data):
        sock.sendall(b"%x\r\n" % len(data) + data + b"\r\n")

    chunk(b'--B\r\nContent-Disposition: form-data; name="file"; filename="s.npy"\r\n\r\n')
    sent, answer = 0, b""
    try:
        while sent < 4 * limit:
            chunk(b"\0" * (256 << 10))
            sent += 256 << 10
            # past the limit, a moment for the answer after each piece (on a loaded machine the
            # server read the limit while we had handed the kernel 5 MiB more: a flake)
            if select.select([sock], [], [], 0.05 if sent > limit else 0)[0]:
                answer = sock.recv(65536)
                break
        if not answer:
            sock.settimeout(10)
            answer = sock.recv(65536)
    except (BrokenPipeError, ConnectionResetError):
        pass  # the server answered and closed while we were sending; read what it said
    try:  # the body may come in a later segment: read until the server closes or 2 s pass
        sock.settimeout(2)
        while b"limit" not in answer:
            more = sock.recv(65536)
            if not more:
                break
            answer += more
    except OSError:
        pass
    finally:
        sock.close()
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b"limit" in answer, answer[:400]
    assert sent < limit + (4 << 20), sent
    assert not list((server.data_dir / "tmp").iterdir()), list((server.data_dir / "tmp").iterdir())
    assert client.get("/api/health").status_code == 200


def test_too_many_voxels_is_413(client):
    v = np.zeros((130, 130, 130), np.uint8)  # 2.2 M voxels > FVR_MAX_VOXELS, 2.2 MB < upload limit
    d = _detail(_upload(client, "many.npy", _npy_bytes(v)), 413)
    assert "voxels" in d


def test_delete(client, server):
    r = _upload(client, "del.npy", _npy_bytes(_phantom() * 2), quality="fast")
    vid = _wait_ready(client, r.json()["id"])["id"]
    assert f"{vid}.fvr" in _data_files(server)
    assert client.delete(f"/api/volumes/{vid}").status_code == 204
    _detail(client.get(f"/api/volumes/{vid}"), 404)
    _detail(client.get(f"/api/volumes/{vid}/view.png"), 404)
    assert f"{vid}.fvr" not in _data_files(server) and f"{vid}.json" not in _data_files(server)


# ---------------------------------------------------------------------------- restart (last: it replaces the server)
def test_restart_keeps_volumes_and_token_guards_writes(server, client, vid):
    before = {r["id"]: r for r in client.get("/api/volumes").json()}
    ref = client.get(f"/api/volumes/{vid}/view.png", params={"size": 72, "azimuth": 40}).content
    server.stop()
    server.extra_env["FVR_TOKEN"] = "s3cret-token"
    t0 = time.monotonic()
    server.start()
    restart = time.monotonic() - t0
    with httpx.Client(base_url=server.url, timeout=60) as c:
        after = {r["id"]: r for r in c.get("/api/volumes").json()}
        assert set(after) == set(before)
        for k, rec in after.items():
            assert rec["status"] == "ready"
            assert rec["prepare_seconds"] == before[k]["prepare_seconds"]  # not recomputed
        again = c.get(f"/api/volumes/{vid}/view.png", params={"size": 72, "azimuth": 40})
        assert again.status_code == 200 and again.content == ref
        # the token guards POST and DELETE, not reads
        data = _npy_bytes(_phantom() * 3)
        _detail(_upload(c, "t.npy", data, quality="fast"), 401)
        _detail(
            c.post(
                "/api/volumes",
                params={"quality": "fast"},
                files={"file": ("t.npy", data)},
                headers={"Authorization": "Bearer wrong"},
            ),
            401,
        )
        _detail(c.delete(f"/api/volumes/{vid}"), 401)
        ok = c.post(
            "/api/volumes",
            params={"quality": "fast"},
            files={"file": ("t.npy", data)},
            headers={"Authorization": "Bearer s3cret-token"},
        )
        assert ok.status_code == 202
        assert c.delete(f"/api/volumes/{vid}", headers={"Authorization": "Bearer s3cret-token"}).status_code == 204
    assert restart < 120


# ---------------------------------------------------------------------------- store units (no server)
def test_lru_is_bounded_by_bytes():
    from fvr_numba.service.store import LRU

    lru = LRU(100)
    for k in range(5):
        lru.put(k, str(k), 30)
    assert len(lru) == 3 and lru.bytes == 90 and lru.get(0) is None and lru.get(4) == "4"
    lru.get(2)  # touched: survives the next eviction
    lru.put("big", "x", 50)
    assert lru.get(2) == "2" and lru.get(3) is None and lru.bytes <= 100
    lru.drop_where(lambda k: k == "big")
    assert lru.get("big") is None


def test_settings_from_env(monkeypatch, tmp_path):
    from fvr_numba.service.store import Settings, display_name, volume_id

    monkeypatch.setenv("FVR_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("FVR_MAX_UPLOAD_MB", "3")
    monkeypatch.setenv("FVR_MAX_VOXELS", "1000")
    monkeypatch.setenv("FVR_TOKEN", "t")
    s = Settings.from_env()
    assert s.data_dir == tmp_path and s.max_upload_bytes == 3 << 20 and s.max_voxels == 1000 and s.token == "t"
    monkeypatch.setenv("FVR_CACHE_MB", "lots")
    with pytest.raises(ValueError, match="FVR_CACHE_MB"):
        Settings.from_env()
    assert display_name("../../x/..\\evil\x00.npy") == "evil.npy"
    assert len(display_name("a" * 500)) <= 100
    a = volume_id("00" * 32, {"quality": "fast"})
    assert len(a) == 24 and a != volume_id("00" * 32, {"quality": "high"})


def test_store_evicts_and_remaps_from_disk(tmp_path):
    from fvr_numba.service.errors import status_for
    from fvr_numba.service.store import Failed, Record, Settings, Store

    store = Store(Settings(data_dir=tmp_path, cache_mb=0.05, demo=False))  # room for one small spectrum
    ids = []
    for k in range(2):
        v = _phantom() * (k + 1)
        rec = Record(
            id=f"{k:024x}",
            name=f"v{k}",
            shape=list(v.shape),
            dtype="float32",
            format="npy",
            spacing=[1.0, 1.0, 1.0],
            quality="fast",
            shading=False,
        )
        store.submit(rec, v, wait=True)
        assert rec.status == "ready", rec.error
        ids.append(rec.id)
    assert len(store.spectra) == 1 and store.spectra.get(ids[0]) is None  # the first was evicted
    rec, spec = store.spectrum(ids[0])  # ... and comes back memory-mapped from FVR_DATA_DIR
    assert isinstance(spec.data, np.memmap)
    img = fvr.render(spec, fvr.View(0, 0, 0))
    assert np.isfinite(img).all() and img.max() > 0
    # a corrupt file on disk is reported (409), not rendered
    store.spectra.pop(ids[1])
    path = tmp_path / f"{ids[1]}.fvr"
    data = bytearray(path.read_bytes())
    data[4096 + 64 : 4096 + 164] = bytes(255 - b for b in data[4096 + 64 : 4096 + 164])  # inside the first array
    path.write_bytes(bytes(data))
    with pytest.raises(Failed) as exc:
        store.spectrum(ids[1])
    assert status_for(exc.value) == 409 and "unreadable" in str(exc.value)
    # a restart finds the good one
    store.close()
    again = Store(Settings(data_dir=tmp_path, demo=False))
    assert again.load_persisted() == 1 and again.get(ids[0]).status == "ready"
    again.close()
