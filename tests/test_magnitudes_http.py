"""Every finite input over HTTP (issue 14): volumes far from 1 render finite line integrals or
are refused with a clear 4xx naming why; never NaN, never a 500."""

from __future__ import annotations

import io

import numpy as np
import pytest

from fvr_numba.testing import phantoms
from fvr_numba.testing.http import npy_bytes, upload, wait_status

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("magnitudes", demo=False)


@pytest.mark.parametrize("mag", [1e-44, 1e-42, 1e-30, 1e30, 1e36, 3e38])
def test_magnitudes_over_http(client, mag):
    base = phantoms.smooth_blobs((14, 12, 16), seed=1)
    vol = (base / base.max() * mag).astype(np.float32)
    r = upload(client, f"m{mag:g}.npy", npy_bytes(vol), quality="balanced", shading="false")
    if r.status_code != 202:  # refused at upload: only for what float32 cannot hold
        assert r.status_code in (400, 413, 422) and "float32" in r.json()["detail"], r.text
        return
    vid = r.json()["id"]
    rec = client.get(f"/api/volumes/{vid}").json()
    while rec["status"] == "preparing":
        rec = client.get(f"/api/volumes/{vid}").json()
    if rec["status"] == "failed":  # refused while preparing: the reason names float32
        assert "float32" in (rec["error"] or ""), rec
        return
    assert rec["status"] == "ready", rec
    v = client.get(f"/api/volumes/{vid}/view.npy", params={"azimuth": 30, "elevation": 15, "size": 24})
    if v.status_code != 200:
        assert v.status_code in (400, 409, 422) and "float32" in v.json()["detail"], v.text
        return
    img = np.load(io.BytesIO(v.content))
    assert np.isfinite(img).all() and img.max() > 0
    # the line integrals scale with the values: compare with the same voxels brought to magnitude 1
    # (from the float32 values actually stored, so that denormal inputs compare like with like)
    ref = client.get(
        f"/api/volumes/{_unit_volume(client, vol, mag)}/view.npy", params={"azimuth": 30, "elevation": 15, "size": 24}
    )
    unit = np.load(io.BytesIO(ref.content)).astype(np.float64)
    # float32 output cannot hold line integrals below its denormals: the floor is what float32
    # makes of the expected image itself (as the core's test of the same magnitudes does)
    floor = _db((unit * mag).astype(np.float32) / mag, unit)
    assert _db(img / mag, unit) <= max(-60.0, floor + 1.0), (_db(img / mag, unit), floor)
    png = client.get(f"/api/volumes/{vid}/view.png", params={"azimuth": 30, "size": 24})
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"


def _db(a, ref) -> float:
    return float(20 * np.log10(max(np.linalg.norm(np.asarray(a, np.float64) - ref), 1e-300) / np.linalg.norm(ref)))


def _unit_volume(client, vol, mag) -> str:
    unit = (vol.astype(np.float64) / mag).astype(np.float32)
    r = upload(client, f"unit{mag:g}.npy", npy_bytes(unit), quality="balanced", shading="false")
    assert r.status_code == 202, r.text
    wait_status(client, r.json()["id"])
    return r.json()["id"]
