"""Physical geometry over HTTP (a live uvicorn): spacing from uploads, pixel_size (zoom) and
center (pan) on views, the geometry headers, DICOM series and bad headers."""

import gzip
import io

import numpy as np
import pytest
from PIL import Image

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba.testing.http import npy_bytes as _npy
from fvr_numba.testing.http import upload as _upload
from fvr_numba.testing.http import wait_status

pytestmark = pytest.mark.timeout(300)

MAX_VOXELS = 2_000_000


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("geo", demo=False, env={"FVR_MAX_UPLOAD_MB": "8", "FVR_MAX_VOXELS": str(MAX_VOXELS)})


def _ready(client, resp, timeout=120):
    assert resp.status_code == 202, resp.text
    return wait_status(client, resp.json()["id"], timeout)


def _png(resp):
    assert resp.status_code == 200, resp.text
    return np.asarray(Image.open(io.BytesIO(resp.content))).astype(int)


def _ball(shape, spacing, radius_mm=18.0):
    """A ball of the given physical radius, sampled on an anisotropic grid, plus an off-centre rod."""
    axes = [(np.arange(n) - (n - 1) / 2) * s for n, s in zip(shape, spacing)]
    z, y, x = np.meshgrid(*axes, indexing="ij")
    v = (x**2 + y**2 + z**2 < radius_mm**2).astype(np.float32) * 100
    v[(np.abs(x - 8) < 3) & (np.abs(y + 4) < 3)] += 60
    return v


SPACING = (2.0, 1.0, 1.0)
SHAPE = (24, 48, 44)


@pytest.fixture(scope="module")
def ball(client):
    v = _ball(SHAPE, SPACING)
    rec = _ready(client, _upload(client, "ball.npy", _npy(v), quality="high", shading="false", spacing="2,1,1"))
    return v, rec


def test_spacing_query_and_geometry_headers(client, ball):
    v, rec = ball
    assert rec["spacing"] == [2.0, 1.0, 1.0] and rec["format"] == "npy"
    diag = float(np.sqrt(sum((n * s) ** 2 for n, s in zip(SHAPE, SPACING))))
    assert rec["default_size"] == [int(np.ceil(diag))] * 2  # one pixel per smallest spacing (1 mm)
    r = client.get(f"/api/volumes/{rec['id']}/view.png", params={"elevation": 90, "size": 100})
    assert r.status_code == 200
    assert r.headers["x-fvr-spacing"] == "2,1,1"
    assert r.headers["x-fvr-center"] == "0,0"
    fit = float(r.headers["x-fvr-pixel-size"])
    assert fit == pytest.approx(diag / 100, rel=0.02)  # the diagonal fits the side
    # explicit pixel_size overrides the fit and zoom; a preview has twice the pixel size
    r = client.get(f"/api/volumes/{rec['id']}/view.png", params={"size": 64, "pixel_size": 0.75, "zoom": 3})
    assert r.headers["x-fvr-pixel-size"] == "0.75" and r.headers["x-fvr-size"] == "64x64"
    r = client.get(f"/api/volumes/{rec['id']}/view.jpg", params={"size": 64, "pixel_size": 0.75, "preview": "true"})
    assert r.headers["x-fvr-pixel-size"] == "1.5" and r.headers["x-fvr-size"] == "32x32"
    r = client.get(f"/api/volumes/{rec['id']}/view.png", params={"size": 64, "zoom": 2})
    assert float(r.headers["x-fvr-pixel-size"]) == pytest.approx(fit * 100 / 64 / 2, rel=0.02)


def test_front_view_is_round_not_squashed(client, ball):
    """The ball, stored with half as many slices as rows, projects to a disc (not an ellipse)."""
    _, rec = ball
    img = _png(
        client.get(
            f"/api/volumes/{rec['id']}/view.png",
            params={"elevation": 90, "size": 96, "pixel_size": 0.5, "window": "0,4000"},
        )
    )
    mask = img > 40
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    height, width = (rows[-1] - rows[0] + 1) * 0.5, (cols[-1] - cols[0] + 1) * 0.5
    assert height == pytest.approx(36, abs=3) and width == pytest.approx(36, abs=3)  # 2 x 18 mm
    assert abs(height - width) <= 2.0


