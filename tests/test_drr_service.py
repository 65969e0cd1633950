"""Physical DRRs over HTTP against a live server: uploads of CT numbers (``units=hu``, ``bone``),
views and turntables with ``mode=drr`` (``mu_water`` or ``kev``), their images, floats and refusals."""

import io

import numpy as np
import pytest
from PIL import Image

import fvr_numba as fvr
from fvr_numba import drr, imaging, parsing
from fvr_numba.testing import phantoms
from fvr_numba.testing.http import npy_bytes, upload, wait_status

pytestmark = pytest.mark.timeout(600)

R = 12.0  # the water cylinder's radius, mm


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("drr", demo=False)


@pytest.fixture(scope="module")
def cylinder():
    hu, spacing, water_path = phantoms.water_cylinder(r=R)
    return hu.astype(np.float32), spacing, water_path


@pytest.fixture(scope="module")
def cyl_id(client, cylinder):
    hu, spacing, _ = cylinder
    r = upload(
        client,
        "water.npy",
        npy_bytes(hu),
        units="hu",
        quality="high",
        shading="false",
        spacing=",".join(map(str, spacing)),
    )
    assert r.status_code == 202, r.text
    rec = wait_status(client, r.json()["id"])
    assert rec["units"] == "hu" and rec["bone"] is None and rec["format"] == "npy"
    return rec["id"]


def _npy(resp):
    assert resp.status_code == 200, resp.text
    return np.load(io.BytesIO(resp.content), allow_pickle=False)


def _png(resp):
    assert resp.status_code == 200, resp.text
    return np.asarray(Image.open(io.BytesIO(resp.content)))


GEOM = {"width": 80, "height": 24, "pixel_size": 0.5}


def test_water_cylinder_transmission(client, cyl_id, cylinder):
    """view.npy with mode=drr is I/I0 = exp(-mu chord) through the water (to the band limit), the
    core's render(drr=True) of the same volume, and the PNG is it mapped to 8 bits attenuation bright."""
    hu, spacing, water_path = cylinder
    mu = drr.mu_water_at(70)
    q = {**GEOM, "azimuth": 30, "mode": "drr", "mu_water": mu}
    r = client.get(f"/api/volumes/{cyl_id}/view.npy", params=q)
    got = _npy(r)
    assert got.dtype == np.float32 and got.shape == (24, 80)
    assert float(r.headers["x-fvr-mu-water"]) == pytest.approx(mu, rel=1e-5)
    lo, hi = map(float, r.headers["x-fvr-range"].split(","))
    assert lo == pytest.approx(float(got.min()), rel=1e-5) and hi == pytest.approx(float(got.max()), rel=1e-5)
    u = (np.arange(80) - 79 / 2) * 0.5
    chord = 2 * np.sqrt(np.maximum(R * R - u * u, 0))
    core = np.abs(u) <= 8.0
    plateau = got[4:20]  # |v| < 4 mm
    assert np.abs(plateau / np.exp(-mu * water_path(u)) - 1).max() < 5e-4
    assert np.abs(plateau[:, core] / np.exp(-mu * chord[core]) - 1).max() < 1.5e-3
    assert np.abs(plateau[:, np.abs(u) >= R + 3] - 1).max() < 1e-4 and got.max() <= 1.0 and got.min() > 0
    spec = fvr.prepare(hu, units="hu", quality="high", spacing=spacing)
    want = fvr.render(spec, fvr.View(30, 0, 0), (24, 80), pixel_size=0.5, drr=True, mu_water=mu)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)

    # the images: the log image over the automatic window of I/I0 (bone white, air black); invert: I/I0's
    rp = client.get(f"/api/volumes/{cyl_id}/view.png", params=q)
    png = _png(rp)
    lo, hi = imaging.drr_window(got)
    assert (
        rp.headers["x-fvr-window"] == f"{lo:.6g},{hi:.6g}"
        and rp.headers["x-fvr-mu-water"] == r.headers["x-fvr-mu-water"]
    )
    assert np.array_equal(png, imaging.to_uint8(got, mode="drr")[0])
    want = np.clip(np.log(hi / got.astype(np.float64)) / np.log(hi / lo), 0, 1)
    assert np.abs(png.astype(int) - np.round(255 * want)).max() <= 1
    assert png[12, 40] > 200 and png[12, 0] == 0  # through the water's diameter, air
    inv = _png(client.get(f"/api/volumes/{cyl_id}/view.png", params={**q, "invert": "true"}))
    assert np.abs(inv.astype(int) + png.astype(int) - 255).max() <= 1
    # a window in I/I0 units stretches; JPEG and WebP are the same picture
    st = _png(client.get(f"/api/volumes/{cyl_id}/view.png", params={**q, "window": "0.5,1"}))
    assert np.array_equal(st, imaging.to_uint8(got, mode="drr", window=(0.5, 1.0))[0])
    for fmt in ("jpg", "webp"):
        im = np.asarray(
            Image.open(io.BytesIO(client.get(f"/api/volumes/{cyl_id}/view.{fmt}", params=q).content)).convert("L")
        )
        assert np.abs(im.astype(int) - png.astype(int)).mean() < 3, fmt


