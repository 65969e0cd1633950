"""The live server attacked (issue 23): every bound measured on a real ``fvr serve``.

    python -m bench.attack            # the attacks of issue 23, ~15-25 min on 2 shared cores
    python -m bench.attack --quick    # a few cheap attacks (the smoke test), about a minute
    python -m bench.attack --server-env MALLOC_MMAP_THRESHOLD_=1048576   # the server's allocator tuned

A :class:`fvr_numba.testing.live.LiveServer` subprocess runs with ``FVR_MEMORY_MB=600`` and
``FVR_TOKEN`` set.  First its fixed overhead is measured: its VmHWM after start-up, the demo
ready and a warm-up (plain, lit, npy, preview and turntable requests), idle.  Then, per attack,
VmHWM is reset (``echo 5 > /proc/PID/clear_refs``) and the table reports the status codes, the
seconds, the peak RSS (VmHWM) and whether it stayed within 600 MB plus that overhead, and what a
canary client saw meanwhile: a small view of the demo (fresh angles, so never from the frame
cache) every 0.5 s on its own keep-alive connection, which must keep answering 200.  Reference
views (the demo and the uploaded volumes) are taken before the attacks; at the end a restart of
the same data directory must serve them byte-identical.

An attack "held" when every status is one it may answer (``expect``), the peak stayed within the
bound, the server is alive and the canary got only 200s.  The output is ``bench/out/attack.json``
and ``attack.md`` (``attack-quick.*`` with --quick, ``*-env.*`` with --server-env).  Not a timing benchmark: seconds are given
to show that nothing waits for long, on a machine others share.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import http.client
import io
import json
import multiprocessing
import os
import resource
import select
import signal
import socket
import struct
import tempfile
import termios
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np

from bench import common

MEMORY_MB = 600
TOKEN = "attack-token-7f3a"
MiB = 1 << 20
GiB = 1 << 30
REFUSED = {400, 413, 422}  # what a hostile upload may be answered
CANARY_EVERY = 0.5


# ---------------------------------------------------------------------------- HTTP
def call(port, method, path, body=None, headers=None, timeout=300.0) -> dict:
    """One request on a fresh connection: ``status`` (an int, or the exception's name), ``body``,
    ``headers`` (lower-case names) and ``seconds``."""
    t0 = time.monotonic()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        data = r.read()
        out = {"status": r.status, "body": data, "headers": {k.lower(): v for k, v in r.getheaders()}}
    except (OSError, http.client.HTTPException) as exc:
        out = {"status": type(exc).__name__, "body": b"", "headers": {}}
    finally:
        conn.close()
    out["seconds"] = round(time.monotonic() - t0, 3)
    return out


def detail(r: dict) -> str:
    """The error message of an answer (its JSON ``detail``, or the start of its text)."""
    try:
        return str(json.loads(r["body"])["detail"])[:160]
    except (ValueError, KeyError, TypeError):
        return r["body"][:160].decode("latin-1")


def post(port, name, data: bytes, timeout=600.0, **params) -> dict:
    """An upload (raw body, the bearer token) with its query ``params``."""
    q = urllib.parse.urlencode(dict(params, filename=name))
    headers = {"Content-Type": "application/octet-stream", "Authorization": f"Bearer {TOKEN}"}
    return call(port, "POST", f"/api/volumes?{q}", body=data, headers=headers, timeout=timeout)


def get(port, path, timeout=300.0, **params) -> dict:
    q = urllib.parse.urlencode(params)
    return call(port, "GET", f"{path}?{q}" if q else path, timeout=timeout)


def wait_ready(port, vid, timeout=900.0, parts=True) -> dict:
    """Poll a volume until it is no longer preparing (and its gradient part is done); its record."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        r = get(port, f"/api/volumes/{vid}", timeout=30)
        if r["status"] == 200:
            rec = json.loads(r["body"])
            pending = rec["shading"] and not rec["parts"]["shading"] and rec.get("shading_error") is None
            if rec["status"] != "preparing" and not (parts and rec["status"] == "ready" and pending):
                return rec
        time.sleep(0.2)
    raise RuntimeError(f"volume {vid} still preparing after {timeout} s")


def npy_bytes(v) -> bytes:
    bio = io.BytesIO()
    np.save(bio, v)
    return bio.getvalue()


def volume_path(vid, kind="view.png") -> str:
    return f"/api/volumes/{vid}/{kind}"


# ---------------------------------------------------------------------------- the server process
class Server:
    """The ``fvr serve`` subprocess under attack: start, restart, and its memory from /proc."""

    def __init__(self, data_dir: Path, quick: bool, extra_env: dict | None = None):
        env = {"FVR_MEMORY_MB": str(MEMORY_MB), "FVR_TOKEN": TOKEN, **(extra_env or {})}
        from fvr_numba.testing.live import LiveServer

        self.live = LiveServer(data_dir, env=env, demo=True, startup_timeout=600)
        self.quick = quick
        self.starts: list[dict] = []
        self.restarting = threading.Event()  # set while stopped for a restart (the canary waits)

    @property
    def port(self) -> int:
        return self.live.port

    @property
    def pid(self) -> int:
        return self.live.proc.pid

    def start(self) -> dict:
        """Start it, wait for the demo and warm it up; the start-up's seconds and VmHWM."""
        t0 = time.monotonic()
        self.live.start()
        health = json.loads(get(self.port, "/api/health")["body"])
        self.demo = health["demo"]
        wait_ready(self.port, self.demo)
        started = time.monotonic() - t0
        warm = self.warm_up()
        time.sleep(0.5 if self.quick else 2.0)  # idle
        info = {
            "start_s": round(started, 1),
            "warm_up_s": round(warm, 1),
            "overhead_bytes": self.status("VmHWM"),
            "idle_rss_bytes": self.status("VmRSS"),
            "fds": self.fds(),
            "limits": health["limits"],
        }
        self.overhead = info["overhead_bytes"]
        self.starts.append(info)
        return info

    def warm_up(self) -> float:
        """Every kind of request once (its kernels compiled or loaded from the cache)."""
        t0 = time.monotonic()
        for kind, q in (
            ("view.png", {"size": 256}),
            ("view.png", {"size": 256, "lights": "top", "ambient": 0.2}),
            ("view.npy", {"size": 128}),
            ("view.jpg", {"size": 256, "preview": "true"}),
            ("view.png", {"size": 256, "zoom": 8}),  # the window path
            ("turntable.gif", {"n": 4, "size": 64}),
        ):
            r = get(self.port, volume_path(self.demo, kind), **q)
            if r["status"] != 200:
                raise RuntimeError(f"warm-up {kind} {q}: {r['status']} {detail(r)}")
        return time.monotonic() - t0

    def stop(self) -> float:
        """SIGTERM and wait; the seconds to exit."""
        t0 = time.monotonic()
        self.live.stop()
        return time.monotonic() - t0

    def restart(self) -> dict:
        self.restarting.set()
        try:
            took = self.stop()
            info = self.start()
        finally:
            self.restarting.clear()
        info["stop_s"] = round(took, 2)
        return info

    # -------------------------------------------------------------- /proc
    def status(self, key: str) -> int:
        """A field of /proc/PID/status in bytes (VmHWM, VmRSS); 0 once the process is gone."""
        try:
            for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
        except OSError:
            pass
        return 0

    def reset_peak(self) -> None:
        Path(f"/proc/{self.pid}/clear_refs").write_text("5")

    def fds(self) -> int:
        try:
            return len(os.listdir(f"/proc/{self.pid}/fd"))
        except OSError:
            return -1

    @property
    def bound(self) -> int:
        return MEMORY_MB * MiB + self.overhead


# ---------------------------------------------------------------------------- the canary
class Canary:
    """Another client: a 64-pixel view of the demo every :data:`CANARY_EVERY` s on one
    keep-alive connection (reopened after an error), each with fresh angles."""

    def __init__(self, server: Server):
        self.server = server
        self.rng = np.random.default_rng(7)
        self.samples: list[tuple[object, float]] = []
        self.timeline: list[tuple[float, object, float]] = []  # (s since the start, status, ms)
        self.paused = 0  # rounds skipped while the server restarted
        self._stop = threading.Event()
        self._thread = None
        self.conn = None

    def __enter__(self):
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(120)
        if self.conn is not None:
            self.conn.close()

    def _loop(self):
        start = time.monotonic()
        while not self._stop.is_set():
            t0 = time.monotonic()
            if self.server.restarting.is_set():  # nobody is there to answer: not a failure
                self.paused += 1
                if self.conn is not None:
                    self.conn.close()
                self.conn = None
            else:
                status, took = self._one()
                self.samples.append((status, took))
                self.timeline.append((round(t0 - start, 2), status, round(took * 1e3, 1)))
            self._stop.wait(max(0.0, CANARY_EVERY - (time.monotonic() - t0)))

    def _one(self):
        az, el = self.rng.uniform(-180, 180), self.rng.uniform(-80, 80)
        path = volume_path(self.server.demo) + f"?size=64&azimuth={az:.5f}&elevation={el:.5f}"
        t0 = time.monotonic()
        try:
            if self.conn is None:
                self.conn = http.client.HTTPConnection("127.0.0.1", self.server.port, timeout=60)
            self.conn.request("GET", path)
            r = self.conn.getresponse()
            r.read()
            status = r.status
        except (OSError, http.client.HTTPException) as exc:
            status = type(exc).__name__
            if self.conn is not None:
                self.conn.close()
            self.conn = None
        return status, time.monotonic() - t0

    def summary(self) -> dict:
        codes: dict = {}
        for s, _ in self.samples:
            codes[str(s)] = codes.get(str(s), 0) + 1
        ms = np.array([t for _, t in self.samples]) * 1e3
        return {
            "requests": len(self.samples),
            "statuses": codes,
            "all_200": bool(self.samples) and all(s == 200 for s, _ in self.samples),
            "p50_ms": round(float(np.median(ms)), 1) if len(ms) else None,
            "max_ms": round(float(ms.max()), 1) if len(ms) else None,
            "paused_rounds": self.paused,
            # the slowest answers: (s since the attack's start, status, ms)
            "slowest": sorted(self.timeline, key=lambda x: -x[2])[:5],
        }


# ---------------------------------------------------------------------------- running an attack
def run_attack(server: Server, name: str, what: str, fn, canary: bool = True) -> dict:
    """Reset the peak, run ``fn(server)`` (a dict: ``statuses`` [(label, status)], ``expect``,
    optional ``ok`` and notes) with the canary, and measure."""
    print(f"-- {name}: {what}", flush=True)
    built = None
    if hasattr(fn, "build"):  # the hostile upload crafted first, outside the attack's time and peak
        t0 = time.monotonic()
        fn.payload = fn.build()
        built = {"payload_bytes": len(fn.payload), "craft_s": round(time.monotonic() - t0, 1)}
    server.reset_peak()
    rss_start = server.status("VmRSS")  # memory kept from before (the allocator's included)
    t0 = time.monotonic()
    can = Canary(server) if canary else contextlib.nullcontext()
    with can:
        try:
            out = fn(server)
        except Exception as exc:  # the row says what broke; the bench goes on
            out = {"statuses": [("error", f"{type(exc).__name__}: {exc}"[:300])], "expect": set(), "ok": False}
    seconds = time.monotonic() - t0
    peak = out.pop("peak_bytes", None) or server.status("VmHWM")
    expect = out.pop("expect")
    statuses = out.pop("statuses")
    ok_status = all(s in expect for _, s in statuses)
    alive = server.live.alive() or out.pop("may_exit", False)
    row = {
        "attack": name,
        "what": what,
        "statuses": [[label, s] for label, s in statuses],
        "expected": sorted(map(str, expect)),
        "seconds": round(seconds, 1),
        "rss_at_start_bytes": int(rss_start),
        "peak_rss_bytes": int(peak),
        "bound_bytes": int(server.bound),
        "within_bound": bool(peak <= server.bound),
        "alive": bool(alive),
        "canary": can.summary() if canary else None,
    }
    if rss_start > server.bound:
        row["note_start"] = "started above the bound: memory the allocator kept from the attack before"
    row.update(out)
    if built:
        row.update(built)
        fn.payload = None
    checks = [ok_status, row["within_bound"], alive, row.pop("ok", True)]
    if canary:
        checks.append(row["canary"]["all_200"])
    row["held"] = all(checks)
    print(
        f"   {'held' if row['held'] else 'BROKEN'}: {_short(statuses)}; {seconds:.1f} s; "
        f"peak {peak / MiB:.0f} MB (bound {server.bound / MiB:.0f}); canary {row['canary']}",
        flush=True,
    )
    return row


def _short(statuses) -> str:
    """'200', '400 x 45', 'npy 422, list 200' or 'lit unread 422 x 6' (runs of one label, its
    trailing number dropped, and one status counted); beyond six runs, each status counted."""
    import re

    runs: list[list] = []
    for label, status in statuses:
        base = re.sub(r" \d+$", "", str(label))
        if runs and runs[-1][0] == base and runs[-1][1] == status:
            runs[-1][2] += 1
        else:
            runs.append([base, status, 1])
    if len(runs) > 6:  # too many to read: each status counted
        counts: dict = {}
        for _, st, n in runs:
            counts[str(st)] = counts.get(str(st), 0) + n
        bases = {b for b, _, _ in runs}
        head = f"{bases.pop()}: " if len(bases) == 1 else ""
        return head + ", ".join(f"{st} x {n}" if n > 1 else st for st, n in counts.items())
    return ", ".join(f"{b + ' ' if b else ''}{st}{f' x {n}' if n > 1 else ''}" for b, st, n in runs)


# ---------------------------------------------------------------------------- the attacks: renders
def attack_zoom_view(size):
    def fn(srv):
        r = get(srv.port, volume_path(srv.demo), size=size, zoom=50)
        return {
            "statuses": [("", r["status"])],
            "expect": {200, 422},
            "plan": r["headers"].get("x-fvr-plan"),
            "admitted_bytes": r["headers"].get("x-fvr-memory"),
        }

    return fn


def attack_zoom_turntable(srv):
    r = get(srv.port, volume_path(srv.demo, "turntable.gif"), n=2, size=1024, zoom=50)
    note = detail(r) if r["status"] != 200 else f"{len(r['body']):,} bytes"
    return {"statuses": [("", r["status"])], "expect": {200, 422}, "note": note}


def attack_pixel_size(vid):
    def fn(srv):
        r = get(srv.port, volume_path(vid), pixel_size=0.0101, size=512)
        return {
            "statuses": [("", r["status"])],
            "expect": {200, 422},
            "plan": r["headers"].get("x-fvr-plan"),
            "note": detail(r) if r["status"] != 200 else "",
        }

    return fn


def _peek_status(s: socket.socket) -> object:
    """The status of the answer waiting in ``s`` (read with MSG_PEEK: nothing is consumed), or
    None while nothing has arrived."""
    s.settimeout(0.0)  # a socket with a timeout would wait for data despite MSG_DONTWAIT
    try:
        head = s.recv(12, socket.MSG_PEEK | socket.MSG_DONTWAIT)
    except BlockingIOError:
        return None
    except OSError as exc:
        return type(exc).__name__
    if not head:
        return "closed"
    return int(head[9:12]) if head.startswith(b"HTTP/1.1 ") and len(head) >= 12 else head[:12].decode("latin-1")


def _queued(s: socket.socket) -> int:
    buf = fcntl.ioctl(s.fileno(), termios.FIONREAD, b"\0\0\0\0")
    return struct.unpack("i", buf)[0]


def _unread(srv, vid, query: str, label: str, n: int = 6, keep: list | None = None) -> dict:
    """``n`` clients ask for ``view.npy?QUERY`` (each its own angle) and never read: wait until each
    answer has begun to arrive (or 180 s), hold them 3 s more, then the statuses (peeked, nothing
    read), the peak meanwhile and the bytes waiting at the clients."""
    socks = []
    for k in range(n):
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=30)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 10)
        path = f"{volume_path(vid, 'view.npy')}?{query}&azimuth={7 * k}"
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: a\r\n\r\n".encode())
        socks.append(s)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 180 and not all(_peek_status(s) is not None for s in socks):
        time.sleep(0.25)
    time.sleep(3.0)  # the answers sit in the server's buffers, unread
    out = {
        "statuses": [(f"{label} {k}", _peek_status(s)) for k, s in enumerate(socks)],
        "peak": srv.status("VmHWM"),
        "queued": [_queued(s) for s in socks],
        "wait_s": round(time.monotonic() - t0, 1),
    }
    if keep is not None:  # the caller closes them
        keep.extend(socks)
        return out
    for s in socks:
        s.close()
    return out