@pytest.mark.parametrize("zoom", [2.0, 0.5])
def test_pixel_size_matches_the_core(client, ball, zoom):
    v, rec = ball
    view = fvr.View(25, 70, 10)
    p = 1.0 / zoom
    params = {"azimuth": 25, "elevation": 70, "roll": 10, "width": 56, "height": 48, "pixel_size": p, "center": "3,-2"}
    img = fvr.render(fvr.prepare(v, quality="high", spacing=SPACING), view, (48, 56), pixel_size=p, center=(3, -2))
    lo, hi = float(img.min()), float(img.max())
    got = _png(client.get(f"/api/volumes/{rec['id']}/view.png", params={**params, "window": f"{lo},{hi}"}))
    want, _ = imaging.to_uint8(img, window=(lo, hi))
    assert got.shape == (48, 56)
    assert np.abs(got - want.astype(int)).max() <= 1


def test_center_pans_the_window(client, ball):
    _, rec = ball
    url = f"/api/volumes/{rec['id']}/view.png"
    common = {"azimuth": 30, "elevation": 60, "pixel_size": 1.0, "window": "0,4000"}
    full = _png(client.get(url, params={**common, "width": 80, "height": 60}))
    panned = _png(client.get(url, params={**common, "width": 40, "height": 40, "center": "10,-6"}))
    crop = full[30 - 20 - 6 : 30 + 20 - 6, 40 - 20 + 10 : 40 + 20 + 10]
    assert np.abs(panned - crop).max() <= 1
    r = client.get(url, params={**common, "size": 40, "center": "10,-6"})
    assert r.headers["x-fvr-center"] == "10,-6"
    # different pans are different frames (ETag and cache)
    a = client.get(url, params={**common, "size": 40, "center": "1,0"})
    b = client.get(url, params={**common, "size": 40, "center": "2,0"})
    assert a.headers["etag"] != b.headers["etag"]


@pytest.mark.parametrize(
    "params",
    [
        {"pixel_size": 0},
        {"pixel_size": -1},
        {"pixel_size": "nan"},
        {"pixel_size": "inf"},
        {"pixel_size": 1e-4},
        {"pixel_size": 5000},  # outside 1/100 .. 1000 x the smallest spacing
        {"center": "a,b"},
        {"center": "1"},
        {"center": "1,2,3"},
        {"center": "nan,0"},
        {"center": "inf,0"},
        {"center": "1e6,0"},  # more than 10 diagonals away
    ],
)
def test_geometry_parameter_errors(client, ball, params):
    _, rec = ball
    r = client.get(f"/api/volumes/{rec['id']}/view.png", params={"size": 32, **params})
    assert r.status_code == 422, (params, r.text)
    detail = r.json()["detail"]
    assert ("pixel_size" in detail) or ("center" in detail), detail


# ---------------------------------------------------------------------------- formats over HTTP
def _nrrd(v, spacings=None, directions=None):
    nz, ny, nx = v.shape
    hdr = f"NRRD0004\ntype: short\ndimension: 3\nsizes: {nx} {ny} {nz}\nendian: little\nencoding: gzip\n"
    if spacings:
        hdr += f"spacings: {spacings}\n"
    if directions:
        hdr += f"space: left-posterior-superior\nspace directions: {directions}\n"
    return (hdr + "\n").encode() + gzip.compress(v.astype("<i2").tobytes())


