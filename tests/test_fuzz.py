"""Property-based and schema-driven fuzzing of the live service (127.0.0.1 only, bounded runs).

* Hypothesis over the view query space: every parameter is absent, valid, invalid or an edge
  value; an oracle from the documented bounds says which requests must render (200, an image of
  the announced size and kind) and which must be refused (422 with a ``detail``).  Nothing ever
  answers 5xx, and the server stays up.
* schemathesis over ``/openapi.json``: positive and negative cases for every operation, no 5xx.
"""

from __future__ import annotations

import io
import math
import time

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from PIL import Image

from fvr_numba.testing.http import npy_bytes as _npy

pytestmark = pytest.mark.timeout(300)

#: FVR_FUZZ_SCALE=20 multiplies every example count (a deeper run by hand; the suite uses 1)
SCALE = max(1, int(float(__import__("os").environ.get("FVR_FUZZ_SCALE", "1"))))
SETTINGS = dict(deadline=None, database=None, derandomize=SCALE == 1, suppress_health_check=list(HealthCheck))


def _phantom(shape=(18, 20, 16)):
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    v = ((x / 0.7) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1).astype(np.float32) * 100
    v[(np.abs(x - 0.3) < 0.15) & (np.abs(y) < 0.2)] += 50
    return v


@pytest.fixture(scope="module")
def live(live_server):
    srv = live_server("fuzz", demo=False, env={"FVR_MAX_UPLOAD_MB": "4", "FVR_MAX_VOXELS": "1000000"})
    ids = {}
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        for name, shading in (("shaded", "true"), ("flat", "false")):
            r = c.post(
                "/api/volumes",
                params={"quality": "fast", "shading": shading},
                files={"file": (f"{name}.npy", _npy(_phantom() + (shading == "true")))},
            )
            assert r.status_code == 202, r.text
            ids[name] = r.json()["id"]
        for vid in ids.values():
            t0 = time.monotonic()
            while c.get(f"/api/volumes/{vid}").json()["status"] == "preparing":
                assert time.monotonic() - t0 < 120
                time.sleep(0.05)
            assert c.get(f"/api/volumes/{vid}").json()["status"] == "ready"
    return srv, ids


# ---------------------------------------------------------------------------- the view query space
VALID, INVALID, EDGE = "valid", "invalid", "edge"


def _num(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False).map(repr)


_BAD_FLOAT = st.sampled_from(["nan", "NaN", "inf", "-inf", "abc", "1,5", "0x10", "--1"])


def _param(valid, invalid, edge=None):
    """A parameter: absent, or (class, text)."""
    opts = [st.none(), st.tuples(st.just(VALID), valid), st.tuples(st.just(INVALID), invalid)]
    if edge is not None:
        opts.append(st.tuples(st.just(EDGE), edge))
    return st.one_of(*opts)


_angle = _param(
    _num(-3600, 3600),
    st.one_of(_BAD_FLOAT, _num(3600.001, 1e12), _num(-1e12, -3600.001)),
    st.sampled_from(["3600", "-3600", "0.0", "-0", "1e-300", "359.99999999"]),
)
_side = _param(
    st.integers(8, 160).map(str),
    st.one_of(
        st.integers(-10, 7).map(str), st.integers(2049, 10**7).map(str), st.just("12.5"), st.just("x"), st.just("nan")
    ),
)
_DIRS = [
    "right",
    "left",
    "top",
    "bottom",
    "front",
    "back",
    "top-right",
    "bottom-left",
    "front-top",
    "up",
    "viewer",
    "head",
]
_COLS = ["", ":ff3333", ":3f3", ":warm", ":cool", ":ffffff*2", ":#33ff33", ":red*0.5", ":blue*0"]
_light = st.builds(lambda d, c: d + c, st.sampled_from(_DIRS), st.sampled_from(_COLS)) | st.builds(
    lambda a, b, c: f"{a!r};{b!r};{c!r}", *[st.floats(-5, 5, allow_nan=False).filter(lambda x: abs(x) > 0.01)] * 3
)
_lights = _param(
    st.lists(_light, min_size=1, max_size=8).map(",".join),
    st.one_of(
        st.lists(_light, min_size=9, max_size=12).map(",".join),
        st.sampled_from(
            [
                "nowhere",
                "right:ggg",
                "up:12345",
                "right-left",
                "0;0;0",
                "1;2",
                "nan;1;1",
                "right:ff3333*-1",
                "right:ff3333*nan",
                "top:*",
                ":ff0000",
                "inf;0;0",
            ]
        ),
    ),
    st.sampled_from(
        [
            "1e308;1e308;1e308",
            "1e-308;0;0",
            "right:ff3333*100",
            ",right,",
            " right : red ",
            "right," * 8,
            "5e-324;5e-324;5e-324",
        ]
    ),
)
_window = _param(
    st.tuples(_num(-1e4, 1e4), st.floats(0.5, 1e4)).map(lambda t: f"{t[0]},{float(t[0]) + t[1]!r}")
    | st.just("auto")
    | st.just("AUTO"),
    st.sampled_from(["5,1", "1,1", "x", "1,2,3", "nan,1", "1,inf", ",", "auto,1"]),
    st.sampled_from(["-1e300,1e300", "0,1e-300", "1e-9,2e-9", " 0 , 10 "]),
)

