"""Load on a live ``fvr serve`` (127.0.0.1 only): views per second and latency percentiles for
1, 4 and 16 concurrent clients, a status poll issued while renders run, frame-cache hits, and
the latency of views while another volume is uploaded and prepared.

    python -m bench.load                 # ~5 min: the demo CT head and the Stanford CT head
    python -m bench.load --quick         # seconds: a smoke run
    python -m bench.load --duration 20 --clients 1,4,16 --volumes demo,cthead

Every client is a thread with its own keep-alive ``http.client`` connection and a bounded loop
(a deadline and a request cap).  Each request carries fresh random angles, so the frame cache
never answers; cache hits are measured apart.  Output: ``bench/out/load.json`` and ``load.md``
(``load-quick.*`` with --quick).
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import re
import sys
import tempfile
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np

from bench import common

GOALS = {
    "png512_p50_ms_1_client": 30.0,
    "views_per_s_4_clients": 40.0,
    "status_p95_ms_16_clients": 20.0,
}
#: views while another volume is uploaded and prepared: their p95 at most this many times the p95
#: before, or UPLOAD_P95_FLOOR_MS (a bound the suite asserted until 2026-12-21: a timing, so here)
UPLOAD_P95_RATIO = 6.0
UPLOAD_P95_FLOOR_MS = 250.0
KINDS = {
    "png512": ("png", {"size": 512}),  # a full frame, as on release of the mouse
    "preview256": ("jpg", {"size": 512, "preview": "true"}),  # a 256² JPEG, as while dragging
}
MAX_REQUESTS_PER_CLIENT = 200_000


# ---------------------------------------------------------------------------- HTTP
class Client:
    """One keep-alive connection to 127.0.0.1 (reconnects after an error)."""

    def __init__(self, port: int, timeout: float = 60.0):
        self.port, self.timeout = port, timeout
        self.conn = None

    def get(self, path: str) -> tuple[int, bytes, dict]:
        for attempt in (0, 1):
            if self.conn is None:
                self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=self.timeout)
            try:
                self.conn.request("GET", path)
                r = self.conn.getresponse()
                body = r.read()
                return r.status, body, {k.lower(): v for k, v in r.getheaders()}
            except (http.client.HTTPException, OSError):
                self.conn.close()
                self.conn = None
                if attempt:
                    raise
        raise RuntimeError("unreachable")

    def close(self):
        if self.conn is not None:
            self.conn.close()


def _pct(values_ms, q):
    return float(np.percentile(values_ms, q)) if len(values_ms) else float("nan")


def _summary(lat_s, errors, seconds):
    ms = np.asarray(lat_s) * 1e3
    return {
        "requests": int(len(ms)),
        "errors": int(errors),
        "per_s": round(len(ms) / seconds, 2),
        "p50_ms": round(_pct(ms, 50), 2),
        "p95_ms": round(_pct(ms, 95), 2),
        "p99_ms": round(_pct(ms, 99), 2),
        "max_ms": round(float(ms.max()), 2) if len(ms) else float("nan"),
    }


def _timing(headers) -> tuple[float, float]:
    m = re.search(r"render;dur=([\d.]+).*encode;dur=([\d.]+)", headers.get("server-timing", ""))
    return (float(m.group(1)), float(m.group(2))) if m else (float("nan"), float("nan"))


def _view_path(vid, kind, rng):
    fmt, base = KINDS[kind]
    q = dict(
        base,
        azimuth=f"{rng.uniform(-180, 180):.6f}",
        elevation=f"{rng.uniform(-90, 90):.6f}",
        roll=f"{rng.uniform(-180, 180):.6f}",
    )
    return f"/api/volumes/{vid}/view.{fmt}?{urllib.parse.urlencode(q)}"


def run_load(port, vid, kind, clients, seconds, seed=0, status_every=0.05, fixed_path=None):
    """``clients`` threads render views of ``vid`` for ``seconds``; a probe polls the status."""
    lats = [[] for _ in range(clients)]
    errs = [0] * clients
    timing = [[] for _ in range(clients)]
    status_lat, status_err = [], [0]
    start = threading.Barrier(clients + 2)
    stop_at = [0.0]

    def worker(i):
        rng = np.random.default_rng([seed, i])
        c = Client(port)
        start.wait()
        n = 0
        while time.perf_counter() < stop_at[0] and n < MAX_REQUESTS_PER_CLIENT:
            path = fixed_path or _view_path(vid, kind, rng)
            t = time.perf_counter()
            try:
                code, body, h = c.get(path)
            except Exception:
                errs[i] += 1
                continue
            dt = time.perf_counter() - t
            n += 1
            if code != 200 or not body:
                errs[i] += 1
            else:
                lats[i].append(dt)
                timing[i].append(_timing(h))
        c.close()

    def probe():
        c = Client(port)
        start.wait()
        time.sleep(0.2)  # let the renders get going
        while time.perf_counter() < stop_at[0] - 0.1:
            t = time.perf_counter()
            try:
                code, body, _ = c.get(f"/api/volumes/{vid}")
                ok = code == 200 and json.loads(body)["status"] == "ready"
            except Exception:
                ok = False
            if ok:
                status_lat.append(time.perf_counter() - t)
            else:
                status_err[0] += 1
            time.sleep(status_every)
        c.close()

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(clients)]
    threads.append(threading.Thread(target=probe, daemon=True))
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + seconds + 0.5  # set before the barrier opens
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join(seconds + 120)
    wall = time.perf_counter() - t0
    all_lat = [x for l in lats for x in l]
    out = _summary(all_lat, sum(errs), wall)
    out.update(kind=kind, clients=clients, seconds=round(wall, 2))
    tm = np.array([x for t in timing for x in t]) if any(timing) else np.zeros((0, 2))
    out["server_render_ms_p50"] = round(float(np.nanmedian(tm[:, 0])), 2) if len(tm) else None
    out["server_encode_ms_p50"] = round(float(np.nanmedian(tm[:, 1])), 2) if len(tm) else None
    out["status"] = _summary(status_lat, status_err[0], wall)
    return out


# ---------------------------------------------------------------------------- volumes
def _npy_bytes(v) -> bytes:
    bio = io.BytesIO()
    np.save(bio, v)
    return bio.getvalue()


def _post(port, path, data: bytes, filename: str, timeout=600) -> dict:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request(
            "POST",
            f"{path}&filename={urllib.parse.quote(filename)}",
            body=data,
            headers={"Content-Type": "application/octet-stream"},
        )
        r = conn.getresponse()
        body = r.read()
        if r.status != 202:
            raise RuntimeError(f"upload {filename}: {r.status} {body[:300]!r}")
        return json.loads(body)
    finally:
        conn.close()


def _wait_ready(port, vid, timeout=900) -> dict:
    c = Client(port)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < timeout:
            code, body, _ = c.get(f"/api/volumes/{vid}")
            rec = json.loads(body)
            if rec["status"] != "preparing":
                if rec["status"] != "ready":
                    raise RuntimeError(f"{vid}: {rec}")
                return rec
            time.sleep(0.05)
    finally:
        c.close()
    raise RuntimeError(f"{vid} not ready after {timeout} s")


def _volume(name: str, quick: bool):
    """(file bytes, file name, query) for a named volume, or None when its data is absent."""
    if name == "demo":
        return None  # the server prepares it at start
    if name == "cthead":
        v = common.load_cthead()
        return None if v is None else (_npy_bytes(v.astype(np.uint16)), "cthead.npy", "quality=balanced&shading=true")
    if name == "bonsai":
        f = common.DATA / "bonsai_256x256x256_uint8.nrrd"
        return None if not f.exists() else (f.read_bytes(), f.name, "quality=balanced&shading=true")
    if name == "synthetic":
        n = 48 if quick else 160
        v = (np.random.default_rng(5).random((n, n, n)) * 1000).astype(np.float32)
        return _npy_bytes(v), f"synthetic{n}.npy", "quality=balanced&shading=true"
    raise SystemExit(f"unknown volume {name!r}: demo, cthead, bonsai or synthetic")


# ---------------------------------------------------------------------------- upload while serving
def upload_while_serving(port, vid, payload, seconds_before, clients=2, seed=7):
    """p95 of 512² PNG views of ``vid`` before, and while ``payload`` is uploaded and prepared."""
    before = run_load(port, vid, "png512", clients, seconds_before, seed=seed)
    data, filename, query = payload
    lats, errs, done = [], [0], threading.Event()
    info = {}

    def viewer(i):
        rng = np.random.default_rng([seed, 100 + i])
        c = Client(port)
        while not done.is_set():
            t = time.perf_counter()
            try:
                code, body, _ = c.get(_view_path(vid, "png512", rng))
                if code == 200:
                    lats.append(time.perf_counter() - t)
                else:
                    errs[0] += 1
            except Exception:
                errs[0] += 1
        c.close()

    threads = [threading.Thread(target=viewer, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    t0 = time.perf_counter()
    rec = _post(port, f"/api/volumes?{query}", data, filename)
    info["upload_s"] = round(time.perf_counter() - t0, 2)
    rec = _wait_ready(port, rec["id"])
    info["upload_and_prepare_s"] = round(time.perf_counter() - t0, 2)
    done.set()
    for t in threads:
        t.join(120)
    during = _summary(lats, errs[0], time.perf_counter() - t0)
    return {
        "volume": filename,
        "bytes": len(data),
        "shape": rec["shape"],
        "prepare_seconds": rec["prepare_seconds"],
        "clients": clients,
        "before": before,
        "during": during,
        **info,
    }


# ---------------------------------------------------------------------------- main
def _rss_mib(pid) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.split("\n\n")[0])
    common.add_common_args(ap)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per (volume, kind, clients) run")
    ap.add_argument("--clients", default="1,4,16")
    ap.add_argument("--volumes", default="demo,cthead", help="demo, cthead, bonsai, synthetic (comma-separated)")
    ap.add_argument("--upload", default="bonsai", help="the volume uploaded while views are served ('' to skip)")
    ap.add_argument("--layer", default=None, help="NUMBA_THREADING_LAYER for the server (default: the core's choice)")
    args = ap.parse_args(argv)
    if args.quick:
        args.duration = min(args.duration, 1.5)
        args.clients = "1,4"
        args.volumes = "demo"
        args.upload = "synthetic"
    clients = [int(c) for c in args.clients.split(",") if c]
    sys.path.insert(0, str(common.ROOT))
    from fvr_numba.testing.live import LiveServer

    mach = common.machine_now()
    quiet = {"skipped": True} if args.quick else common.wait_for_quiet(max_wait=90)
    env = {"FVR_MAX_UPLOAD_MB": "512"}
    if args.layer:
        env["NUMBA_THREADING_LAYER"] = args.layer
    results = {
        "machine": mach,
        "quiet": quiet,
        "command": "python -m bench.load"
        + (" " + " ".join(argv) if argv else (" " + " ".join(sys.argv[1:]) if sys.argv[1:] else "")),
        "goals": GOALS,
        "duration_s": args.duration,
        "runs": [],
        "cache_hits": [],
        "upload_while_serving": None,
    }
    with tempfile.TemporaryDirectory(prefix="fvr-load-") as tmp:
        srv = LiveServer(Path(tmp) / "data", env=env).start()
        try:
            c = Client(srv.port)
            health = json.loads(c.get("/api/health")[1])
            results["server"] = {
                "threading_layer": health["threading_layer"],
                "warm_seconds": health["warm_seconds"],
                "version": health["version"],
                "rss_mib_start": round(_rss_mib(srv.proc.pid), 1),
            }
            vids = {}
            for name in args.volumes.split(","):
                if name == "demo":
                    vids[name] = health["demo"]
                    continue
                payload = _volume(name, args.quick)
                if payload is None:
                    print(f"skipping {name}: its data is not in {common.DATA}", flush=True)
                    continue
                rec = _post(srv.port, f"/api/volumes?{payload[2]}", payload[0], payload[1])
                vids[name] = _wait_ready(srv.port, rec["id"])["id"]
            for name, vid in vids.items():
                rec = json.loads(c.get(f"/api/volumes/{vid}")[1])
                for kind in KINDS:
                    run_load(srv.port, vid, kind, 1, min(1.0, args.duration))  # warm: page cache, threads
                    for n in clients:
                        r = run_load(srv.port, vid, kind, n, args.duration, seed=n)
                        r.update(volume=name, shape=rec["shape"], quality=rec["quality"])
                        results["runs"].append(r)
                        print(
                            f"{name:8s} {kind:10s} {n:2d} clients: {r['per_s']:7.1f} views/s  p50 {r['p50_ms']:6.1f}  "
                            f"p95 {r['p95_ms']:6.1f}  p99 {r['p99_ms']:6.1f} ms  errors {r['errors']}  "
                            f"status p95 {r['status']['p95_ms']:.1f} ms",
                            flush=True,
                        )
                # frame-cache hits: the same request over and over
                fmt, base = KINDS["png512"]
                path = f"/api/volumes/{vid}/view.{fmt}?{urllib.parse.urlencode(dict(base, azimuth=30, elevation=15))}"
                h = run_load(srv.port, vid, "png512", 4, min(5.0, args.duration), fixed_path=path)
                h.update(volume=name, kind="png512 (frame-cache hit)")
                results["cache_hits"].append(h)
                print(
                    f"{name:8s} cache hit   4 clients: {h['per_s']:7.1f} views/s  p50 {h['p50_ms']:.1f} ms", flush=True
                )
            results["server"]["rss_mib_after_views"] = round(_rss_mib(srv.proc.pid), 1)
            if args.upload and "demo" in vids:
                payload = _volume(args.upload, args.quick)
                if payload is not None:
                    u = upload_while_serving(srv.port, vids["demo"], payload, min(10.0, args.duration))
                    results["upload_while_serving"] = u
                    print(
                        f"upload {u['volume']} while serving: view p95 before {u['before']['p95_ms']:.1f} ms, "
                        f"during {u['during']['p95_ms']:.1f} ms (prepare {u['prepare_seconds']} s)",
                        flush=True,
                    )
            c.close()
            results["server"]["alive"] = srv.alive()
        finally:
            srv.stop()
    common.finish(mach)
    results["verdicts"] = _verdicts(results)
    name = "load-quick" if args.quick else "load"
    p = common.save_to(args.out, name, results, _markdown(results))
    print(f"wrote {p}", flush=True)
    return 0


def _find(results, volume, kind, clients):
    for r in results["runs"]:
        if r["volume"] == volume and r["kind"] == kind and r["clients"] == clients:
            return r
    return None


def _verdicts(results) -> dict:
    out = {}
    vols = sorted({r["volume"] for r in results["runs"]})
    for v in vols:
        one = _find(results, v, "png512", 1)
        four = _find(results, v, "png512", 4)
        four_p = _find(results, v, "preview256", 4)
        heavy = [
            r
            for r in results["runs"]
            if r["volume"] == v and r["clients"] == max(x["clients"] for x in results["runs"])
        ]
        d = {}
        if one:
            d["png512_p50_ms_1_client"] = [
                one["p50_ms"],
                common.verdict(one["p50_ms"], GOALS["png512_p50_ms_1_client"]),
            ]
        if four:
            d["views_per_s_4_clients (png512)"] = [
                four["per_s"],
                common.verdict(four["per_s"], GOALS["views_per_s_4_clients"], le=False),
            ]
        if four_p:
            d["views_per_s_4_clients (preview256)"] = [
                four_p["per_s"],
                common.verdict(four_p["per_s"], GOALS["views_per_s_4_clients"], le=False),
            ]
        if heavy:
            worst = max(r["status"]["p95_ms"] for r in heavy)
            d[f"status_p95_ms_{heavy[0]['clients']}_clients"] = [
                worst,
                common.verdict(worst, GOALS["status_p95_ms_16_clients"]),
            ]
        errors = sum(r["errors"] + r["status"]["errors"] for r in results["runs"] if r["volume"] == v)
        d["errors"] = [errors, "met" if errors == 0 else "MISSED"]
        out[v] = d
    u = results.get("upload_while_serving")
    if u:
        bound = max(UPLOAD_P95_RATIO * u["before"]["p95_ms"], UPLOAD_P95_FLOOR_MS)
        out["upload while serving"] = {
            f"view p95 ms during (<= max({UPLOAD_P95_RATIO:g} x before, {UPLOAD_P95_FLOOR_MS:g}))": [
                u["during"]["p95_ms"],
                common.verdict(u["during"]["p95_ms"], bound),
            ],
            "errors": [u["during"]["errors"], "met" if u["during"]["errors"] == 0 else "MISSED"],
        }
    return out


def _markdown(results) -> str:
    m = results["machine"]
    s = common.header_md("Load: a live server, 1-16 concurrent clients", results["command"], m)
    s += (
        f"Server: threading layer `{results['server']['threading_layer']}`, {results['duration_s']:g} s per run, "
        f"random angles on every request (no frame-cache hits); the status probe polls `GET /api/volumes/{{id}}` "
        f"every 50 ms during each run.  Quiet machine before the start: {results['quiet']}.\n\n"
    )
    rows = []
    for r in results["runs"]:
        rows.append(
            {
                "volume": f"{r['volume']} {tuple(r['shape'])}",
                "kind": r["kind"],
                "clients": r["clients"],
                "views/s": r["per_s"],
                "p50": r["p50_ms"],
                "p95": r["p95_ms"],
                "p99": r["p99_ms"],
                "render p50": r["server_render_ms_p50"],
                "encode p50": r["server_encode_ms_p50"],
                "status p50": r["status"]["p50_ms"],
                "status p95": r["status"]["p95_ms"],
                "status p99": r["status"]["p99_ms"],
                "errors": r["errors"] + r["status"]["errors"],
            }
        )
    s += common.md_table(rows, list(rows[0]) if rows else [], None) if rows else "(no runs)\n"
    s += "\nLatencies in ms (client side, keep-alive connections); render/encode: the server's own Server-Timing.\n\n"
    if results["cache_hits"]:
        s += (
            "Frame-cache hits (the same request repeated, 4 clients): "
            + "; ".join(
                f"{h['volume']}: {h['per_s']:.0f} views/s, p50 {h['p50_ms']:.1f} ms" for h in results["cache_hits"]
            )
            + ".\n\n"
        )
    u = results.get("upload_while_serving")
    if u:
        s += (
            f"Upload while serving: {u['clients']} clients viewing the demo (512² PNG) while `{u['volume']}` "
            f"({u['bytes'] / 2**20:.1f} MiB, shape {tuple(u['shape'])}) is uploaded and prepared "
            f"(upload {u['upload_s']} s, preparation {u['prepare_seconds']} s): view p95 {u['before']['p95_ms']:.1f} ms "
            f"before, {u['during']['p95_ms']:.1f} ms during (p50 {u['before']['p50_ms']:.1f} -> {u['during']['p50_ms']:.1f} ms, "
            f"{u['during']['errors']} errors).\n\n"
        )
    s += "Goals:\n\n"
    for v, d in results["verdicts"].items():
        s += f"* {v}: " + "; ".join(f"{k} = {val[0]:.4g} ({val[1]})" for k, val in d.items()) + "\n"
    return s


if __name__ == "__main__":
    sys.exit(main())