def test_nrrd_spacing_and_bad_headers(client):
    v = _ball((20, 30, 30), (2.0, 1.0, 1.0)).astype(np.int16)
    rec = _ready(client, _upload(client, "b.nrrd", _nrrd(v, directions="(1,0,0) (0,1,0) (0,0,2)"), quality="fast"))
    assert rec["spacing"] == [2.0, 1.0, 1.0]
    for bad, match in (
        (_nrrd(v, spacings="1 0 2"), "invalid voxel spacing"),
        (_nrrd(v, spacings="1 1 -2"), "invalid voxel spacing"),
        (_nrrd(v, directions="(1,0,0) (0.5,1,0) (0,0,2)"), "not perpendicular"),
    ):
        r = _upload(client, "bad.nrrd", bad, quality="fast")
        assert r.status_code == 400 and match in r.json()["detail"], r.text
    # a spacing query overrides the bad header
    rec = _ready(client, _upload(client, "bad.nrrd", _nrrd(v, spacings="1 0 2"), quality="fast", spacing="2,1,1"))
    assert rec["spacing"] == [2.0, 1.0, 1.0]
    for bad in ("0,1,1", "1,1", "a,b,c", "-1,1,1", "nan,1,1"):
        r = _upload(client, "x.npy", _npy(v), spacing=bad)
        assert r.status_code == 422 and "spacing" in r.json()["detail"], (bad, r.text)