def attack_default_size(srv):
    """A 16^3 upload whose smallest spacing makes its diagonal thousands of pixels; view.npy with
    no size from six clients that never read (lit, then plain: the largest body admitted), then
    a lit zoom=50 there."""
    v = common.quick_volume(16)
    up = post(srv.port, "thin.npy", npy_bytes(v), spacing="0.00277,1,1", quality="fast")
    statuses = [("upload", up["status"])]
    if up["status"] != 202:
        return {"statuses": statuses, "expect": {202}, "note": detail(up)}
    rec = wait_ready(srv.port, json.loads(up["body"])["id"])
    vid = rec["id"]
    THIN["id"] = vid  # for attack_unread
    lit = _unread(srv, vid, "lights=top", "lit unread")
    plain = _unread(srv, vid, "elevation=10", "plain unread")
    zoom = get(srv.port, volume_path(vid, "view.npy"), lights="top", zoom=50)
    return {
        "statuses": statuses + lit["statuses"] + plain["statuses"] + [("lit zoom=50", zoom["status"])],
        "expect": {200, 202, 422, 503},
        "record_default_size": rec["default_size"],
        "peak_while_unread_bytes": max(lit["peak"], plain["peak"]),
        "bytes_queued_at_clients": {"lit": lit["queued"], "plain": plain["queued"]},
        "zoom_note": detail(zoom) if zoom["status"] != 200 else zoom["headers"].get("x-fvr-plan"),
    }