QUERY = st.fixed_dictionaries(
    {
        "azimuth": _angle,
        "elevation": _angle,
        "roll": _angle,
        "size": _side,
        "width": _side,
        "height": _side,
        "zoom": _param(
            _num(0.05, 50),
            st.one_of(st.sampled_from(["0", "0.01", "51", "-1"]), _BAD_FLOAT),
            st.sampled_from(["0.05", "50"]),
        ),
        "depth_cue": _param(_num(0, 1), st.one_of(st.sampled_from(["-0.1", "1.5"]), _BAD_FLOAT)),
        "depth_cue_mode": _param(st.sampled_from(["linear", "sine"]), st.sampled_from(["cosine", "", "LINEAR "])),
        "ambient": _param(_num(0, 100), st.one_of(st.sampled_from(["-1", "101"]), _BAD_FLOAT), st.just("100")),
        "lights": _lights,
        "preview": _param(
            st.sampled_from(["true", "false", "1", "0", "yes", "off"]), st.sampled_from(["maybe", "2", ""])
        ),
        "window": _window,
        "gamma": _param(_num(0.05, 20), st.one_of(st.sampled_from(["0", "21", "-1"]), _BAD_FLOAT)),
        "invert": _param(st.sampled_from(["true", "false"]), st.sampled_from(["perhaps"])),
        "mode": _param(st.sampled_from(["line", "xray"]), st.sampled_from(["mip", "XRAY", ""])),
        "k": _param(_num(1e-3, 1e6), st.one_of(st.sampled_from(["0", "-1", "1e7"]), _BAD_FLOAT), st.just("1e6")),
        "quality": _param(st.integers(1, 100).map(str), st.sampled_from(["0", "101", "50.5", "q"])),
    }
)
FMT = st.sampled_from(
    [(VALID, "png"), (VALID, "jpg"), (VALID, "webp"), (INVALID, "gif"), (INVALID, "jpeg"), (INVALID, "PNG")]
)


