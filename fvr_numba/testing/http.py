"""Small helpers shared by the tests that talk to a live server over HTTP."""

from __future__ import annotations

import io
import time

import numpy as np


def npy_bytes(v) -> bytes:
    bio = io.BytesIO()
    np.save(bio, v)
    return bio.getvalue()


def upload(client, name, data, **params):
    """POST a file as multipart field ``file``; query parameters from ``params``."""
    return client.post("/api/volumes", params=params, files={"file": (name, data, "application/octet-stream")})


def wait_status(client, vid, timeout=120, want="ready", parts=True):
    """Poll a volume until it leaves ``preparing``; assert it reached ``want``; its record.

    ``parts`` (default): for ``want="ready"``, also wait until every part it asked for is ready
    (a volume with shading is ready with its plain spectrum first, its gradient part after)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        r = client.get(f"/api/volumes/{vid}")
        assert r.status_code == 200, r.text
        rec = r.json()
        assert 0.0 <= rec["progress"] <= 1.0
        if rec["status"] != "preparing":
            assert rec["status"] == want, rec
            pending = rec["shading"] and not rec["parts"]["shading"] and rec.get("shading_error") is None
            if not (parts and want == "ready" and pending):
                return rec
        time.sleep(0.03)
    raise AssertionError(f"{vid} still preparing after {timeout} s")