def test_kev_cache_and_etag(client, cyl_id):
    """kev is mu_water from the NIST table (kev=60 is the default); the cache key and ETag hold
    mode and mu_water; the line view of the same volume is P of max(HU + 1000, 0)."""
    base = f"/api/volumes/{cyl_id}/view.npy"
    d = client.get(base, params={**GEOM, "mode": "drr"})
    k60 = client.get(base, params={**GEOM, "mode": "drr", "kev": 60})
    assert d.headers["x-fvr-mu-water"] == k60.headers["x-fvr-mu-water"] == "0.02059"
    assert d.headers["etag"] == k60.headers["etag"] and d.content == k60.content
    k100 = client.get(base, params={**GEOM, "mode": "drr", "kev": 100})
    assert k100.headers["etag"] != d.headers["etag"] and float(k100.headers["x-fvr-mu-water"]) == 0.01707
    assert (_npy(k100) >= _npy(d)).all()  # less attenuation at higher energy
    line = client.get(base, params=GEOM)
    assert line.headers["etag"] != d.headers["etag"] and "x-fvr-mu-water" not in line.headers
    P = _npy(line)
    assert np.allclose(_npy(d), np.exp(-drr.DEFAULT_MU_WATER / 1000 * np.maximum(P, 0)), rtol=1e-5, atol=0)
    r304 = client.get(
        f"/api/volumes/{cyl_id}/view.png",
        params={**GEOM, "mode": "drr"},
        headers={
            "If-None-Match": client.get(f"/api/volumes/{cyl_id}/view.png", params={**GEOM, "mode": "drr"}).headers[
                "etag"
            ]
        },
    )
    assert r304.status_code == 304
    # a turntable of the DRR: the same display, one automatic window of I/I0 for the film
    t = client.get(f"/api/volumes/{cyl_id}/turntable.gif", params={"size": 32, "n": 3, "mode": "drr", "kev": 80})
    lo, hi = (float(x) for x in t.headers["x-fvr-window"].split(","))
    assert t.status_code == 200 and t.content[:3] == b"GIF" and 0 < lo < hi <= 1.0
    assert t.headers["x-fvr-mu-water"] == "0.01837"