@settings(max_examples=60 * SCALE, **SETTINGS)
@given(query=QUERY, fmt=FMT, which=st.sampled_from(["shaded", "flat"]))
def _check_view(query, fmt, which, srv, ids, client):
    params = {k: v[1] for k, v in query.items() if v is not None}
    classes = {v[0] for v in query.values() if v is not None} | {fmt[0]}
    lit = "lights" in params
    if lit and which == "flat" and query["lights"][0] == VALID:
        classes.add(INVALID)  # lights need a volume prepared with shading
    url = f"{srv.url}/api/volumes/{ids[which]}/view.{fmt[1]}"
    r = client.get(url, params=params)
    assert r.status_code < 500, (url, params, r.status_code, r.text[:300])
    if INVALID in classes:
        # a request with any invalid part is refused, whatever else it has
        assert r.status_code == 422, (params, fmt, which, r.status_code, r.text[:300])
    elif EDGE not in classes:
        assert r.status_code == 200, (params, fmt, which, r.status_code, r.text[:300])
    if r.status_code == 200:
        img = Image.open(io.BytesIO(r.content))
        img.load()
        assert img.format == {"png": "PNG", "jpg": "JPEG", "webp": "WEBP"}[fmt[1]]
        w, h = (int(n) for n in r.headers["x-fvr-size"].split("x"))
        assert img.size == (w, h)
        rgb = "ambient" in params or bool(params.get("lights", "").strip(" ,"))
        if fmt[1] == "webp" and not rgb:  # WebP has no grey mode: grey decodes as R = G = B
            assert img.mode == "RGB" and np.ptp(np.asarray(img).astype(int), axis=2).max() <= 8
        else:
            assert img.mode == ("RGB" if rgb else "L"), (img.mode, params)
        if EDGE not in classes:
            side = None
            if "size" in params:
                side = (int(params["size"]),) * 2
            elif "width" in params or "height" in params:
                wd = int(params.get("width", params.get("height")))
                ht = int(params.get("height", params.get("width")))
                side = (ht, wd)
            if side is not None:
                preview = params.get("preview", "false") in ("true", "1", "yes")
                want = tuple(math.ceil(s / 2) for s in side) if preview else side
                assert abs(h - want[0]) <= 1 and abs(w - want[1]) <= 1, (params, (h, w), want)
        lo, hi = (float(x) for x in r.headers["x-fvr-window"].split(","))
        assert math.isfinite(lo) and math.isfinite(hi)
    else:
        body = r.json()
        assert isinstance(body.get("detail"), str) and body["detail"] and "Traceback" not in r.text


def test_view_query_space_property(live):
    srv, ids = live
    with httpx.Client(timeout=60) as client:  # one client (a new one builds an SSL context: 40 ms)
        _check_view(srv=srv, ids=ids, client=client)
        assert srv.alive() and client.get(srv.url + "/api/health", timeout=30).status_code == 200


# ---------------------------------------------------------------------------- schemathesis
def test_openapi_fuzz_finds_no_server_error(live):
    schemathesis = pytest.importorskip("schemathesis")
    from schemathesis import GenerationMode

    srv, ids = live
    schema = schemathesis.openapi.from_url(srv.url + "/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    labels = sorted(op.label for op in ops)
    assert "POST /api/volumes" in labels and "GET /api/volumes/{vid}/view.{fmt}" in labels, labels
    seen = {}
    problems = []

    def run(op, mode, path_parameters=None, n=25):
        @settings(max_examples=n * SCALE, **SETTINGS)
        @given(case=op.as_strategy(generation_mode=mode, path_parameters=path_parameters))
        def inner(case):
            resp = case.call(base_url=srv.url, timeout=60)
            key = (op.label, mode.value, resp.status_code)
            seen[key] = seen.get(key, 0) + 1
            if resp.status_code >= 500:
                problems.append(
                    f"{op.label} {mode.value}: {resp.status_code} {resp.text[:200]}\n  {case.as_curl_command()}"
                )
            elif resp.status_code >= 400:
                ctype = resp.headers.get("content-type", "")
                ctype = ctype[0] if isinstance(ctype, list) else ctype
                assert ctype.startswith("application/json"), resp.headers
                assert isinstance(resp.json().get("detail"), str)

        try:
            inner()
        except Unsatisfiable:
            # an operation without parameters or body has no negative cases
            assert mode == GenerationMode.NEGATIVE, op.label
            seen[(op.label, mode.value, "none possible")] = 0

    for op in ops:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            if op.label == "DELETE /api/volumes/{vid}":
                run(op, mode, n=10)  # generated ids only: the fixture's volumes stay
            elif "{vid}" in op.path:
                run(op, mode, n=8)  # generated ids: the id's validation and the 404 (one path each)
                run(op, mode, path_parameters={"vid": ids["shaded"]}, n=30)
            elif op.method.upper() == "POST":
                run(op, mode, n=30)
            else:
                run(op, mode, n=10)
    summary = "\n".join(f"{k}: {v}" for k, v in sorted(seen.items(), key=str))
    print(summary)
    assert not problems, "\n".join(problems[:10])
    assert srv.alive()
    assert sum(v for (label, _, code), v in seen.items() if "view" in label and code == 200) > 0, summary
