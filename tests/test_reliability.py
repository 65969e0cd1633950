"""Reliability against a live server: hostile files in every format, memory that stays flat,
concurrency under each Numba threading layer, SIGKILL mid-preparation and mid-write, corrupt
files in FVR_DATA_DIR, exposure (loopback by default, headers, no client-chosen paths).

What tests/test_service.py already covers (the common hostile .npy cases, query errors, the
token, a clean restart) is not repeated here.  Every request goes to 127.0.0.1."""

from __future__ import annotations

import bz2
import functools
import gzip
import io
import json
import os
import re
import select
import socket
import struct
import tarfile
import threading
import time
import zipfile
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from fvr_numba.testing.http import npy_bytes as _npy
from fvr_numba.testing.http import upload as _upload
from fvr_numba.testing.http import wait_status as _wait
from fvr_numba.testing.layers import available_layers
from fvr_numba.testing.live import LiveServer, free_port, server_forker

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[1]
MAX_UPLOAD_MB = 8
MAX_VOXELS = 2_000_000


# ---------------------------------------------------------------------------- helpers
def _phantom(shape=(20, 22, 18), seed=0, dtype=np.float32):
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    v = ((x / 0.7) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1).astype(np.float32) * 100
    v[(np.abs(x - 0.3) < 0.15) & (np.abs(y) < 0.2)] += 50 + seed  # an off-centre rod
    v += np.random.default_rng(seed).random(shape).astype(np.float32)
    return v.astype(dtype)


def _ready(c, name, v, **params):
    params.setdefault("quality", "fast")
    r = _upload(c, name, _npy(v), **params)
    assert r.status_code == 202, r.text
    return _wait(c, r.json()["id"])["id"]


def _detail(r, status=None):
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:300])
    if status is not None:
        assert r.status_code == status, (r.status_code, r.text[:300])
    body = r.json()
    assert isinstance(body.get("detail"), str) and body["detail"], body
    assert "Traceback" not in r.text
    return body["detail"]


def _files(data_dir: Path):
    return sorted(p.name for p in data_dir.rglob("*") if p.is_file())


def _proc_status(pid: int) -> dict:
    """VmRSS, RssAnon, RssFile, VmHWM of a process in MiB (Linux /proc)."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
            out[k] = int(v.split()[0]) / 1024
    return out


class RssSampler:
    """Samples a process's resident memory every 10 ms in a thread: ``peak`` and ``peak_anon``."""

    def __init__(self, pid):
        self.pid, self.peak, self.peak_anon, self._stop = pid, 0.0, 0.0, threading.Event()

    def __enter__(self):
        self.start = _proc_status(self.pid)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            try:
                s = _proc_status(self.pid)
            except OSError:
                return
            self.peak = max(self.peak, s["VmRSS"])
            self.peak_anon = max(self.peak_anon, s["RssAnon"])
            time.sleep(0.01)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(5)


needs_proc = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")


@pytest.fixture(scope="module")
def server(live_server):
    return live_server(
        "rel", demo=False, env={"FVR_MAX_UPLOAD_MB": str(MAX_UPLOAD_MB), "FVR_MAX_VOXELS": str(MAX_VOXELS)}
    )


# ---------------------------------------------------------------------------- hostile files
def _nrrd_header(sizes="32 32 32", typ="uchar", encoding="raw", dim=None, extra=""):
    dim = dim if dim is not None else len(sizes.split())
    extra = extra + "\n" if extra else ""
    return (f"NRRD0004\ntype: {typ}\ndimension: {dim}\nsizes: {sizes}\nencoding: {encoding}\n{extra}\n").encode()


def _gzip_zeros(nbytes: int) -> bytes:
    """A gzip member of ``nbytes`` zeros (whole MiB): one MiB deflated and fully flushed (its
    output refers to nothing before it), repeated, then an empty final block, the CRC and the
    length; the same stream deflate would write, without deflating 256 MiB here."""
    n, chunk = nbytes >> 20, b"\0" * (1 << 20)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
    crc = 0
    for _ in range(n):
        crc = zlib.crc32(chunk, crc)
    end = zlib.compressobj(9, zlib.DEFLATED, -15).flush()
    return b"\x1f\x8b\x08\0\0\0\0\0\x02\xff" + block * n + end + struct.pack("<II", crc, (n << 20) & 0xFFFFFFFF)


@functools.lru_cache(maxsize=1)
def _bz2_zeros_64mib() -> bytes:
    """bzip2 of 64 MiB of zeros (~50 bytes), built once for the module (two tests send it)."""
    return bz2.compress(b"\0" * (64 << 20))


def _npy_header(descr, shape, fortran=False) -> bytes:
    bio = io.BytesIO()
    np.lib.format.write_array_header_1_0(bio, {"descr": descr, "fortran_order": fortran, "shape": shape})
    return bio.getvalue()


def _npz(members: dict, compress=zipfile.ZIP_DEFLATED) -> bytes:
    bio = io.BytesIO()
    with zipfile.ZipFile(bio, "w", compress) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return bio.getvalue()


def _npy_cases(v, good):
    """.npy: headers that lie, hand-written hostile headers (never eval'd, never unpickled)."""
    raw_hdr = b"{'descr': '<f4', 'fortran_order': False, 'shape': (-4, 8, 8), }"
    neg = b"\x93NUMPY\x01\x00" + struct.pack("<H", 118) + raw_hdr.ljust(117) + b"\n"
    code = b"{'descr': __import__('os').system('false'), 'fortran_order': False, 'shape': (2,2,2)}"
    evil = b"\x93NUMPY\x01\x00" + struct.pack("<H", 118) + code.ljust(117) + b"\n"
    return [
        ("neg.npy", neg + b"\0" * 64, {}, 400, ""),
        ("code.npy", evil + b"\0" * 64, {}, 400, "header"),
        ("huge.npy", _npy_header("<u1", (2**40, 2**40, 2**40)), {}, 413, "voxels"),
        ("struct.npy", _npy(np.zeros((3, 3, 3), dtype=[("a", "<f4"), ("b", "<i2")])), {}, 400, "structured"),
        ("void.npy", _npy(np.zeros((3, 3, 3), dtype="V4")), {}, 400, ""),
        ("str.npy", _npy(np.full((3, 3, 3), "ab")), {}, 400, "numeric"),
        ("thin.npy", _npy(np.zeros((1, 8, 8), np.float32)), {}, 400, "at least 2"),
        ("fortran-trunc.npy", _npy(np.asfortranarray(v))[:-100], {}, 400, "truncated"),
        ("garbage.npy", b"\x93NUMPY\x01\x00" + os.urandom(300), {}, 400, ""),
    ]