#: The 16^3 volume of attack_default_size (its default view is 2048^2: a 16 MB view.npy).
THIN: dict = {}


def attack_unread(n: int):
    """``n`` clients ask for the largest plain answer (view.npy, no size: 16 MB) and never read
    it; then, past FVR_READ_SECONDS (30 s), what the server still holds for them."""

    def fn(srv):
        if "id" not in THIN:
            return {"statuses": [("", "no volume")], "expect": set(), "ok": False}
        socks = []
        out = _unread(srv, THIN["id"], "roll=3", "unread", n=n, keep=socks)
        ledger = lambda: json.loads(get(srv.port, "/api/health", timeout=30)["body"])["preparation"]["memory"]  # noqa: E731
        held = ledger()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 45 and ledger()["used_bytes"]:
            time.sleep(1.0)
        after = ledger()
        for s in socks:
            s.close()
        return {
            "statuses": out["statuses"],
            "expect": {200, 503},
            "ledger_while_unread_bytes": held["used_bytes"],
            "answers_held_in_budget": sum(h["what"] == "sending an answer" for h in held["held"]),
            "ledger_released_after_s": round(time.monotonic() - t0 + out["wait_s"], 1),
            "ok": after["used_bytes"] == 0,
        }

    return fn


def attack_turntables(srv):
    """Four lit turntables at once (n=120, 305 px, zoom 20)."""
    out = [None] * 4

    def one(k):
        out[k] = get(
            srv.port, volume_path(srv.demo, "turntable.gif"), n=120, size=305, zoom=20, lights="top", azimuth=k
        )

    threads = [threading.Thread(target=one, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    return {
        "statuses": [(f"turntable {k}", r["status"]) for k, r in enumerate(out)],
        "expect": {200, 422, 503},
        "client_seconds": [r["seconds"] for r in out],
        "note": detail(out[0]) if out[0]["status"] != 200 else "",
    }


#: A render admitted under the 600 MB budget that runs for seconds: 360 lit, magnified frames
#: (~4 s of rendering and 1.5 s of encoding on a quiet machine here).
SIGTERM_RENDER = {"n": 360, "size": 96, "lights": "top", "ambient": 0.2, "zoom": 8}


def attack_sigterm(srv):
    """SIGTERM with a render in flight (a lit, magnified 360-frame turntable): exit within 5 s
    (uvicorn re-raises the signal once it has shut down: the exit status is -15)."""
    got = {}

    def long_render():
        got["r"] = get(srv.port, volume_path(srv.demo, "turntable.gif"), **SIGTERM_RENDER)

    t = threading.Thread(target=long_render, daemon=True)
    t.start()
    time.sleep(0.5 if srv.quick else 1.5)  # (--quick: the 360 frames take seconds anyway, 0.5 s keeps it in flight)
    in_flight = "r" not in got
    peak = srv.status("VmHWM")
    t0 = time.monotonic()
    srv.live.proc.send_signal(signal.SIGTERM)
    try:
        srv.live.proc.wait(30)
    except Exception:  # noqa: BLE001 - reported as not exited
        pass
    took = time.monotonic() - t0
    t.join(30)
    rc = srv.live.proc.returncode
    return {
        "statuses": [("render", got.get("r", {}).get("status")), ("exit", rc)],
        "expect": {0, -15, 503, "RemoteDisconnected", "ConnectionResetError", "IncompleteRead"},
        "in_flight": in_flight,
        "exit_s": round(took, 2),
        "ok": in_flight and took < 5.0,
        "peak_bytes": peak,
        "may_exit": True,
    }


# ---------------------------------------------------------------------------- the attacks: uploads
def _ome_zip(vol, scale, unit) -> bytes:
    """A zipped OME-Zarr 0.4 store of one level, written by hand (no zarr needed)."""
    from fvr_numba.testing.containers import STORED, crafted_zip, zarr_v2_metadata

    attrs = {
        "multiscales": [
            {
                "version": "0.4",
                "axes": [{"name": a, "type": "space", "unit": unit} for a in "zyx"],
                "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": list(scale)}]}],
            }
        ]
    }
    members = [
        (".zgroup", json.dumps({"zarr_format": 2}).encode()),
        (".zattrs", json.dumps(attrs).encode()),
        ("0/.zarray", zarr_v2_metadata(vol.shape, vol.shape, "<f4")),
        ("0/0.0.0", vol.astype("<f4").tobytes()),
    ]
    return crafted_zip(members, STORED)