def test_dicom_series_upload(client):
    from fvr_numba.testing.dicom import dicom_slice, series, zip_series

    rec = _ready(client, _upload(client, "ct-series.zip", zip_series(series()), quality="fast", shading="false"))
    assert rec["format"] == "dicom" and rec["shape"] == [8, 16, 20] and rec["dtype"] == "int16"
    assert rec["spacing"] == pytest.approx([1.5, 0.8, 0.6])
    r = client.get(f"/api/volumes/{rec['id']}/view.png", params={"elevation": 90})
    assert r.status_code == 200 and r.headers["x-fvr-spacing"] == "1.5,0.8,0.6"
    # found by its magic bytes too, with format=dicom or without a name
    r = client.post(
        "/api/volumes",
        params={"quality": "fast", "shading": "false"},
        content=zip_series(series()),
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 202 and r.json()["id"] != rec["id"]  # no file name: another settings key
    tilted = zip_series([(f"s{k}.dcm", dicom_slice(k, ipp=[0.0, 0.3 * k, 1.5 * k])) for k in range(8)])
    r = _upload(client, "tilt.zip", tilted, quality="fast")
    assert r.status_code == 400 and "gantry tilt" in r.json()["detail"]
    r = _upload(client, "one.zip", zip_series(series()[:1]), quality="fast")
    assert r.status_code == 400 and "at least 2 slices" in r.json()["detail"]
    # a DICOM-looking member of ~50 KiB that inflates to 48 MiB: more than 4 bytes x 2 M voxels + 32 MiB
    bomb = zip_series(series() + [("IM9999.dcm", b"\0" * 128 + b"DICM" + bytes(48 << 20))])
    r = _upload(client, "bomb.zip", bomb, quality="fast")
    assert r.status_code == 413 and "inflate" in r.json()["detail"], r.text


# ---------------------------------------------------------------------------- readers' spacing
def test_nifti_pixdim_units_and_bad_pixdim(tmp_path, client):
    nib = pytest.importorskip("nibabel")
    from fvr_numba import io as fio

    v = _ball((12, 14, 16), (1, 1, 1)).astype(np.int16)
    img = nib.Nifti1Image(v.transpose(2, 1, 0).copy(), np.diag([0.5, 0.75, 2.0, 1.0]))
    nib.save(img, tmp_path / "a.nii.gz")
    assert fio.read_volume(tmp_path / "a.nii.gz")[1]["spacing"] == (2.0, 0.75, 0.5)
    img.header.set_xyzt_units("micron")  # pixdim in micrometres -> mm
    nib.save(img, tmp_path / "um.nii")
    assert fio.read_volume(tmp_path / "um.nii")[1]["spacing"] == pytest.approx((2e-3, 0.75e-3, 0.5e-3))
    img.header.set_xyzt_units("meter")
    nib.save(img, tmp_path / "m.nii")
    assert fio.read_volume(tmp_path / "m.nii")[1]["spacing"] == pytest.approx((2000.0, 750.0, 500.0))
    # nibabel would silently turn a zero or negative pixdim into 1 or abs(): refused instead
    for pix in ([0.0, 1.0, 1.0], [1.0, -2.0, 1.0]):
        bad = nib.Nifti1Image(v.transpose(2, 1, 0).copy(), np.eye(4))
        bad.header["pixdim"][1:4] = pix
        data = bad.to_bytes()
        (tmp_path / "bad.nii").write_bytes(data)
        with pytest.raises(fio.VolumeError, match="pixdim"):
            fio.read_volume(tmp_path / "bad.nii")
        r = _upload(client, "bad.nii", data, quality="fast")
        assert r.status_code == 400 and "pixdim" in r.json()["detail"], r.text
    assert fio.read_volume(tmp_path / "bad.nii", spacing=(1, 2, 3))[1]["spacing"] == (1.0, 2.0, 3.0)


def test_mrc_voxel_size(tmp_path):
    mrcfile = pytest.importorskip("mrcfile")
    from fvr_numba import io as fio

    v = _ball((12, 14, 16), (1, 1, 1))
    with mrcfile.new(tmp_path / "a.mrc") as m:
        m.set_data(v)
        m.voxel_size = (1.5, 2.0, 2.5)  # x, y, z (the file's unit, usually Å)
    assert fio.read_volume(tmp_path / "a.mrc")[1]["spacing"] == (2.5, 2.0, 1.5)
    with mrcfile.new(tmp_path / "unset.mrc") as m:
        m.set_data(v)  # no cell: voxel size 0 means unset -> cubic voxels
    assert fio.read_volume(tmp_path / "unset.mrc")[1]["spacing"] == (1.0, 1.0, 1.0)
    with mrcfile.new(tmp_path / "neg.mrc") as m:
        m.set_data(v)
        m.voxel_size = (1.0, -2.0, 1.0)
    with pytest.raises(fio.VolumeError, match="voxel size"):
        fio.read_volume(tmp_path / "neg.mrc")


def test_nrrd_reader_spacing_rules(tmp_path):
    from fvr_numba import io as fio

    v = _ball((6, 7, 8), (1, 1, 1)).astype(np.int16)
    cases = {
        "spacings: 0.5 0.5 2": (2.0, 0.5, 0.5),
        "space: RAS\nspace directions: (0,0.5,0) (0.5,0,0) (0,0,-2)": (2.0, 0.5, 0.5),  # rotated axes: lengths
        "": (1.0, 1.0, 1.0),
    }
    for extra, want in cases.items():
        nz, ny, nx = v.shape
        hdr = f"NRRD0004\ntype: short\ndimension: 3\nsizes: {nx} {ny} {nz}\nendian: little\nencoding: raw\n"
        (tmp_path / "a.nrrd").write_bytes((hdr + (extra + "\n" if extra else "") + "\n").encode() + v.tobytes())
        assert fio.read_volume(tmp_path / "a.nrrd")[1]["spacing"] == want, extra
    for extra, match in (
        ("spacings: nan 1 1", "invalid voxel spacing"),
        ("spacings: 1 1", "3 values"),
        ("space directions: none (0,1,0) (0,0,1)", "a vector for each"),
        ("space directions: (0,0,0) (0,1,0) (0,0,1)", "invalid voxel spacing"),
    ):
        hdr = f"NRRD0004\ntype: short\ndimension: 3\nsizes: 8 7 6\nendian: little\nencoding: raw\n{extra}\n\n"
        (tmp_path / "b.nrrd").write_bytes(hdr.encode() + v.tobytes())
        with pytest.raises(fio.VolumeError, match=match):
            fio.read_volume(tmp_path / "b.nrrd")