def test_units_in_the_id_and_refusals(client, server, cyl_id, cylinder):
    hu = cylinder[0]
    sp = ",".join(map(str, cylinder[1]))
    data = npy_bytes(hu)
    plain = upload(client, "water.npy", data, quality="high", shading="false", spacing=sp)
    assert plain.status_code == 202 and plain.json()["id"] != cyl_id and plain.json()["units"] is None
    # auto is none for a .npy: the same volume as without units
    auto = upload(client, "water.npy", data, quality="high", shading="false", spacing=sp, units="auto")
    assert auto.json()["id"] == plain.json()["id"]
    again = upload(client, "water.npy", data, quality="high", shading="false", spacing=sp, units="hu")
    assert again.json()["id"] == cyl_id
    pid = wait_status(client, plain.json()["id"])["id"]
    r = client.get(f"/api/volumes/{pid}/view.png", params={"mode": "drr", "size": 32})
    assert r.status_code == 422 and "units=hu" in r.json()["detail"]

    files = sorted(p.name for p in server.data_dir.iterdir())
    view = f"/api/volumes/{cyl_id}/view.png"
    for params, needle in (
        ({"mode": "drr", "lights": "right:ff0000"}, "lights"),
        ({"mode": "drr", "ambient": 0.2}, "ambient"),
        ({"mode": "drr", "depth_cue": 0.3, "ambient": 0.1}, "ambient, depth_cue"),
        ({"mode": "drr", "mu_water": 0}, "mu_water"),
        ({"mode": "drr", "mu_water": -0.02}, "mu_water"),
        ({"mode": "drr", "mu_water": 11}, "mu_water"),
        ({"mode": "drr", "mu_water": "nan"}, "mu_water"),
        ({"mode": "drr", "kev": 10}, "kev"),
        ({"mode": "drr", "kev": 80, "mu_water": 0.02}, "not both"),
        ({"mode": "drr", "k": 0.01}, "mu_water"),
        ({"mu_water": 0.02}, "mode=drr"),
        ({"mode": "xray", "kev": 80}, "mode=drr"),
        ({"mode": "ct"}, "mode"),
    ):
        r = client.get(view, params={"size": 32, **params})
        assert r.status_code == 422, (params, r.text)
        assert needle in str(r.json()["detail"]), (params, r.json())
    for params, needle in (
        ({"bone": "200,1.5"}, "units=hu"),
        ({"units": "hu", "bone": "dense"}, "bone"),
        ({"units": "hu", "bone": "-2000,1"}, "bone"),
        ({"units": "hu", "bone": "1,2,3"}, "bone"),
        ({"units": "kelvin"}, "units"),
        ({"units": "auto", "bone": "200,1.5"}, "format npy"),
    ):
        r = upload(client, "water.npy", data, **params)
        assert r.status_code == 422, (params, r.text)
        assert needle in str(r.json()["detail"]), (params, r.json())
    assert sorted(p.name for p in server.data_dir.iterdir()) == files  # nothing stored


def test_bone_map_and_dicom_auto(client, tmp_path):
    """bone=threshold,scale enters prepare, the record and the id; units=auto reads a DICOM
    series (format dicom) as CT numbers."""
    ct = phantoms.ct_box((20, 24, 22), seed=4).astype(np.float32)
    data = npy_bytes(ct)
    a = upload(client, "ct.npy", data, units="hu", bone="300,2", shading="false")
    b = upload(client, "ct.npy", data, units="hu", shading="false")
    assert a.status_code == b.status_code == 202 and a.json()["id"] != b.json()["id"]
    rec = wait_status(client, a.json()["id"])
    assert rec["bone"] == [300.0, 2.0] and rec["units"] == "hu"
    scale = upload(client, "ct.npy", data, units="hu", bone="2", shading="false").json()
    assert scale["bone"] == [drr.BONE_THRESHOLD_HU, 2.0]
    got = _npy(client.get(f"/api/volumes/{rec['id']}/view.npy", params={"azimuth": 20, "size": 32, "mode": "drr"}))
    spec = fvr.prepare(ct, units="hu", bone=(300, 2.0))
    size, pixel = parsing.fit_geometry(ct.shape, (1.0, 1.0, 1.0), size=32)
    want = fvr.render(spec, fvr.View(20, 0, 0), size, pixel_size=pixel, drr=True)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    plain = _npy(
        client.get(
            f"/api/volumes/{wait_status(client, b.json()['id'])['id']}/view.npy",
            params={"azimuth": 20, "size": 32, "mode": "drr"},
        )
    )
    assert (got <= plain + 1e-3).all() and got.min() < plain.min() - 0.02  # the denser bone attenuates more

    from fvr_numba.testing.dicom import series, zip_series

    z = zip_series(series(6, shape=(16, 20)))
    for units, want_units in (("auto", "hu"), (None, None)):
        r = upload(client, "series.zip", z, **({"units": units} if units else {}), shading="false")
        assert r.status_code == 202, r.text
        rec = wait_status(client, r.json()["id"])
        assert rec["format"] == "dicom" and rec["units"] == want_units
        v = client.get(f"/api/volumes/{rec['id']}/view.png", params={"mode": "drr", "size": 32})
        assert v.status_code == (200 if want_units else 422), v.text
