"""Orientation and turntables over HTTP, against a live uvicorn: the record's ``frame``, the
``X-FVR-Patient-Orientation`` / ``X-FVR-Axes`` headers of every view (the same letters for an
axial DICOM series, a sagittal one and a radiological NIfTI of one object; none for an .npy),
and ``turntable.gif`` / ``.webp`` (frames, window, cache, bounds, time limit)."""

import io

import numpy as np
import pytest
from PIL import Image

import fvr_numba as fvr
from fvr_numba import orientation as orient
from fvr_numba import turntable as tt
from fvr_numba.testing.http import npy_bytes, upload, wait_status

pytestmark = pytest.mark.timeout(600)

TURNTABLE_SECONDS = 0.1  # small, so the time limit can be met by a long film; short films fit one chunk


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("orient-svc", demo=False, env={"FVR_TURNTABLE_SECONDS": str(TURNTABLE_SECONDS)})


@pytest.fixture(scope="module")
def volumes(client, tmp_path_factory):
    """The test object as an axial DICOM series, a sagittal one, a radiological NIfTI and an
    .npy (no frame): their records."""
    pytest.importorskip("pydicom")
    pytest.importorskip("nibabel")
    from fvr_numba.testing.containers import three_containers

    tmp = tmp_path_factory.mktemp("orient-files")
    v, spacing, files = three_containers(tmp)
    recs = {}
    for name, path in files.items():
        r = upload(client, path.name, path.read_bytes(), quality="fast", shading="false")
        assert r.status_code == 202, r.text
        recs[name] = r.json()["id"]
    r = upload(client, "plain.npy", npy_bytes(v), quality="fast", shading="false", spacing=",".join(map(str, spacing)))
    assert r.status_code == 202, r.text
    recs["npy"] = r.json()["id"]
    return {k: wait_status(client, vid) for k, vid in recs.items()}


VIEWS = [
    (0, 0, 0),
    (0, -90, 0),
    (-90, 0, 90),
    (90, 0, 90),
    (30, 20, 0),
    (35, 25, 30),
    (-123.4, 56.7, 89.1),
    (180, 45, -30),
]


def test_record_frame_and_headers(client, volumes):
    for name in ("axial", "sagittal", "nifti"):
        assert volumes[name]["frame"] == "LPS", name
    assert volumes["npy"]["frame"] is None
    assert client.get("/api/volumes").json()[0]["frame"] in ("LPS", None)
    for angles in VIEWS:
        params = dict(zip(("azimuth", "elevation", "roll"), angles), size=32)
        want_po = orient.header_value(fvr.View(*angles).patient_orientation())
        want_axes = orient.header_value(fvr.View(*angles).patient_orientation(anatomical=False))
        images = {}
        for name, rec in volumes.items():
            r = client.get(f"/api/volumes/{rec['id']}/view.png", params=params)
            assert r.status_code == 200, r.text
            assert r.headers["x-fvr-axes"] == want_axes, (name, angles)
            if name == "npy":
                assert "x-fvr-patient-orientation" not in r.headers
            else:
                assert r.headers["x-fvr-patient-orientation"] == want_po, (name, angles)
            images[name] = np.asarray(Image.open(io.BytesIO(r.content)), dtype=int)
        for name in ("sagittal", "nifti", "npy"):  # one object: one picture
            assert np.abs(images[name] - images["axial"]).max() <= 4, (name, angles)
    # known letters, straight from the matrix, on previews, other formats and view.npy too
    vid = volumes["sagittal"]["id"]
    for angles, want in (((0, 0, 0), "L\\P"), ((0, -90, 0), "L\\F"), ((-90, 0, 90), "P\\F"), ((30, 20, 0), "LF\\PH")):
        for fmt, extra in (("png", {}), ("jpg", {"preview": "true"}), ("webp", {}), ("npy", {})):
            r = client.get(
                f"/api/volumes/{vid}/view.{fmt}",
                params=dict(zip(("azimuth", "elevation", "roll"), angles), size=24, **extra),
            )
            assert r.headers["x-fvr-patient-orientation"] == want, (angles, fmt)
    # an .npy has only world axes
    r = client.get(f"/api/volumes/{volumes['npy']['id']}/view.png", params={"azimuth": 30, "elevation": 20, "size": 24})
    assert r.headers["x-fvr-axes"] == "+x-z\\+y+z"