def attack_absurd_spacings(quick):
    """Uploads whose spacing overflows the default size, then the list and (full run) a restart."""

    def fn(srv):
        from fvr_numba.testing.containers import raw_nrrd

        v = common.quick_volume(10)
        cases = [("npy 1e-320", "q.npy", npy_bytes(v), {"spacing": "1e-320,1,1"})]
        cases.append(("nrrd 1e160", "n.nrrd", raw_nrrd(v, "1e160 1 1"), {}))
        cases.append(("ome 1e150 pc", "z.zip", _ome_zip(v, (1e150, 1.0, 1.0), "parsec"), {"format": "zarr"}))
        statuses, notes = [], []
        for label, name, body, params in cases:
            r = post(srv.port, name, body, quality="fast", shading="false", **params)
            statuses.append((label, r["status"]))
            notes.append(detail(r))
        listed = get(srv.port, "/api/volumes")
        statuses.append(("list", listed["status"]))
        out = {"statuses": statuses, "expect": REFUSED | {200}, "notes": notes}
        if not quick:
            out["peak_bytes"] = srv.status("VmHWM")
            out["restart"] = srv.restart()
            after = get(srv.port, "/api/volumes")
            statuses.append(("list after restart", after["status"]))
            startup = json.loads(get(srv.port, "/api/health")["body"]).get("startup")
            out["startup_report"] = startup
        return out

    return fn


def _upload_refused(srv, label, name, data, **params) -> dict:
    r = post(srv.port, name, data, **params)
    return {
        "statuses": [(label, r["status"])],
        "expect": REFUSED,
        "upload_bytes": len(data),
        "note": detail(r),
    }