def _npz_cases(good):
    """.npz: truncated archive, pickled member, lying member header, 2D member, wrong member name."""
    npz_good = _npz({"vol.npy": good})
    obj = io.BytesIO()
    np.save(obj, np.empty((2, 2, 2), dtype=object), allow_pickle=True)
    return [
        ("trunc.npz", npz_good[: len(npz_good) // 2], {}, 400, "zip"),
        ("pickle.npz", _npz({"vol.npy": obj.getvalue()}), {}, 400, "pickle"),
        ("lie.npz", _npz({"vol.npy": _npy_header("<f4", (100, 100, 100)) + b"\0" * 100}), {}, 400, "truncated"),
        ("flat.npz", _npz({"vol.npy": _npy(np.zeros((9, 9), np.float32))}), {}, 400, "3D"),
        ("nan.npz", _npz({"vol.npy": _npy(np.full((3, 3, 3), np.nan, np.float32))}), {}, 400, "NaN"),
        ("name.npz", npz_good, {"array": "../../etc/passwd"}, 400, "no array named"),
        ("noarr.npz", _npz({"readme.txt": b"hello"}), {}, 400, "no .npy"),
    ]


def _nrrd_cases():
    """.nrrd: truncated body, huge/negative/2D/4D sizes, corrupt gzip, bzip2 bomb, bad ascii."""
    return [
        ("trunc.nrrd", _nrrd_header() + b"\0" * 100, {}, 400, "truncated"),
        ("huge.nrrd", _nrrd_header("99999 99999 99999") + b"\0" * 100, {}, 413, "voxels"),
        ("neg.nrrd", _nrrd_header("-32 32 32") + b"\0" * 100, {}, 400, "shape"),
        ("flat.nrrd", _nrrd_header("32 32") + b"\0" * 1024, {}, 400, "3D"),
        ("four.nrrd", _nrrd_header("4 4 4 4") + b"\0" * 256, {}, 400, "3D"),
        ("dimlie.nrrd", _nrrd_header("4 4 4", dim=2) + b"\0" * 64, {}, 400, "dimension"),
        ("badgz.nrrd", _nrrd_header(encoding="gzip") + b"\x1f\x8b\x08\x00" + os.urandom(500), {}, 400, "corrupt"),
        ("shortgz.nrrd", _nrrd_header(encoding="gzip") + gzip.compress(b"\0" * 1000), {}, 400, "truncated"),
        ("bomb.bz2.nrrd", _nrrd_header(encoding="bzip2") + _bz2_zeros_64mib(), {}, 400, "bomb"),
        ("ascii.nrrd", _nrrd_header("2 2 2", encoding="ascii") + b"1 2 3 x 5 6 7 8", {}, 400, "non-numbers"),
        ("nan.nrrd", _nrrd_header("2 2 2", typ="float", encoding="ascii") + b"1 2 3 nan 5 6 7 8", {}, 400, "NaN"),
        ("enc.nrrd", _nrrd_header(encoding="zstd") + b"\0" * 100, {}, 400, "encoding"),
        ("detached.nrrd", _nrrd_header(extra="data file: /etc/passwd") + b"", {}, 400, "detached"),
        ("skip.nrrd", _nrrd_header(extra="byte skip: 999999999999") + b"\0" * 32768, {}, 400, "skip"),
    ]


def _raw_and_override_cases(good):
    """.raw: wrong dtype/byte order names, a 2-number shape; then a format override that does
    not match the bytes."""
    return [
        ("d.raw", b"\0" * 1000, {"shape": "10,10,10", "dtype": "complex64"}, 422, "dtype"),
        ("o.raw", b"\0" * 1000, {"shape": "10,10,10", "dtype": "uint8", "byteorder": "middle"}, 422, ""),
        ("s.raw", b"\0" * 1000, {"shape": "10,100"}, 422, "shape"),
        ("x.raw", b"\0" * 1000, {"shape": "1e3,1,1"}, 422, "shape"),
        ("v.npy", good, {"format": "nrrd"}, 400, "NRRD"),
        ("v.npy", good, {"format": "mrc"}, 400, ""),
    ]


def _nifti_cases(v, tmp_path):
    """.nii / .nii.gz: a huge shape, 4D, NaN, corrupt and truncated gzip, a wrong magic."""
    nib = pytest.importorskip("nibabel")
    img = nib.Nifti1Image(v.transpose(2, 1, 0).copy(), np.eye(4))
    nib.save(img, tmp_path / "a.nii")
    nii = (tmp_path / "a.nii").read_bytes()
    hdr = bytearray(nii[:352])
    struct.pack_into("<8h", hdr, 40, 3, 30000, 30000, 30000, 1, 1, 1, 1)  # dim[]: a huge shape
    hdr4 = bytearray(nii[:352])
    struct.pack_into("<8h", hdr4, 40, 4, 18, 22, 20, 3, 1, 1, 1)  # 4D with 3 time points
    nan = nib.Nifti1Image(np.full((4, 4, 4), np.nan, np.float32), np.eye(4))
    nib.save(nan, tmp_path / "n.nii")
    return [
        ("huge.nii", bytes(hdr) + b"\0" * 1000, {}, 413, "voxels"),
        ("four.nii", bytes(hdr4) + nii[352:], {}, 400, "3D"),
        ("nan.nii", (tmp_path / "n.nii").read_bytes(), {}, 400, "NaN"),
        ("badgz.nii.gz", b"\x1f\x8b\x08\x00" + os.urandom(2000), {}, 400, ""),
        ("trunc.nii.gz", gzip.compress(nii)[:400], {}, 400, ""),
        ("magic.nii", b"\0" * 600, {}, 400, "NIfTI"),
    ]


def _mrc_cases(v, tmp_path):
    """.mrc: truncated data or header, a complex mode."""
    mrcfile = pytest.importorskip("mrcfile")
    with mrcfile.new(tmp_path / "a.mrc") as m:
        m.set_data(v)
    mrc = (tmp_path / "a.mrc").read_bytes()
    mode = bytearray(mrc)
    struct.pack_into("<i", mode, 12, 4)  # complex mode
    return [
        ("trunc.mrc", mrc[: len(mrc) // 2], {}, 400, "truncated"),
        ("short.mrc", mrc[:500], {}, 400, "truncated"),
        ("mode.mrc", bytes(mode), {}, 400, "mode"),
    ]


def _tar_gz(members, **kw):
    """A .tar.gz of (name, bytes, pax headers or None)."""
    bio = io.BytesIO()
    with tarfile.open(fileobj=bio, mode="w:gz", **kw) as tf:
        for name, data, pax in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            if pax:
                ti.pax_headers = pax
            tf.addfile(ti, io.BytesIO(data))
    return bio.getvalue()


def _zip(members):
    """A deflated .zip of (name, bytes)."""
    bio = io.BytesIO()
    with zipfile.ZipFile(bio, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return bio.getvalue()


def _png(a):
    bio = io.BytesIO()
    Image.fromarray(a).save(bio, format="PNG")
    return bio.getvalue()


def _stack_cases():
    """Slice stacks: a pax-header bomb, an escaping or missing data file, colour, raw slices
    without their layout, corrupt and truncated archives, a stray file."""
    nhdr = b"NRRD0004\ndimension: 3\nsizes: 4 4 2\ntype: uchar\nencoding: raw\ndata file: "
    slices = [(f"s.{k}", bytes(64), None) for k in range(1, 4)]
    colour = _png(np.stack([np.arange(16, dtype=np.uint8).reshape(4, 4)] * 2 + [np.zeros((4, 4), np.uint8)], axis=2))
    good_tgz = _tar_gz(slices)
    pax = _tar_gz([("s.1", b"ab", {"comment": "x" * (128 << 20)})], format=tarfile.PAX_FORMAT)
    blank = _png(np.zeros((4, 4), np.uint8))
    return [
        ("pax.tar.gz", pax, {}, 413, "bomb"),
        ("esc.zip", _zip([("v.nhdr", nhdr + b"../../etc/passwd\n")]), {}, 400, "inside the archive"),
        ("abs.tar.gz", _tar_gz([("v.nhdr", nhdr + b"/etc/passwd\n", None)]), {}, 400, "inside the archive"),
        ("miss.zip", _zip([("v.nhdr", nhdr + b"d.raw\n")]), {}, 400, "not in the archive"),
        ("colour.zip", _zip([("0.png", colour), ("1.png", colour)]), {}, 400, "colour"),
        ("raw.tar.gz", good_tgz, {}, 400, "raw slices need shape"),
        ("rawshape.tar.gz", good_tgz, {"shape": "3,8,9", "dtype": "uint8"}, 400, "needs exactly"),
        ("trunc.tar.gz", good_tgz[: len(good_tgz) // 2], {}, 400, ""),
        ("bad.tgz", b"\x1f\x8b\x08\x00" + os.urandom(800), {}, 400, "tar"),
        ("stray.zip", _zip([("0.png", blank), ("1.png", blank), ("evil.sh", b"rm -rf /")]), {}, 400, "mixes"),
    ]


def _hostile_cases(tmp_path):
    """(name, bytes, query, expected status, text the detail must contain) beyond test_service's,
    format family by family."""
    v = _phantom()
    good = _npy(v)
    return [
        *_npy_cases(v, good),
        *_npz_cases(good),
        *_nrrd_cases(),
        *_raw_and_override_cases(good),
        *_nifti_cases(v, tmp_path),
        *_mrc_cases(v, tmp_path),
        *_stack_cases(),
    ]


def test_hostile_files_every_format(client, server, tmp_path):
    """Each broken or hostile file gets a 4xx with a clear detail; nothing is stored."""
    before = _files(server.data_dir)
    before_ids = {r["id"] for r in client.get("/api/volumes").json()}
    failures = []
    for name, data, params, status, match in _hostile_cases(tmp_path):
        t0 = time.perf_counter()
        r = _upload(client, name, data, **params)
        dt = time.perf_counter() - t0
        try:
            d = _detail(r, status)
            assert match.lower() in d.lower(), f"detail {d!r} lacks {match!r}"
            assert dt < 10, f"took {dt:.1f} s"
        except AssertionError as exc:
            failures.append(f"{name} {params}: {exc}")
    assert not failures, "\n".join(failures)
    assert _files(server.data_dir) == before
    assert {r["id"] for r in client.get("/api/volumes").json()} == before_ids
    assert server.alive() and client.get("/api/health").status_code == 200


def _raw(port: int, request: bytes) -> bytes:
    """Send raw bytes to the server and return what it answers (until it closes or 3 s pass)."""
    with socket.create_connection(("127.0.0.1", port), timeout=3) as sock:
        sock.sendall(request)
        out = b""
        try:
            while True:
                data = sock.recv(65536)
                if not data:
                    break
                out += data
                if b"\r\n\r\n" in out:
                    break
        except OSError:
            pass
    return out


def test_npy_with_unknown_version_is_a_400(client):
    """Random version bytes once reached a numpy-private function gone in numpy 2 (a 500)."""
    for version in (b"\x03\x00", b"\x09\x07", b"\xff\xff"):
        _detail(_upload(client, "v.npy", b"\x93NUMPY" + version + os.urandom(300)), 400)
    assert client.get("/api/health").status_code == 200


def test_hostile_transport(client, server):
    """Malformed HTTP around a good file: bad lengths, framing, NUL and long names in the query."""
    good = _npy(_phantom())
    for head in (b"Content-Length: abc", b"Content-Length: -5", b"Content-Length: 99999999999999999999"):
        answer = _raw(
            server.port,
            b"POST /api/volumes HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
            + head
            + b"\r\n\r\n"
            + good[:100],
        )
        assert re.match(rb"HTTP/1.1 4\d\d", answer), (head, answer[:200])
    for body in (
        b'--x\r\nContent-Disposition: form-data; name="file"\r\n\r\nabc',  # no closing boundary
        b"--x\r\n\r\n\r\n--x--\r\n",
        b"garbage without boundary",
    ):
        _detail(client.post("/api/volumes", content=body, headers={"content-type": "multipart/form-data; boundary=x"}))
    _detail(client.post("/api/volumes", content=good, headers={"content-type": "multipart/form-data"}), 400)
    _detail(client.post("/api/volumes", content=good, headers={"content-type": "image/png"}), 415)
    # octet-stream names from the query: a NUL, a path, a very long name; stored by hash only
    for fname in ("a\x00b.npy", "../../../../etc/cron.d/x.npy", "C:\\Windows\\evil.npy", "n" * 500 + ".npy"):
        r = client.post(
            "/api/volumes",
            params={"filename": fname, "quality": "fast"},
            content=good,
            headers={"content-type": "application/octet-stream"},
        )
        assert r.status_code in (202, 422), r.text  # 422: the 512-character query limit
        if r.status_code == 202:
            rec = _wait(client, r.json()["id"])
            assert "/" not in rec["name"] and "\\" not in rec["name"] and "\x00" not in rec["name"]
            assert len(rec["name"]) <= 100
    names = {p.name for p in server.data_dir.iterdir()}
    assert all(re.fullmatch(r"[0-9a-f]{24}\.(json|fvr)|tmp|\.lock", n) for n in names), names
    assert not Path("/etc/cron.d/x.npy").exists()
    for rec in client.get("/api/volumes").json():
        assert client.delete(f"/api/volumes/{rec['id']}").status_code == 204


@needs_proc
def test_memory_flat_for_oversized_uploads_and_bombs(client, server):
    """A chunked upload of 4x the limit is refused while streaming and 256 MiB gzip bombs are
    refused after a bounded decompression: the server's resident memory does not follow."""
    pid = server.proc.pid
    limit = MAX_UPLOAD_MB << 20
    bomb = _gzip_zeros(256 << 20)  # 256 MiB of zeros in ~260 KB
    nib = pytest.importorskip("nibabel")
    bio = io.BytesIO()
    nib.Nifti1Image(np.zeros((8, 8, 8), np.uint8), np.eye(4)).to_file_map(
        {"image": nib.FileHolder(fileobj=bio), "header": nib.FileHolder(fileobj=bio)}
    )
    nii_bomb = gzip.compress(bio.getvalue()) + bomb  # a second gzip member: 256 MiB more
    client.get("/api/health")
    with RssSampler(pid) as rss:
        sent, answer = 0, b""
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
        try:
            sock.sendall(
                b"POST /api/volumes HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
                b"Content-Type: application/octet-stream\r\n\r\n"
            )
            block = b"\0" * (256 << 10)
            while sent < 4 * limit and not answer:
                sock.sendall(b"%x\r\n" % len(block) + block + b"\r\n")
                sent += len(block)
                if select.select([sock], [], [], 0)[0]:
                    answer = sock.recv(65536)  # the 413, while we are still sending
            sock.settimeout(10)
            answer = answer or sock.recv(65536)
        except (BrokenPipeError, ConnectionResetError):
            pass
        finally:
            sock.close()
        d1 = _detail(_upload(client, "bomb.nrrd", _nrrd_header(encoding="gzip") + bomb), 400)
        d2 = _detail(_upload(client, "bomb.nii.gz", nii_bomb), 400)
        d3 = _detail(_upload(client, "bomb.nrrd", _nrrd_header(encoding="bzip2") + _bz2_zeros_64mib()), 400)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert sent < limit + (8 << 20), sent  # the server stopped reading soon after the limit
    for d in (d1, d2, d3):
        assert "bomb" in d, d
    grew = rss.peak - rss.start["VmRSS"]
    assert grew < 40, (
        f"resident memory grew {grew:.0f} MiB while refusing {4 * MAX_UPLOAD_MB} MiB and 2 x 256 MiB bombs"
    )
    assert not list((server.data_dir / "tmp").iterdir())


# ---------------------------------------------------------------------------- exposure
def _listening(port: int) -> list[str]:
    """Addresses listening on TCP ``port`` (from /proc/net/tcp and tcp6; no traffic sent)."""
    out = []
    for name in ("tcp", "tcp6"):
        p = Path(f"/proc/net/{name}")
        if not p.exists():
            continue
        for line in p.read_text().splitlines()[1:]:
            f = line.split()
            local, state = f[1], f[3]
            addr, _, hport = local.partition(":")
            if state == "0A" and int(hport, 16) == port:
                if len(addr) == 8:
                    out.append(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:
                    b = bytes.fromhex(addr)
                    out.append(socket.inet_ntop(socket.AF_INET6, b"".join(b[i : i + 4][::-1] for i in range(0, 16, 4))))
    return out


@needs_proc
def test_listens_on_loopback_by_default(tmp_path):
    from fvr_numba.cli import build_parser

    assert build_parser().parse_args(["serve"]).host == "127.0.0.1"
    assert build_parser().parse_args(["serve", "--host", "0.0.0.0"]).host == "0.0.0.0"  # only when asked
    port = free_port()
    env = dict(os.environ, FVR_DATA_DIR=str(tmp_path / "d"), FVR_DEMO="0")
    log = tmp_path / "log"
    # `fvr serve` in a process of its own, forked from one that imported the service (testing.live)
    argv = ["-m", "fvr_numba.cli", "serve", "--port", str(port), "--log-level", "warning"]
    proc = server_forker().spawn(argv, cwd=ROOT, env=env, stdout=log, stderr=log)
    try:
        t0 = time.monotonic()
        while not _listening(port):
            assert proc.poll() is None, (tmp_path / "log").read_text()
            assert time.monotonic() - t0 < 120
            time.sleep(0.1)
        assert _listening(port) == ["127.0.0.1"]
        assert httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=30).status_code == 200
    finally:
        proc.terminate()
        proc.wait(20)


def test_security_headers_and_no_client_paths(client, server):
    vid = _ready(client, "h.npy", _phantom(seed=5))
    responses = {
        "page": client.get("/"),
        "static": client.get("/static/app.js"),
        "json": client.get("/api/volumes"),
        "health": client.get("/api/health"),
        "openapi": client.get("/openapi.json"),
        "docs": client.get("/docs"),
        "image": client.get(f"/api/volumes/{vid}/view.png", params={"size": 32}),
        "404": client.get("/api/volumes/" + "0" * 24),
        "422": client.get(f"/api/volumes/{vid}/view.png", params={"size": 0}),
        "415": client.post("/api/volumes", content=b"x", headers={"content-type": "text/plain"}),
        "405": client.put("/api/volumes"),
        "unknown": client.get("/no/such/page"),
    }
    for name, r in responses.items():
        assert r.headers.get("x-content-type-options") == "nosniff", name
        assert r.headers.get("x-frame-options") == "DENY", name
    csp = responses["page"].headers["content-security-policy"]
    directives = dict((d.strip().split(" ", 1) + [""])[:2] for d in csp.split(";") if d.strip())
    assert directives["default-src"] == "'self'"
    assert directives["script-src"] == "'self'" and "unsafe" not in directives["script-src"]
    assert directives["connect-src"] == "'self'" and directives["frame-ancestors"] == "'none'"
    assert not re.search(r"https?:|\*", csp), csp  # no other origin, no wildcard
    # no endpoint takes a server path: no such parameter, and traversal goes nowhere
    spec = responses["openapi"].json()
    names = {p["name"] for item in spec["paths"].values() for op in item.values() for p in op.get("parameters", [])}
    assert not names & {"path", "file", "dir", "data_dir", "url", "src"}, names
    secret = b"root:"
    for url in (
        "/static/../service/app.py",
        "/static/%2e%2e/service/app.py",
        "/static/..%2f..%2fetc/passwd",
        "/static//etc/passwd",
        "/api/volumes/..%2f..%2fetc%2fpasswd",
        "/static/%2e%2e%2f%2e%2e%2fetc%2fpasswd",
        f"/api/volumes/{vid}/view.png/../../../../etc/passwd",
    ):
        r = client.get(url)
        assert r.status_code in (400, 404, 405, 422), (url, r.status_code)
        assert secret not in r.content and b"import" not in r.content, url
    assert client.delete(f"/api/volumes/{vid}").status_code == 204


# ---------------------------------------------------------------------------- concurrency
def _requests_for(vids, shaded):
    """32 distinct view requests over 4 volumes: formats, sizes, previews, lights, x-ray."""
    reqs = []
    for i in range(32):
        vid = vids[i % 4]
        fmt = ("png", "jpg", "webp", "png")[i // 8]
        p = {
            "azimuth": 11.25 * i - 170,
            "elevation": (i * 7) % 60 - 30,
            "roll": (i * 13) % 90,
            "size": (64, 96, 80, 72)[i % 4],
        }
        if i % 3 == 0:
            p["preview"] = "true"
        if i % 5 == 0:
            p["mode"] = "xray"
        if vid in shaded and i % 4 == 1:
            p.update(lights="right:ff3333,top-left:33ff33", ambient=0.2, depth_cue=0.3)
        reqs.append((f"/api/volumes/{vid}/view.{fmt}", p))
    return reqs


@pytest.mark.parametrize("layer", available_layers())
def test_32_concurrent_views_bit_identical(tmp_path, layer):
    """32 concurrent views of 4 volumes == the same 32 made one by one, under each layer."""
    env = {"NUMBA_THREADING_LAYER": layer, "FVR_FRAME_CACHE_MB": "0.001"}  # the frame cache keeps ~nothing
    with LiveServer(tmp_path / "data", demo=False, env=env) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        vids, shaded = [], set()
        for k in range(4):
            vid = _ready(
                c, f"v{k}.npy", _phantom((16 + 2 * k, 18, 20 - k), seed=k), shading="true" if k % 2 else "false"
            )
            vids.append(vid)
            if k % 2:
                shaded.add(vid)
        reqs = _requests_for(vids, shaded)
        concurrent, errors = [None] * len(reqs), []
        barrier = threading.Barrier(len(reqs))

        def one(i):
            try:
                with httpx.Client(base_url=srv.url, timeout=120) as cc:
                    barrier.wait(30)
                    r = cc.get(reqs[i][0], params=reqs[i][1])
                    concurrent[i] = (r.status_code, r.content)
            except Exception as exc:  # pragma: no cover
                errors.append(repr(exc))

        threads = [threading.Thread(target=one, args=(i,)) for i in range(len(reqs))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors, errors
        sequential = []
        for url, p in reqs:
            r = c.get(url, params=p)
            sequential.append((r.status_code, r.content))
        health = c.get("/api/health").json()
        assert srv.alive()
    assert health["threading_layer"] == layer
    assert all(code == 200 for code, _ in sequential), [code for code, _ in sequential]
    diff = [i for i in range(len(reqs)) if concurrent[i] != sequential[i]]
    assert not diff, f"{len(diff)} of 32 concurrent responses differ from the sequential ones: {diff}"
    assert len({body for _, body in sequential}) == len(reqs)  # 32 different images, not one cached


# ---------------------------------------------------------------------------- memory
@needs_proc
def test_lru_below_the_spectra_keeps_memory_bounded(tmp_path):
    """FVR_CACHE_MB below the uploaded spectra: the LRU evicts, views come back (memory-mapped
    from FVR_DATA_DIR, identical bytes) and resident memory stays under budget + margin."""
    budget = 16
    n_vol, shape = 5, (96, 100, 104)  # ~8.2 MiB of spectra each with shading: 41 MiB in all
    env = {"FVR_CACHE_MB": str(budget), "FVR_FRAME_CACHE_MB": "0.001"}
    with LiveServer(tmp_path / "data", demo=False, env=env) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        pid = srv.proc.pid
        c.get("/api/health")
        base = _proc_status(pid)
        with RssSampler(pid) as rss:
            vids = [_ready(c, f"m{k}.npy", _phantom(shape, seed=k), shading="true") for k in range(n_vol)]
            after_prepare = _proc_status(pid)
            nbytes = sum(c.get(f"/api/volumes/{v}").json()["nbytes"] for v in vids) / 2**20
            params = [{"size": 128, "azimuth": 17}, {"size": 96, "lights": "right:ff3333", "ambient": 0.2}]
            first = {
                (v, i): c.get(f"/api/volumes/{v}/view.png", params=p).content
                for v in vids
                for i, p in enumerate(params)
            }
            steady = []
            for _round in range(2):  # every volume again, in order: each one was evicted meanwhile
                for v in vids:
                    for i, p in enumerate(params):
                        r = c.get(f"/api/volumes/{v}/view.png", params=p)
                        assert r.status_code == 200 and r.content == first[(v, i)], (v, i)
                    cache = c.get("/api/health").json()["cache"]
                    assert cache["spectra_mb"] <= budget, cache
                steady.append(_proc_status(pid))
            maps = Path(f"/proc/{pid}/maps").read_text()
            mapped = {m for m in re.findall(r"([0-9a-f]{24})\.fvr", maps)}
    print(
        f"spectra {nbytes:.1f} MiB, budget {budget} MiB; RSS MiB: start {base['VmRSS']:.0f} "
        f"(anon {base['RssAnon']:.0f}), after preparing {after_prepare['VmRSS']:.0f}, steady "
        f"{[round(s['VmRSS']) for s in steady]} (anon {[round(s['RssAnon']) for s in steady]}), "
        f"peak {rss.peak:.0f} (anon {rss.peak_anon:.0f}); mapped spectra {len(mapped)}"
    )
    assert nbytes > 2 * budget
    assert len(mapped) <= budget // 8 + 1, mapped  # only what the LRU holds is mapped
    # margins: steady state = budget + 40 MiB (frame buffers, encoders, allocator slack);
    # while preparing, one preparation's working memory on top (~57 B per voxel with shading)
    prep_mb = 57 * np.prod(shape) / 2**20
    for s in steady:
        assert s["VmRSS"] - base["VmRSS"] <= budget + 40, (base, s)
        assert s["RssAnon"] - base["RssAnon"] <= budget + 40, (base, s)
    assert rss.peak - base["VmRSS"] <= budget + prep_mb + 40, (rss.peak, base, after_prepare)


# ---------------------------------------------------------------------------- crashes
def _kill(srv: LiveServer) -> None:
    srv.proc.kill()  # SIGKILL: no cleanup of any kind
    srv.proc.wait(20)
    srv.stop()


def _tmp_leftovers(data: Path):
    return [p.name for p in data.iterdir() if ".tmp-" in p.name] + [p.name for p in (data / "tmp").iterdir()]


def _references(c, vids, shaded):
    ref = {}
    for v in vids:
        for p in (
            {"size": 80, "azimuth": 33, "elevation": -12},
            {"size": 64, "lights": "top:ffffff", "ambient": 0.1} if v in shaded else {"size": 64, "mode": "xray"},
        ):
            r = c.get(f"/api/volumes/{v}/view.png", params=p)
            assert r.status_code == 200
            ref[(v, json.dumps(p, sort_keys=True))] = r.content
    return ref


def _check_references(c, ref):
    for (v, p), content in ref.items():
        r = c.get(f"/api/volumes/{v}/view.png", params=json.loads(p))
        assert r.status_code == 200 and r.content == content, (v, p, r.status_code)


def _big(seed):
    return (np.random.default_rng(seed).random((150, 150, 150)) * 100).astype(np.float32)


def test_sigkill_mid_preparation(tmp_path):
    data = tmp_path / "data"
    srv = LiveServer(data, demo=False).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            vids = [_ready(c, "a.npy", _phantom(seed=1), shading="true"), _ready(c, "b.npy", _phantom(seed=2))]
            ref = _references(c, vids, {vids[0]})
            big = _npy(_big(7))
            r = _upload(c, "slow.npy", big, quality="fast", shading="true")
            slow = r.json()["id"]
            t0 = time.monotonic()
            # any stage of fvr.prepare is "in the middle of a preparation"
            while c.get(f"/api/volumes/{slow}").json()["stage"] not in ("transform", "marks", "gradient"):
                assert time.monotonic() - t0 < 60
                time.sleep(0.01)
            time.sleep(0.1)
            assert c.get(f"/api/volumes/{slow}").json()["status"] == "preparing"
        _kill(srv)
        on_disk = json.loads((data / f"{slow}.json").read_text())
        assert on_disk["status"] == "preparing" and not (data / f"{slow}.fvr").exists()
        srv.start()
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            recs = {r["id"]: r for r in c.get("/api/volumes").json()}
            assert recs[vids[0]]["status"] == recs[vids[1]]["status"] == "ready"
            assert recs[slow]["status"] == "failed" and "interrupted" in recs[slow]["error"]
            assert "interrupted" in _detail(c.get(f"/api/volumes/{slow}/view.png"), 409)
            _check_references(c, ref)  # every ready volume served identically
            assert not _tmp_leftovers(data)
            # uploading it again prepares it again, under the same id
            again = _upload(c, "slow.npy", big, quality="fast", shading="true")
            assert again.status_code == 202 and again.json()["id"] == slow
            _wait(c, slow)
            assert c.get(f"/api/volumes/{slow}/view.png", params={"size": 48}).status_code == 200
    finally:
        srv.stop()


def _kill_while_written(srv, data: Path, vid: str):
    """SIGKILL the server once some of ``vid``'s spectrum file is written (prepare's temporary
    name in ``tmp/``: ``.<id>.fvr.tmp-PID``); the name seen and its size then."""
    prefix = f".{vid}.fvr.tmp-"
    seen, t0 = None, time.monotonic()
    while seen is None and time.monotonic() - t0 < 120:
        for e in os.scandir(data / "tmp"):
            if e.name.startswith(prefix):
                seen = e.name
                break
    assert seen, "the spectrum's temporary file never appeared"
    size = 0
    while size < 1 << 16:  # some of it written (or, if we were slow, already renamed)
        try:
            size = (data / "tmp" / seen).stat().st_size
        except FileNotFoundError:
            size = None
            break
    srv.proc.kill()
    _kill(srv)
    return seen, size


def test_sigkill_mid_spectrum_write(tmp_path):
    """SIGKILL while a spectrum file is being written: the half-written file is a temporary
    name in tmp/, removed on restart, and never served.  Killed while the first (plain) part is
    written, the volume is reported failed (or, had the rename happened, ready and verified);
    killed while its gradient part is written, it stays ready with its plain spectrum (the same
    views as before), lit views answer 409 naming the interruption, and uploading the volume
    again prepares the gradient part."""
    data = tmp_path / "data"
    srv = LiveServer(data, demo=False).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            vids = [_ready(c, "a.npy", _phantom(seed=3), shading="true")]
            ref = _references(c, vids, set(vids))
            big = _npy(_big(8))
            vid = _upload(c, "w.npy", big, quality="fast", shading="true").json()["id"]
        seen, size = _kill_while_written(srv, data, vid)
        srv.start()
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            rec = c.get(f"/api/volumes/{vid}").json()
            assert rec["status"] in ("failed", "ready"), rec
            if rec["status"] == "failed":
                assert "interrupted" in rec["error"] and not (data / f"{vid}.fvr").exists()
                _detail(c.get(f"/api/volumes/{vid}/view.png"), 409)
            else:  # the kill came after the rename: the complete file was verified on start
                import fvr_numba as fvr

                fvr.Spectrum.load(data / f"{vid}.fvr", verify=True)
            _check_references(c, ref)
            assert not _tmp_leftovers(data), _tmp_leftovers(data)
            _upload(c, "w.npy", big, quality="fast", shading="true")
            _wait(c, vid, parts=False)
            plain = c.get(f"/api/volumes/{vid}/view.png", params={"size": 48})
            assert plain.status_code == 200
        print(f"plain part: killed with {seen} at {size} bytes; after restart: {rec['status']}")
        # now while the gradient part is written: the plain one is on disk, and served
        seen, size = _kill_while_written(srv, data, vid)
        srv.start()
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            rec = c.get(f"/api/volumes/{vid}").json()
            assert rec["status"] == "ready", rec
            after = rec["parts"]
            if not rec["parts"]["shading"]:
                assert "interrupted" in rec["shading_error"], rec
                assert "interrupted" in _detail(c.get(f"/api/volumes/{vid}/view.png", params={"lights": "top"}), 409)
                again = c.get(f"/api/volumes/{vid}/view.png", params={"size": 48})
                assert again.status_code == 200 and again.content == plain.content
            _check_references(c, ref)
            assert not _tmp_leftovers(data), _tmp_leftovers(data)
            _upload(c, "w.npy", big, quality="fast", shading="true")
            rec = _wait(c, vid)
            assert rec["parts"] == {"plain": True, "shading": True} and rec["shading_error"] is None
            assert c.get(f"/api/volumes/{vid}/view.png", params={"size": 48, "lights": "top"}).status_code == 200
        print(f"gradient part: killed with {seen} at {size} bytes; after restart: parts {after}")
    finally:
        srv.stop()


def test_corrupt_files_in_data_dir_are_reported_not_served(tmp_path):
    data = tmp_path / "data"
    srv = LiveServer(data, demo=False).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            shape = (20, 22, 18)
            vids = [_ready(c, f"{k}.npy", _phantom(shape, seed=10 + k)) for k in range(6)]
            ref = _references(c, vids, set())
        srv.stop()
        flip, trunc, garbage, swapped, badtype, intact = vids
        # a bit flip inside an array: only the checksum can tell
        p = data / f"{flip}.fvr"
        b = bytearray(p.read_bytes())
        b[len(b) // 2] ^= 0x01
        p.write_bytes(bytes(b))
        # truncated spectrum; garbage record; another volume's (valid!) spectrum; a record of wrong types
        p = data / f"{trunc}.fvr"
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
        (data / f"{garbage}.json").write_bytes(b"\0\xff{not json")
        (data / f"{swapped}.fvr").write_bytes((data / f"{intact}.fvr").read_bytes())
        rec = json.loads((data / f"{badtype}.json").read_text())
        rec["shape"] = "abc"
        (data / f"{badtype}.json").write_text(json.dumps(rec))
        # leftovers of interrupted writes and stray files
        (data / f".{intact}.fvr.tmp-1234").write_bytes(b"FVRSPEC1half")
        (data / f".{intact}.json.tmp-1-2").write_bytes(b"{")
        (data / ("e" * 24 + ".fvr")).write_bytes(b"orphan")
        (data / "notes.json").write_text("{}")
        srv.start()
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            listing = c.get("/api/volumes")
            assert listing.status_code == 200
            recs = {r["id"]: r for r in listing.json()}
            assert garbage not in recs and badtype not in recs  # unreadable records are set aside
            _detail(c.get(f"/api/volumes/{garbage}/view.png"), 404)
            assert recs[trunc]["status"] == "failed" and "truncated" in recs[trunc]["error"]
            assert recs[swapped]["status"] == "failed" and "another volume" in recs[swapped]["error"]
            for v in (trunc, swapped):
                _detail(c.get(f"/api/volumes/{v}/view.png"), 409)
            d = _detail(c.get(f"/api/volumes/{flip}/view.png", params={"size": 40}), 409)
            assert "checksum" in d
            assert c.get(f"/api/volumes/{flip}").json()["status"] == "failed"
            _check_references(c, {k: v for k, v in ref.items() if k[0] == intact})
            assert not _tmp_leftovers(data) and not (data / ("e" * 24 + ".fvr")).exists()
        srv.stop()
        srv.start()  # failures are remembered across restarts, and nothing of them is served
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            for v in (flip, trunc, swapped):
                assert c.get(f"/api/volumes/{v}").json()["status"] == "failed"
                _detail(c.get(f"/api/volumes/{v}/view.png"), 409)
            _check_references(c, {k: v for k, v in ref.items() if k[0] == intact})
            again = _upload(c, "flip.npy", _npy(_phantom(shape, seed=10)), quality="fast")
            assert again.json()["id"] == flip
            _wait(c, flip)
            _check_references(c, {k: v for k, v in ref.items() if k[0] == flip})
            assert c.delete(f"/api/volumes/{trunc}").status_code == 204
            _detail(c.get(f"/api/volumes/{trunc}"), 404)
    finally:
        srv.stop()


# ---------------------------------------------------------------------------- load
def test_views_are_served_during_an_upload(tmp_path):
    """Views of a ready volume while another is uploaded and prepared: every one answered 200, and
    the upload ready.  How fast they stay is a timing: bench.load's "upload while serving" (its
    verdict: p95 during <= max(6 x before, 250 ms))."""
    with LiveServer(tmp_path / "data", demo=False) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        vid = _ready(c, "a.npy", _phantom((48, 48, 48), seed=4))
        rng = np.random.default_rng(0)
        out = {}

        def upload():
            with httpx.Client(base_url=srv.url, timeout=120) as cu:
                r = _upload(cu, "big.npy", _npy(_big(9)), quality="fast", shading="true")
                out["id"] = r.json()["id"]
                out["rec"] = _wait(cu, out["id"])

        t = threading.Thread(target=upload)
        t.start()
        statuses, t_end = [], time.monotonic() + 1.0  # a second of views while it uploads and prepares
        while (t.is_alive() and time.monotonic() < t_end) or len(statuses) < 5:
            p = {"size": 128, "azimuth": float(rng.uniform(-180, 180)), "elevation": float(rng.uniform(-90, 90))}
            statuses.append(c.get(f"/api/volumes/{vid}/view.png", params=p).status_code)
        t.join(120)
        assert out["rec"]["status"] == "ready"
        assert set(statuses) == {200}, statuses
        assert c.get(f"/api/volumes/{out['id']}/view.png", params={"size": 64}).status_code == 200


# ---------------------------------------------------------------------------- store units (no server)
def _rec(k, v, shading=False):
    from fvr_numba.service.store import Record

    return Record(
        id=f"{k:024x}",
        name=f"v{k}",
        shape=list(v.shape),
        dtype="float32",
        format="npy",
        spacing=[1.0, 1.0, 1.0],
        quality="fast",
        shading=shading,
    )


def test_store_recovery_paths(tmp_path):
    """What load_persisted makes of each state a crash can leave behind."""
    import fvr_numba as fvr
    from fvr_numba.service.store import INTERRUPTED, Settings, Store

    store = Store(Settings(data_dir=tmp_path, demo=False))
    v = _phantom()
    done = _rec(1, v)
    store.submit(done, v, wait=True)
    assert done.status == "ready" and fvr.Spectrum.load(tmp_path / f"{done.id}.fvr").info["volume_id"] == done.id
    # what the views are served from is the verified file, memory-mapped
    _, spec = store.spectrum(done.id)
    assert isinstance(spec.data, np.memmap)
    store.close()
    # 1. killed after the spectrum's rename but before the record said ready: recovered
    rec = json.loads((tmp_path / f"{done.id}.json").read_text())
    rec.update(status="preparing", stage="saving", nbytes=0)
    (tmp_path / f"{done.id}.json").write_text(json.dumps(rec))
    # 2. killed while preparing: a record, no spectrum
    lost = dict(rec, id=f"{2:024x}")
    (tmp_path / f"{lost['id']}.json").write_text(json.dumps(lost))
    # 3. a ready record whose spectrum vanished
    gone = dict(rec, id=f"{3:024x}", status="ready")
    (tmp_path / f"{gone['id']}.json").write_text(json.dumps(gone))
    # 4. leftovers: temporary files of both writers, an upload in tmp/, an orphan spectrum
    (tmp_path / f".{done.id}.fvr.tmp-99").write_bytes(b"half")
    (tmp_path / f".{done.id}.json.tmp-99-1").write_bytes(b"{")
    (tmp_path / "tmp" / "upload-abc").write_bytes(b"x")
    (tmp_path / f"{4:024x}.fvr").write_bytes(b"orphan")
    again = Store(Settings(data_dir=tmp_path, demo=False))
    assert again.load_persisted() == 1
    r1, r2, r3 = again.get(done.id), again.get(lost["id"]), again.get(gone["id"])
    assert r1.status == "ready" and r1.nbytes > 0
    assert r2.status == "failed" and r2.error == INTERRUPTED
    assert r3.status == "failed" and "missing" in r3.error
    assert again.startup_report == {
        "ready": 1,
        "failed": 2,
        "recovered": 1,
        "removed_tmp": 3,
        "removed_orphans": 1,
        "set_aside": [],
    }
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file() and p.name != ".lock") == sorted(
        [f"{done.id}.fvr", f"{done.id}.json", f"{lost['id']}.json", f"{gone['id']}.json"]
    )
    assert json.loads((tmp_path / f"{lost['id']}.json").read_text())["status"] == "failed"  # remembered
    img = fvr.render(again.spectrum(done.id)[1], fvr.View(10, 20, 0))
    assert np.isfinite(img).all()
    again.close()


def test_one_server_per_data_directory(server, tmp_path):
    """A second server on a live server's data directory refuses to start (it would delete the
    first's temporary files and call its preparations interrupted); the first is untouched, and
    the lock dies with its holder (the SIGKILL tests restart on the same directory)."""
    from fvr_numba.service.store import DataDirInUse, Settings, Store

    before = sorted(p.name for p in server.data_dir.iterdir())
    env = dict(os.environ, FVR_DATA_DIR=str(server.data_dir), FVR_DEMO="0")
    # `fvr serve` in a process of its own, forked from one that imported the service (testing.live)
    r = server_forker().run(
        ["-m", "fvr_numba.cli", "serve", "--port", str(free_port())], env=env, timeout=120, cwd=ROOT
    )
    assert r.returncode == 2, r.stderr
    assert f"in use by another fvr-numba server (pid {server.proc.pid})" in r.stderr
    with pytest.raises(DataDirInUse, match=str(server.proc.pid)):
        Store(Settings(data_dir=server.data_dir, demo=False))
    assert sorted(p.name for p in server.data_dir.iterdir()) == before
    assert httpx.get(server.url + "/api/health", timeout=30).status_code == 200
    # in one process: the lock is held until close(), then free again
    first = Store(Settings(data_dir=tmp_path, demo=False))
    with pytest.raises(DataDirInUse):
        Store(Settings(data_dir=tmp_path, demo=False))
    first.close()
    again = Store(Settings(data_dir=tmp_path, demo=False))
    assert again.load_persisted() == 0
    counts = [v for k, v in again.startup_report.items() if k != "set_aside"]
    assert sum(counts) == 0 and not again.startup_report["set_aside"]  # .lock is not debris
    again.close()


def test_delete_while_preparing_leaves_no_files(tmp_path):
    from fvr_numba.service.store import Settings, Store

    store = Store(Settings(data_dir=tmp_path, demo=False))
    v = _big(3)[:100]
    rec = _rec(5, v, shading=True)
    store.submit(rec, v)
    assert (tmp_path / f"{rec.id}.json").exists()  # on disk from the start
    time.sleep(0.2)
    store.delete(rec.id)
    store.wait_idle(120)  # the preparation has finished by now
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file() and p.name != ".lock") == []
    assert store.get(rec.id) is None
    store.close()