def _gif_frames(data):
    im = Image.open(io.BytesIO(data))
    out = []
    for i in range(im.n_frames):
        im.seek(i)
        out.append(np.asarray(im.convert("L"), dtype=int))
    return im, out


def test_turntable_gif_and_webp(client, volumes):
    vid = volumes["axial"]["id"]
    params = {"azimuth": 10, "elevation": -80, "roll": 5, "size": 40, "n": 6, "fps": 10, "window": "0,4000"}
    r = client.get(f"/api/volumes/{vid}/turntable.gif", params=params)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/gif"
    assert r.headers["x-fvr-frames"] == "6" and r.headers["x-fvr-size"] == "40x40"
    assert r.headers["x-fvr-window"] == "0,4000"
    assert r.headers["x-fvr-patient-orientation"] == orient.header_value(fvr.View(10, -80, 5).patient_orientation())
    im, frames = _gif_frames(r.content)
    assert im.n_frames == 6 and im.size == (40, 40) and im.info["duration"] == 100
    # frame i is the view turned by 60 i degrees about the screen's vertical axis, as view.png shows it
    for i, view in enumerate(tt.turntable_views(fvr.View(10, -80, 5), 6)[:3]):
        png = client.get(
            f"/api/volumes/{vid}/view.png",
            params={
                "azimuth": view.azimuth,
                "elevation": view.elevation,
                "roll": view.roll,
                "size": 40,
                "window": "0,4000",
            },
        )
        want = np.asarray(Image.open(io.BytesIO(png.content)), dtype=int)
        assert np.abs(frames[i] - want).max() <= 2, i
    # cached and ETagged like the frames
    again = client.get(f"/api/volumes/{vid}/turntable.gif", params=params)
    assert again.content == r.content and again.headers["etag"] == r.headers["etag"]
    assert (
        client.get(
            f"/api/volumes/{vid}/turntable.gif", params=params, headers={"If-None-Match": r.headers["etag"]}
        ).status_code
        == 304
    )
    # an automatic window is one window for the whole film; WebP is animated too
    r = client.get(f"/api/volumes/{vid}/turntable.webp", params={"n": 4, "size": 32})
    assert r.status_code == 200 and r.headers["content-type"] == "image/webp"
    im = Image.open(io.BytesIO(r.content))
    assert im.format == "WEBP" and im.is_animated and im.n_frames == 4
    # a volume without a patient frame: world axes only
    r = client.get(f"/api/volumes/{volumes['npy']['id']}/turntable.gif", params={"n": 2, "size": 16})
    assert r.status_code == 200 and r.headers["x-fvr-axes"] == "+x\\+y" and "x-fvr-patient-orientation" not in r.headers


def test_turntable_bad_input_and_time_limit(client, volumes):
    vid = volumes["axial"]["id"]
    for params, needle in (
        ({"n": 0}, "n"),
        ({"n": 100000}, "n"),
        ({"size": 0}, "size"),
        ({"size": 2000}, "1024"),
        ({"width": 1500, "height": 8}, "1024"),
        ({"azimuth": "nan"}, "azimuth"),
        ({"elevation": "inf"}, "elevation"),
        ({"fps": 0}, "fps"),
        ({"fps": "nan"}, "fps"),
        ({"n": 360, "size": 1024}, "pixels"),
    ):
        r = client.get(f"/api/volumes/{vid}/turntable.gif", params=params)
        assert r.status_code == 422, (params, r.text)
        assert needle in r.json()["detail"], (params, r.json())
    assert client.get(f"/api/volumes/{vid}/turntable.png").status_code in (404, 422)
    assert client.get("/api/volumes/" + "0" * 24 + "/turntable.gif").status_code == 404
    # a film that cannot be made within FVR_TURNTABLE_SECONDS is refused early, saying why
    r = client.get(f"/api/volumes/{vid}/turntable.gif", params={"n": 360, "size": 256})
    assert r.status_code == 422, r.text
    assert "limit" in r.json()["detail"] and "fewer frames" in r.json()["detail"]
    # the service is fine afterwards
    assert client.get(f"/api/volumes/{vid}/turntable.gif", params={"n": 3, "size": 24}).status_code == 200