def _memo_compress():
    """containers' compressor memoised for the run: ten members holding 1 GiB each are
    compressed once (bzip2 takes ~12 s per GiB of zeros here)."""
    import functools

    from fvr_numba.testing import containers

    return mock_attr(containers, "_compress", functools.lru_cache(maxsize=8)(containers._compress))


@contextlib.contextmanager
def mock_attr(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def with_payload(build, attack):
    """An attack whose hostile upload is crafted first (``build()``, outside its time and peak)
    and then sent by ``attack(srv, data)``."""

    def fn(srv):
        return attack(srv, fn.payload)

    fn.build = build
    return fn


def bzip2_one(zeros: int) -> bytes:
    """An .npz whose one bzip2 member declares its .npy header + 1000 bytes and holds ``zeros``."""
    from fvr_numba.testing.containers import BZIP2, crafted_zip, npy_member_header

    head = npy_member_header((10, 10, 10))
    with _memo_compress():
        return crafted_zip([("a.npy", head, zeros, len(head) + 1000)], BZIP2)


def bzip2_ten(zeros: int) -> bytes:
    """A slice stack of ten bzip2 members, each declaring 1000 bytes (with their valid CRC) and
    holding ``zeros``."""
    from fvr_numba.testing.containers import BZIP2, crafted_zip

    with _memo_compress():
        return crafted_zip([(f"s{k:02d}", b"", zeros, 1000) for k in range(10)], BZIP2)


def million_entries() -> bytes:
    """A zipped zarr store listing 1,000,000 entries (stored, one byte each; written by zipfile,
    which adds the zip64 end record such a count needs: ~23 s here)."""
    import zipfile

    from fvr_numba.testing.containers import zarr_v2_metadata

    n = 1_000_000
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(".zarray", zarr_v2_metadata((1, 1, n - 1), (1, 1, 1), "|u1"))
        for k in range(n - 1):
            zf.writestr(f"0.0.{k}", b"\1")
    return buf.getvalue()


def attack_bzip2_one(zeros):
    return with_payload(
        lambda: bzip2_one(zeros),
        lambda srv, data: _upload_refused(srv, "", "bomb.npz", data, quality="fast", shading="false"),
    )


def attack_bzip2_ten(zeros):
    return with_payload(
        lambda: bzip2_ten(zeros),
        lambda srv, data: _upload_refused(
            srv, "", "slices.zip", data, format="stack", shape="10,10,100", dtype="uint8", quality="fast"
        ),
    )


def attack_zarr_entries():
    return with_payload(
        million_entries,
        lambda srv, data: _upload_refused(srv, "", "million.zip", data, format="zarr", quality="fast"),
    )


def attack_absurd_chunks(clients):
    """The 275-byte store declaring 200^3 voxels in 1^3 chunks, from ``clients`` uploaders at once."""

    def fn(srv):
        from fvr_numba.testing.containers import absurd_chunk_store

        data = absurd_chunk_store(200)
        out = [None] * clients

        def one(k):
            out[k] = post(srv.port, f"chunks{k}.zip", data, format="zarr", quality="fast")

        threads = [threading.Thread(target=one, args=(k,)) for k in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        return {
            "statuses": [("", r["status"]) for r in out],
            "expect": REFUSED,
            "upload_bytes": len(data),
            "slowest_s": max(r["seconds"] for r in out),
            "note": detail(out[0]),
        }

    return fn


def attack_ome_levels(srv):
    from fvr_numba.testing.containers import ome_store

    return _upload_refused(srv, "", "levels.zip", ome_store(40_000), format="zarr", quality="fast")


def stack_of_zeros() -> bytes:
    """A slice-stack zip of 3 deflated members of 1.5 GiB of zeros each (~4.7 MB)."""
    from fvr_numba.testing.containers import DEFLATE, crafted_zip

    with _memo_compress():
        return crafted_zip([(f"slice{k}.raw", b"", 3 * GiB // 2, None) for k in range(3)], DEFLATE)


def attack_stack_zeros():
    return with_payload(stack_of_zeros, _stack_zeros)


def _stack_zeros(srv, data):
    """The stack of zeros with its shape given (3 slices of uint16 24576 x 32768), and as a plain
    zip for the server to sniff; what the memory ledger held meanwhile."""
    held = {"max": 0}
    stop = threading.Event()

    def ledger():  # what the budget's ledger shows meanwhile
        while not stop.wait(0.3):
            r = get(srv.port, "/api/health", timeout=10)
            if r["status"] == 200:
                used = json.loads(r["body"])["preparation"]["memory"]["used_bytes"]
                held["max"] = max(held["max"], used)

    t = threading.Thread(target=ledger, daemon=True)
    t.start()
    a = post(srv.port, "stack.zip", data, format="stack", shape="3,24576,32768", dtype="uint16", quality="fast")
    b = post(srv.port, "stack.zip", data, quality="fast")
    stop.set()
    t.join(10)
    return {
        "statuses": [("shape given", a["status"]), ("sniffed", b["status"])],
        "expect": REFUSED | {507},
        "upload_bytes": len(data),
        "ledger_max_bytes": held["max"],
        "notes": [detail(a), detail(b)],
    }


def attack_dicom(srv):
    """DICOM series with RescaleSlope 1e7 (served right: 1e7 times the slope-1 series' line
    integrals) and 1e38 (refused)."""
    try:
        from fvr_numba.testing.dicom import series, zip_series
    except ImportError:
        return {"statuses": [], "expect": set(), "note": "pydicom not installed: skipped"}
    statuses, out = [], {}
    ids = {}
    for slope in (1.0, 1e7):
        r = post(srv.port, "ct.zip", zip_series(series(slope=slope, intercept=0.0, unsigned=True)), quality="fast")
        statuses.append((f"slope={slope:g}", r["status"]))
        if r["status"] == 202:
            rec = wait_ready(srv.port, json.loads(r["body"])["id"])
            ids[slope] = rec["id"]
            out[f"dtype_{slope:g}"] = rec["dtype"]
    if len(ids) == 2:
        imgs = {}
        for slope, vid in ids.items():
            r = get(srv.port, volume_path(vid, "view.npy"), size=32, azimuth=30)
            statuses.append((f"view slope={slope:g}", r["status"]))
            imgs[slope] = np.load(io.BytesIO(r["body"])).astype(np.float64) if r["status"] == 200 else None
        if imgs[1.0] is not None and imgs[1e7] is not None:
            ref = 1e7 * imgs[1.0]
            out["rel_error_vs_1e7_x_slope1"] = float(np.abs(imgs[1e7] - ref).max() / np.abs(ref).max())
            out["ok"] = out["rel_error_vs_1e7_x_slope1"] < 1e-2  # a wrap through int32 is O(1)
    r = post(srv.port, "ct.zip", zip_series(series(slope=1e38, intercept=0.0, unsigned=True)), quality="fast")
    statuses.append(("slope=1e38", r["status"]))
    out.update(statuses=statuses, expect={202, 200, 400, 422}, note=detail(r))
    out["ok"] = out.get("ok", False) and r["status"] in REFUSED
    return out


# ---------------------------------------------------------------------------- the attacks: connections
def hold_connections(port: int, n: int, seconds: float, queue) -> None:
    """(A worker process.) Keep ``n`` idle connections open to ``port`` for ``seconds``: never a
    byte sent; each one the server closes (its head deadline) or refuses (503) is opened again."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    ep = select.epoll()
    socks: dict[int, socket.socket] = {}
    st = {"opened": 0, "closed_by_server": 0, "answered_503": 0, "open_errors": {}, "max_open": 0}
    deadline = time.monotonic() + seconds

    def open_one() -> bool:
        try:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        except OSError as exc:
            st["open_errors"][exc.errno] = st["open_errors"].get(exc.errno, 0) + 1
            return False
        s.setblocking(False)
        err = s.connect_ex(("127.0.0.1", port))
        if err not in (0, 115):  # EINPROGRESS
            st["open_errors"][err] = st["open_errors"].get(err, 0) + 1
            s.close()
            return False
        ep.register(s.fileno(), select.EPOLLIN | select.EPOLLRDHUP)
        socks[s.fileno()] = s
        st["opened"] += 1
        return True

    while time.monotonic() < deadline:
        for _ in range(min(500, n - len(socks))):  # (re)open in batches
            if not open_one():
                break
        st["max_open"] = max(st["max_open"], len(socks))
        for fd, _ev in ep.poll(0.2):
            s = socks.pop(fd)
            try:
                st["answered_503"] += s.recv(12).startswith(b"HTTP/1.1 503")
            except OSError:
                pass
            st["closed_by_server"] += 1
            ep.unregister(fd)
            s.close()
    for s in socks.values():
        s.close()
    queue.put(st)


def _spectra_files(data: Path) -> dict:
    """Every spectrum and record file of the data directory, by name, with its bytes' hash."""
    import hashlib

    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(data.iterdir())
        if p.is_file() and p.suffix in (".fvr", ".json")
    }


def attack_connections(total: int, seconds: float, vids: list[str], lit: set):
    """``total`` idle connections (two worker processes, each raising its descriptor limit to the
    hard one) for ``seconds`` while views of spectra not mapped yet are asked for; then every
    volume is checked: its files there and unchanged, its record ready, its views 200."""

    def fn(srv):
        data = srv.live.data_dir
        before = _spectra_files(data)
        mp = multiprocessing.get_context("spawn")
        q = mp.Queue()
        workers = [mp.Process(target=hold_connections, args=(srv.port, total // 2, seconds, q)) for _ in range(2)]
        for w in workers:
            w.start()
        series, stop = [], threading.Event()

        def sample():  # the server's descriptors over the flood
            t0 = time.monotonic()
            while not stop.wait(0.5):
                series.append((round(time.monotonic() - t0, 1), srv.fds()))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        time.sleep(min(8.0, seconds / 3))  # the flood builds up
        during, fds, took, refusals = [], [srv.fds()], [], set()
        for vid in vids:
            for q_ in ({"size": 32}, {"size": 32, "lights": "top"}) if vid in lit else ({"size": 32},):
                r = get(srv.port, volume_path(vid), timeout=60, **q_)
                during.append((f"{vid[:6]}{' lit' if 'lights' in q_ else ''}", r["status"]))
                if r["status"] != 200:
                    refusals.add(detail(r)[:100])
                took.append(r["seconds"])
                fds.append(srv.fds())
        stats = [q.get(timeout=seconds + 120) for _ in workers]
        for w in workers:
            w.join(30)
        stop.set()
        sampler.join(5)
        t0 = time.monotonic()
        while get(srv.port, "/api/health", timeout=5)["status"] != 200 and time.monotonic() - t0 < 60:
            time.sleep(0.5)
        after = _spectra_files(data)
        lost = sorted(set(before) - set(after))
        changed = sorted(k for k in before if k.endswith(".fvr") and k in after and after[k] != before[k])
        records = [json.loads(get(srv.port, f"/api/volumes/{v}")["body"])["status"] for v in vids]
        views = [get(srv.port, volume_path(v), size=32)["status"] for v in vids]
        quarantined = [p.name for p in data.iterdir() if ".corrupt-" in p.name or ".bad-" in p.name]
        return {
            "statuses": during + [("after", s) for s in views],
            "expect": {200, 503, "RemoteDisconnected", "ConnectionResetError", "TimeoutError"},
            "connections_held_max": sum(s["max_open"] for s in stats),
            "connections_opened": sum(s["opened"] for s in stats),
            "answered_503": sum(s["answered_503"] for s in stats),
            "open_errors": [s["open_errors"] for s in stats],
            "server_fds_max": max(fds + [n for _, n in series]),
            "server_fds_series": series[::4],  # every 2 s
            "views_during_s": {"median": float(np.median(took)), "max": max(took)},
            "views_refused_with": sorted(refusals),
            "files_lost": lost,
            "spectra_changed": changed,
            "quarantined": quarantined,
            "records": sorted(set(records)),
            "ok": not lost and not changed and not quarantined and set(records) == {"ready"},
        }

    return fn


# ---------------------------------------------------------------------------- volumes and references
def upload_volumes(srv: Server, quick: bool) -> dict:
    """The volumes the attacks use: ten small ones (shaded and not), and (full run) a 160^3."""
    ids, lit = [], set()
    for k in range(3 if quick else 10):
        v = common.quick_volume(10 + k, seed=k)
        shading = "true" if k % 2 == 0 else "false"
        r = post(srv.port, f"small{k}.npy", npy_bytes(v), quality="fast", shading=shading)
        if r["status"] != 202:
            raise RuntimeError(f"upload small{k}: {r['status']} {detail(r)}")
        vid = json.loads(r["body"])["id"]
        wait_ready(srv.port, vid)
        ids.append(vid)
        if shading == "true":
            lit.add(vid)
    big = None
    if not quick:
        from fvr_numba.testing import phantoms

        v = phantoms.smooth_blobs((160, 160, 160), seed=3).astype(np.float32)
        r = post(srv.port, "blobs160.npy", npy_bytes(v), shading="false")
        if r["status"] != 202:
            raise RuntimeError(f"upload 160^3: {r['status']} {detail(r)}")
        big = json.loads(r["body"])["id"]
        wait_ready(srv.port, big)
    return {"small": ids, "lit": lit, "big": big}


def reference_requests(srv: Server, vols: dict) -> list[str]:
    """The paths whose bytes a restart must reproduce."""
    d = srv.demo
    paths = [
        volume_path(d) + "?size=128&azimuth=30&elevation=20",
        volume_path(d) + "?size=128&lights=top&ambient=0.2&azimuth=-40",
        volume_path(d, "view.npy") + "?size=96&azimuth=10&roll=5",
        volume_path(d, "view.jpg") + "?size=128&preview=true&elevation=60",
        volume_path(d) + "?size=128&zoom=6&azimuth=15",
        volume_path(d, "turntable.gif") + "?n=4&size=64",
    ]
    for vid in vols["small"]:
        paths.append(volume_path(vid) + "?size=48&azimuth=25")
        if vid in vols["lit"]:
            paths.append(volume_path(vid) + "?size=48&lights=top")
    if vols.get("big"):
        paths.append(volume_path(vols["big"]) + "?size=128&azimuth=33&elevation=-12")
    return paths


def fetch_all(srv: Server, paths) -> dict:
    out = {}
    for p in paths:
        r = call(srv.port, "GET", p)
        out[p] = r["body"] if r["status"] == 200 else r["status"]
    return out


# ---------------------------------------------------------------------------- the run
def plan(quick: bool, vols: dict) -> list[tuple]:
    """(name, what, fn, canary) of every attack, in order.  The connection flood comes right after
    the restart of the absurd-spacings attack, so that no uploaded spectrum is mapped yet."""
    if quick:
        return [
            ("zoom view", "demo view.png?size=1024&zoom=50, anonymous", attack_zoom_view(1024), True),
            ("absurd spacings", "spacing=1e-320,1,1 / NRRD 1e160 / OME 1e150 pc, then the list", None, True),
            ("absurd chunk count", "275-byte zarr store declaring 200^3 in 1^3 chunks, 4 at once", None, True),
            ("OME levels", "OME-Zarr listing 40,000 datasets", attack_ome_levels, True),
            ("bzip2 bomb", ".npz member declaring 1 KB holding 64 MiB (bzip2)", attack_bzip2_one(64 * MiB), True),
            ("idle connections", "400 idle connections for 2.5 s, views of unmapped spectra", None, True),
            ("DICOM rescale", "RescaleSlope 1e7 (served right) and 1e38 (refused)", attack_dicom, True),
            ("SIGTERM", "SIGTERM with a lit 360-frame turntable in flight: exit within 5 s", attack_sigterm, False),
        ]
    return [
        ("zoom view", "demo view.png?size=2048&zoom=50, anonymous", attack_zoom_view(2048), True),
        ("zoom turntable", "demo turntable.gif?n=2&size=1024&zoom=50", attack_zoom_turntable, True),
        ("pixel size", "160^3 view.png?pixel_size=0.0101&size=512", attack_pixel_size(vols["big"]), True),
        (
            "default size",
            "16^3 spacing=0.00277,1,1; lit view.npy, no size, 6 clients never read; zoom=50",
            attack_default_size,
            True,
        ),
        (
            "answers never read",
            "48 clients of a 16 MB view.npy that never read it, held past FVR_READ_SECONDS",
            attack_unread(48),
            True,
        ),
        ("absurd spacings", "spacing=1e-320,1,1 / NRRD 1e160 / OME 1e150 pc, the list, a restart", None, True),
        ("idle connections", "~20,000 idle connections for 40 s, views of unmapped spectra", None, True),
        ("bzip2 bomb", ".npz member declaring 1 KB holding 1 GiB (bzip2)", attack_bzip2_one(GiB), True),
        (
            "bzip2 bombs x10",
            "slice zip: 10 bzip2 members declaring 1000 B, each 1 GiB, valid CRCs",
            attack_bzip2_ten(GiB),
            True,
        ),
        ("zarr 1M entries", "zipped zarr store of 1,000,000 entries", attack_zarr_entries(), True),
        ("absurd chunk count", "275-byte zarr store declaring 200^3 in 1^3 chunks, 45 at once", None, True),
        ("OME levels", "OME-Zarr listing 40,000 datasets", attack_ome_levels, True),
        ("stack of zeros", "slice-stack zip of 3 x 1.5 GiB of zeros (deflate)", attack_stack_zeros(), True),
        ("DICOM rescale", "RescaleSlope 1e7 (served right) and 1e38 (refused)", attack_dicom, True),
        ("4 lit turntables", "4 at once: n=120, 305 px, zoom 20, lights", attack_turntables, True),
        ("SIGTERM", "SIGTERM with a lit 360-frame turntable in flight: exit within 5 s", attack_sigterm, False),
    ]


def _bind(name, fn, quick, vols):
    """The attacks whose function depends on the run."""
    if fn is not None:
        return fn
    if name == "absurd spacings":
        return attack_absurd_spacings(quick)
    if name == "absurd chunk count":
        return attack_absurd_chunks(4 if quick else 45)
    if name == "idle connections":
        total, seconds = (400, 2.5) if quick else (20_000, 40.0)
        vids = vols["small"] + ([vols["big"]] if vols.get("big") else [])
        return attack_connections(total, seconds, vids, vols["lit"])
    raise KeyError(name)


def run(quick: bool, data_dir: Path, server_env: dict | None = None) -> dict:
    srv = Server(data_dir / "data", quick, server_env)
    first = srv.start()
    print(
        f"server up: overhead (VmHWM) {first['overhead_bytes'] / MiB:.0f} MB, idle RSS "
        f"{first['idle_rss_bytes'] / MiB:.0f} MB; bound {srv.bound / MiB:.0f} MB",
        flush=True,
    )
    rows = []
    try:
        vols = upload_volumes(srv, quick)
        refs = reference_requests(srv, vols)
        before = fetch_all(srv, refs)
        bad = [p for p, b in before.items() if not isinstance(b, bytes)]
        if bad:
            raise RuntimeError(f"reference views failed: {bad}")
        for name, what, fn, canary in plan(quick, vols):
            if not srv.live.alive():
                rows.append({"attack": name, "what": what, "held": False, "note": "server not running"})
                continue
            rows.append(run_attack(srv, name, what, _bind(name, fn, quick, vols), canary))
        srv.live.stop()
        final = srv.start()
        after = fetch_all(srv, refs)
        same = [p for p in refs if after[p] == before[p]]
        restart = {
            "references": len(refs),
            "byte_identical": len(same),
            "differ": [p for p in refs if after[p] != before[p]],
            "start": final,
        }
    finally:
        srv.stop()
    log = srv.live.log()  # its last 4000 characters
    return {
        "starts": srv.starts,
        "rows": rows,
        "restart": restart,
        "overhead_bytes": first["overhead_bytes"],
        "server_log_tail": log,
    }


def _mb(v) -> str:
    return "" if v is None else f"{v / MiB:,.0f}"


def markdown(res: dict, command: str, mach: dict) -> str:
    s = common.header_md("Attacks on a live server (issue 23)", command, mach)
    o = res["starts"][0]
    s += (
        f"`fvr serve` with `FVR_MEMORY_MB={MEMORY_MB}` and `FVR_TOKEN` set. Fixed overhead (VmHWM after "
        f"start-up, the demo ready and a warm-up, idle): **{_mb(o['overhead_bytes'])} MB** (idle RSS "
        f"{_mb(o['idle_rss_bytes'])} MB, {o['fds']} descriptors); the bound is {MEMORY_MB} MB + overhead = "
        f"{_mb(MEMORY_MB * MiB + o['overhead_bytes'])} MB. Later starts' overheads: "
        + ", ".join(f"{_mb(x['overhead_bytes'])} MB" for x in res["starts"][1:])
        + ".\nPeak = the server's VmHWM over the attack (reset before it). Canary: a 64-px view of the demo "
        "every 0.5 s (200s / requests, median and worst ms).\n\n"
    )
    s += (
        "| attack | statuses | s | RSS at start MB | peak MB | bound MB | within | canary | held |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    for r in res["rows"]:
        c = r.get("canary")
        can = "n/a" if not c else f"{c['statuses'].get('200', 0)}/{c['requests']}, {c['p50_ms']} / {c['max_ms']} ms"
        s += (
            f"| {r['attack']} | {_short(r.get('statuses', []))} | {r.get('seconds', '')} | "
            f"{_mb(r.get('rss_at_start_bytes'))} | {_mb(r.get('peak_rss_bytes'))} | "
            f"{_mb(r.get('bound_bytes'))} | {'yes' if r.get('within_bound') else 'NO'} | {can} | "
            f"{'held' if r.get('held') else 'BROKEN'} |\n"
        )
    rs = res["restart"]
    s += (
        f"\nRestart of the same data directory at the end: **{rs['byte_identical']} of {rs['references']}** "
        f"reference views byte-identical (start {rs['start']['start_s']} s).\n\n"
    )
    s += "What each attack was, and what it answered:\n\n"
    for r in res["rows"]:
        extra = {k: v for k, v in r.items() if k not in _ROW_KEYS}
        s += f"- **{r['attack']}**: {r['what']}. " + "; ".join(f"{k}: {_brief(v)}" for k, v in extra.items()) + "\n"
    return s


_ROW_KEYS = {
    "attack",
    "what",
    "statuses",
    "expected",
    "seconds",
    "peak_rss_bytes",
    "rss_at_start_bytes",
    "bound_bytes",
    "within_bound",
    "alive",
    "canary",
    "held",
}


def _brief(v) -> str:
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= MiB:
        return f"{v / MiB:,.1f} MB"
    text = json.dumps(v, default=str) if not isinstance(v, str) else v
    return text if len(text) <= 240 else text[:237] + "..."


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument(
        "--server-env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an environment variable for the server (e.g. MALLOC_MMAP_THRESHOLD_=1048576); repeatable",
    )
    args = ap.parse_args(argv)
    server_env = dict(kv.split("=", 1) for kv in args.server_env)
    common.use_repo_numba_cache()
    mach = common.machine_now()
    name = ("attack-quick" if args.quick else "attack") + ("-env" if server_env else "")
    command = " ".join(["python -m bench.attack"] + (["--quick"] if args.quick else []))
    command += "".join(f" --server-env {kv}" for kv in args.server_env)
    with tempfile.TemporaryDirectory(prefix="fvr-attack-", dir=common.out_dir(args.out)) as tmp:
        res = run(args.quick, Path(tmp), server_env)
    common.finish(mach)
    payload = {"machine": mach, "command": command, "memory_mb": MEMORY_MB, "server_env": server_env, **res}
    md = markdown(res, command, mach)
    common.save_to(args.out, name, payload, md)
    print(md)
    return payload


if __name__ == "__main__":
    main()
