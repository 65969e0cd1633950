"""Every decompression is bounded by what its header declares (issue 23, item 4): zip members of
any method through the one bounded member reader on every zip path, zipped zarr stores with
their entry, member, chunk-count, level and codec bounds, and ``predict_read_bytes`` against
the peak a read really holds.

Bombs are a few KB crafted by :mod:`fvr_numba.testing.containers` (members declaring 1000
bytes, holding 16-64 MiB of zeros, with the CRC of their declared bytes); every bound is
asserted on the bytes Python allocated (tracemalloc), never on the clock.
"""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile
import zlib

import numpy as np
import pytest

from fvr_numba import io as fio
from fvr_numba.io import _zip
from fvr_numba.testing.containers import (
    BZIP2,
    DEFLATE,
    LZMA,
    STORED,
    absurd_chunk_store,
    crafted_zip,
    npy_member_header,
    ome_store,
    zarr_v2_metadata,
)

METHODS = {"deflate": DEFLATE, "bzip2": BZIP2, "lzma": LZMA}
#: zeros held: at least twice the most a bounded read may hold (2 MiB, 4 for a DICOM series), which
#: a reader inflating the whole member would hold; bzip2 and lzma compress zeros slowly (0.7 s for
#: 64 MiB of bzip2, 0.35 s for 16 MiB of lzma), deflate's are copies of one piece (free)
BOMB = {DEFLATE: 64 << 20, BZIP2: 16 << 20, LZMA: 8 << 20}
MiB = 1 << 20


def peak(fn):
    """(what ``fn()`` returned or raised, the most bytes Python held meanwhile above the start)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    try:
        try:
            out = fn()
        except Exception as exc:  # the test looks at it
            out = exc
        return out, tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


@pytest.fixture(scope="module", params=list(METHODS))
def method(request):
    return METHODS[request.param]


def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    return p


# ---------------------------------------------------------------------------- the member reader
@pytest.mark.parametrize("m", [STORED, DEFLATE, BZIP2, LZMA])
def test_member_reader_round_trips_every_method(m):
    data = bytes(np.random.default_rng(m).integers(0, 256, 300_000, dtype=np.uint8)) + bytes(200_000)
    for archive in (crafted_zip([("a.bin", data), ("d/b", b"xy")], m), _stdlib_zip(data, m)):
        with fio.open_zip(io.BytesIO(archive), "t") as zf:
            assert zf.read("a.bin") == data
            with zf.open("a.bin") as f:  # in pieces, as the npz reader reads
                assert b"".join(iter(lambda f=f: f.read(7777), b"")) == data


def _stdlib_zip(data, m):
    bio = io.BytesIO()
    with zipfile.ZipFile(bio, "w", m) as zf:
        zf.writestr("a.bin", data)
        zf.writestr("d/b", b"xy")
    return bio.getvalue()


def test_the_stdlib_reader_is_not_bounded_but_ours_is():
    """Why there is one member reader: zipfile's read of a bzip2 member inflates a whole chunk
    before cutting it to the declared size (here 64 MiB held for 1000 declared bytes, and no
    error: the CRC is the declared bytes')."""
    bomb = crafted_zip([("bomb", b"", 64 << 20, 1000)], BZIP2)
    assert len(bomb) < 1024
    got, held = peak(lambda: zipfile.ZipFile(io.BytesIO(bomb)).read("bomb"))
    assert got == bytes(1000) and held > 32 * MiB
    got, held = peak(lambda: fio.open_zip(io.BytesIO(bomb), "t").read("bomb"))
    assert isinstance(got, fio.VolumeError) and held < MiB
    assert "member 'bomb' inflates to more than its declared size of 1,000 bytes" in str(got)


def test_member_reader_refuses_bombs_early(method):
    bomb = crafted_zip([("x/bomb.bin", b"abc", BOMB[method], 1000)], method)
    assert len(bomb) < 80_000
    for read in (lambda zf: zf.read("x/bomb.bin"), lambda zf: zf.open("x/bomb.bin").read(5000)):
        got, held = peak(lambda read=read: read(fio.open_zip(io.BytesIO(bomb), "upload")))
        assert isinstance(got, fio.VolumeError), got
        assert "member 'bomb.bin' inflates to more than its declared size of 1,000 bytes" in str(got)
        assert held < 2 * MiB
    # asking for less than the declared size never inflates more than asked (plus one input piece)
    with fio.open_zip(io.BytesIO(bomb), "upload") as zf:
        got, held = peak(lambda: zf.open("x/bomb.bin").read(132))
    assert got == b"abc" + bytes(129) and held < 2 * MiB


def test_member_reader_checks_crc_truncation_and_method():
    good = crafted_zip([("a", b"0123456789" * 50)], STORED)
    bad = bytearray(good)
    bad[good.index(b"0123") + 7] ^= 1
    with fio.open_zip(io.BytesIO(bytes(bad)), "t") as zf, pytest.raises(fio.VolumeError, match="CRC"):
        zf.read("a")
    short = crafted_zip([("a", b"", 100, 5000)], DEFLATE)  # holds 100, declares 5000
    with fio.open_zip(io.BytesIO(short), "t") as zf, pytest.raises(fio.VolumeError, match="100 of its declared 5,000"):
        zf.read("a")
    odd = bytearray(crafted_zip([("a", b"hello")], DEFLATE))
    for sig in (b"PK\x03\x04", b"PK\x01\x02"):  # the method field of both headers: 9 (deflate64)
        at = odd.index(sig) + (8 if sig == b"PK\x03\x04" else 10)
        odd[at : at + 2] = (9).to_bytes(2, "little")
    with fio.open_zip(io.BytesIO(bytes(odd)), "t") as zf, pytest.raises(fio.VolumeError, match="method 9"):
        zf.read("a")
    enc = bytearray(good)
    for sig, at in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        i = enc.index(sig) + at
        enc[i] |= 1
    with fio.open_zip(io.BytesIO(bytes(enc)), "t") as zf, pytest.raises(fio.VolumeError, match="encrypted"):
        zf.read("a")


# ---------------------------------------------------------------------------- the six zip paths
def test_one_member_reader_for_every_zip_path():
    """No reader opens a zip but through open_zip (the bounded member reader); zarr's ZipStore is
    used only through the guarded subclass that opens it so."""
    from pathlib import Path

    for p in sorted(Path(fio.__file__).parent.glob("*.py")):
        text = p.read_text(encoding="utf-8")
        if p.name != "_zip.py":
            assert "zipfile.ZipFile(" not in text, p.name
        if p.name != "zarr.py":
            assert "ZipStore" not in text, p.name


def test_sniffing_reads_a_bounded_prefix(tmp_path, method):
    """Telling a zip's kind reads the first 132 bytes of its members: never more, whatever the method."""
    p = _write(tmp_path, "upload.bin", crafted_zip([("IM1", b"x" * 128 + b"DICM", BOMB[method], 2000)], method))
    got, held = peak(lambda: fio.sniff_format(p, "series.zip"))
    assert got == "dicom" and held < 2 * MiB


def test_npz_member_bomb(tmp_path, method):
    head = npy_member_header((8, 8, 8))
    p = _write(tmp_path, "a.npz", crafted_zip([("a.npy", head, BOMB[method], len(head) + 512)], method))
    got, held = peak(lambda: fio.read_volume(p))
    assert isinstance(got, fio.VolumeError) and "declared size" in str(got) and "'a.npy'" in str(got)
    assert held < 2 * MiB


def test_stack_member_bomb(tmp_path, method):
    members = [("s0", bytes(64)), ("s1", b"", BOMB[method], 64)]
    p = _write(tmp_path, "s.zip", crafted_zip(members, method))
    got, held = peak(lambda: fio.read_volume(p, fmt="stack", shape="2,4,8", dtype="uint16"))
    assert isinstance(got, fio.VolumeError) and "'s1' inflates to more than its declared size of 64" in str(got)
    assert held < 2 * MiB


def test_dicom_member_bomb(tmp_path, method):
    pytest.importorskip("pydicom")
    from fvr_numba.testing.dicom import series

    members = series(3) + [("IM9.dcm", b"\0" * 128 + b"DICM", BOMB[method], 4096)]
    p = _write(tmp_path, "upload.bin", crafted_zip(members, method))
    got, held = peak(lambda: fio.read_volume(p, name="series.zip"))
    assert isinstance(got, fio.VolumeError) and "'IM9.dcm' inflates to more than its declared size" in str(got)
    assert held < 4 * MiB


def test_zarr_metadata_and_chunk_bombs(tmp_path, method):
    pytest.importorskip("zarr")
    meta = zarr_v2_metadata((4, 4, 4), (4, 4, 4), "|u1")
    p = _write(tmp_path, "m.zip", crafted_zip([(".zarray", meta, BOMB[method], len(meta))], method))
    got, held = peak(lambda: fio.read_volume(p, name="m.zip", fmt="zarr"))
    assert isinstance(got, fio.VolumeError) and "'.zarray' inflates" in str(got) and held < 2 * MiB
    p = _write(tmp_path, "c.zip", crafted_zip([(".zarray", meta), ("0.0.0", b"", BOMB[method], 64)], method))
    got, held = peak(lambda: fio.read_volume(p, name="c.zip", fmt="zarr"))
    assert isinstance(got, fio.VolumeError) and "'0.0.0' inflates" in str(got) and held < 2 * MiB


# ---------------------------------------------------------------------------- zipped zarr stores
zarr = pytest.importorskip("zarr")


def test_absurd_chunk_count_is_refused_from_the_metadata(tmp_path):
    data = absurd_chunk_store(200)
    assert len(data) < 400
    p = _write(tmp_path, "upload-1a2b3c4d", data)
    got, held = peak(lambda: fio.read_volume(p, name="scan.zip", fmt="zarr", max_voxels=10**7))
    assert isinstance(got, fio.VolumeError) and "8,000,000 chunks" in str(got), got
    assert held < 4 * MiB
    assert "upload-1a2b3c4d" not in str(got) and str(tmp_path) not in str(got) and "scan.zip" in str(got)


def test_ome_level_list_is_capped(tmp_path):
    from fvr_numba.io.zarr import MAX_DATASETS

    p = _write(tmp_path, "ome.zip", ome_store(4_000))  # 125 times the cap
    calls = []
    real = zarr.Group.__getitem__
    try:
        zarr.Group.__getitem__ = lambda self, k: calls.append(k) or real(self, k)
        got, _ = peak(lambda: fio.read_volume(p, fmt="zarr"))
    finally:
        zarr.Group.__getitem__ = real
    assert isinstance(got, fio.VolumeError) and f"4,000 datasets (levels), more than {MAX_DATASETS}" in str(got)
    assert calls == []  # refused before any level is looked up
    _write(tmp_path, "few.zip", ome_store(3))  # within the cap: level 0 is read (its chunk is missing)
    with pytest.raises(fio.VolumeError, match="missing from the store"):
        fio.read_volume(tmp_path / "few.zip", fmt="zarr")


def test_member_caps_of_a_zipped_store(tmp_path):
    from fvr_numba.io.zarr import MAX_METADATA_BYTES

    big = zarr_v2_metadata((4, 4, 4), (4, 4, 4), "|u1") + b" " * MAX_METADATA_BYTES
    _write(tmp_path, "m.zip", crafted_zip([(".zarray", big)], DEFLATE))
    with pytest.raises(fio.VolumeError, match=r"metadata member '\.zarray' declares"):
        fio.read_volume(tmp_path / "m.zip", fmt="zarr")
    # a chunk member declaring far more than its 4 x 4 x 4 chunk (64 bytes) could hold
    meta = zarr_v2_metadata((8, 4, 4), (4, 4, 4), "|u1")
    _write(tmp_path, "c.zip", crafted_zip([(".zarray", meta), ("0.0.0", bytes(64)), ("1.0.0", bytes(1 << 20))]))
    lazy, m = fio.read_volume(tmp_path / "c.zip", fmt="zarr", lazy=True)
    assert m["missing_chunks"] == 0
    np.testing.assert_array_equal(lazy[0], np.zeros((4, 4), np.uint8))
    with pytest.raises(fio.VolumeError, match=r"member '1\.0\.0' declares 1,048,576 bytes"):
        np.asarray(lazy)


def test_zipped_store_entry_cap(tmp_path, monkeypatch):
    monkeypatch.setattr(_zip, "MAX_ZIP_ENTRIES", 50)
    meta = zarr_v2_metadata((60, 1, 1), (1, 1, 1), "|u1")
    _write(tmp_path, "e.zip", crafted_zip([(".zarray", meta)] + [(f"{k}.0.0", b"\1") for k in range(60)], STORED))
    with pytest.raises(fio.VolumeError, match="61 entries, more than 50"):
        fio.read_volume(tmp_path / "e.zip", fmt="zarr")


def _codec_store(tmp_path, name, compressor, chunk: bytes, shape=(8, 8, 8)):
    meta = zarr_v2_metadata(shape, shape, "<u2", compressor=compressor)
    return _write(tmp_path, name, crafted_zip([(".zarray", meta), ("0.0.0", chunk)], STORED))


def test_codecs_decode_at_most_their_chunk(tmp_path):
    """A 1 KiB chunk (8^3 uint16) whose codec would inflate 16 MiB (four times the bound), or
    whose header declares 256 MiB: refused, holding about the chunk's own bytes."""
    numcodecs = pytest.importorskip("numcodecs")
    c = zlib.compressobj(9)
    bomb = c.compress(bytes(16 << 20)) + c.flush()
    cases = {
        "zlib": ({"id": "zlib", "level": 9}, bomb),
        "gzip": ({"id": "gzip", "level": 9}, numcodecs.GZip(9).encode(bytes(16 << 20))),
        "zstd": ({"id": "zstd", "level": 1}, numcodecs.Zstd(1).encode(bytes(256 << 20))),
    }
    # headers that lie: a small honest chunk declaring 256 MiB
    for name, at in (("blosc", 4), ("lz4", 0)):
        codec = numcodecs.get_codec({"id": name})
        lie = bytearray(codec.encode(bytes(1024)))
        lie[at : at + 4] = (256 << 20).to_bytes(4, "little")
        cases[name] = (codec.get_config(), bytes(lie))
    for name, (cfg, chunk) in cases.items():
        p = _codec_store(tmp_path, f"{name}.zip", cfg, chunk)
        got, held = peak(lambda p=p: fio.read_volume(p, fmt="zarr"))
        assert isinstance(got, fio.VolumeError), (name, got)
        assert "more than its" in str(got) and "bomb" in str(got), (name, got)
        assert held < 4 * MiB, (name, held)
    # an honest chunk of each still reads
    vol = np.arange(512, dtype="<u2").reshape(8, 8, 8)
    for name in ("zlib", "gzip", "bz2", "lzma", "blosc", "zstd", "lz4"):
        codec = numcodecs.get_codec({"id": name})
        p = _codec_store(tmp_path, f"ok-{name}.zip", codec.get_config(), codec.encode(vol.tobytes()))
        got, _ = fio.read_volume(p, fmt="zarr")
        np.testing.assert_array_equal(got, vol)


def test_v3_codec_bomb_and_unbounded_codecs_refused(tmp_path):
    import shutil

    vol = np.arange(512, dtype=np.uint16).reshape(8, 8, 8)
    a = zarr.create_array(
        store=str(tmp_path / "g.zarr"), shape=vol.shape, chunks=vol.shape, dtype="uint16",
        zarr_format=3, compressors=[zarr.codecs.GzipCodec()],
    )  # fmt: skip
    a[:] = vol
    chunk = tmp_path / "g.zarr" / "c" / "0" / "0" / "0"
    import gzip

    chunk.write_bytes(gzip.compress(bytes(16 << 20), 9))  # 16 MiB: four times the bound
    got, held = peak(lambda: fio.read_volume(tmp_path / "g.zarr"))
    assert isinstance(got, fio.VolumeError) and "bomb" in str(got) and held < 4 * MiB
    # a v2 filter whose output cannot be bounded is refused by name before any chunk is read
    shutil.rmtree(tmp_path / "g.zarr")
    meta = json.loads(zarr_v2_metadata(vol.shape, vol.shape, "<u2"))
    meta["filters"] = [{"id": "base64"}]
    _write(tmp_path, "f.zip", crafted_zip([(".zarray", json.dumps(meta).encode())]))
    with pytest.raises(fio.VolumeError, match="filter 'base64' is not read"):
        fio.read_volume(tmp_path / "f.zip", fmt="zarr")


# ---------------------------------------------------------------------------- missing chunks
def test_missing_chunks_key_mismatch_and_fill(tmp_path):
    vol = np.arange(8 * 8 * 8, dtype=np.uint16).reshape(8, 8, 8) + 1
    z = zarr.create_array(
        store=str(tmp_path / "s.zarr"), shape=vol.shape, chunks=(4, 8, 8), dtype="uint16", zarr_format=2,
        chunk_key_encoding={"name": "v2", "separator": "/"},
    )  # fmt: skip
    z[:] = vol
    fio.read_volume(tmp_path / "s.zarr")  # as written: fine
    meta = json.loads((tmp_path / "s.zarr" / ".zarray").read_text())
    meta["dimension_separator"] = "."  # the files are 0/0/0, the metadata says 0.0.0: every chunk missing
    (tmp_path / "s.zarr" / ".zarray").write_text(json.dumps(meta))
    with pytest.raises(fio.VolumeError, match=r"2 of the array's 2 chunks are not in the store.*dimension_separator"):
        fio.read_volume(tmp_path / "s.zarr")
    # half the chunks under the right names, the rest under others: refused too (it would be blank)
    meta["compressor"] = None
    members = [(".zarray", json.dumps(meta).encode()), ("0.0.0", bytes(512)), ("1/0/0", bytes(512))]
    _write(tmp_path, "half.zip", crafted_zip(members))
    with pytest.raises(fio.VolumeError, match=r"1 of the array's 2 chunks are not in the store.*other files"):
        fio.read_volume(tmp_path / "half.zip", fmt="zarr")
    # no fill value: a missing chunk's voxels are undefined
    meta["fill_value"] = None
    _write(tmp_path, "nofill.zip", crafted_zip([(".zarray", json.dumps(meta).encode()), ("0.0.0", bytes(512))]))
    with pytest.raises(fio.VolumeError, match="declares no fill value"):
        fio.read_volume(tmp_path / "nofill.zip", fmt="zarr")
    # a sparse store (zarr writes no chunk that is all fill value) is read and its gaps counted
    meta["fill_value"] = 0
    _write(tmp_path, "sparse.zip", crafted_zip([(".zarray", json.dumps(meta).encode()), ("0.0.0", bytes(512))]))
    got, m = fio.read_volume(tmp_path / "sparse.zip", fmt="zarr")
    assert m["missing_chunks"] == 1 and m["chunks"] == 2 and not got.any()


def test_zarr_messages_name_the_upload(tmp_path):
    p = _write(tmp_path, "upload-0badc0de", crafted_zip([(".zarray", b"{not json")]))
    with pytest.raises(fio.VolumeError) as info:
        fio.read_volume(p, name="my scan.zip", fmt="zarr")
    text = str(info.value)
    assert text.startswith("my scan.zip: ") and "upload-0badc0de" not in text and str(tmp_path) not in text


# ---------------------------------------------------------------------------- predict_read_bytes
def _cases(tmp_path):
    """(name, path, reader keywords) of small files of every format."""
    from PIL import Image

    rng = np.random.default_rng(3)
    v16 = rng.integers(0, 3000, (24, 40, 48)).astype(np.int16)
    v32 = rng.random((24, 40, 48)).astype(np.float32)
    out = []
    np.save(tmp_path / "a.npy", np.asfortranarray(v32).astype(">f4"))
    out.append(("npy", tmp_path / "a.npy", {}))
    np.savez_compressed(tmp_path / "a.npz", a=v16)
    out.append(("npz", tmp_path / "a.npz", {}))
    v16.astype(">i2").tofile(tmp_path / "a.raw")
    out.append(("raw", tmp_path / "a.raw", {"shape": "24,40,48", "dtype": "int16", "byteorder": "big"}))
    hdr = (
        b"NRRD0004\ntype: float\ndimension: 3\nsizes: 48 40 24\nendian: big\nencoding: gzip\n"
        b"space: left-posterior-superior\nspace directions: (-1,0,0) (0,1,0) (0,0,2)\n\n"
    )
    import gzip

    (tmp_path / "a.nrrd").write_bytes(hdr + gzip.compress(v32.astype(">f4").tobytes(), 1))
    out.append(("nrrd", tmp_path / "a.nrrd", {}))
    with zipfile.ZipFile(tmp_path / "r.zip", "w", zipfile.ZIP_BZIP2) as zf:
        for k in range(24):
            zf.writestr(f"s{k}", v16[k].astype(">i2").tobytes())
    out.append(("stack", tmp_path / "r.zip", {"shape": "24,40,48", "dtype": "int16", "byteorder": "big"}))
    frames = [Image.fromarray(v16[k].astype(np.uint16)) for k in range(24)]
    frames[0].save(tmp_path / "m.tif", save_all=True, append_images=frames[1:])
    out.append(("tiff", tmp_path / "m.tif", {}))
    a = zarr.create_array(store=str(tmp_path / "z.zarr"), shape=v32.shape, chunks=(8, 20, 24), dtype="float32")
    a[:] = v32
    out.append(("zarr", tmp_path / "z.zarr", {}))
    try:
        from fvr_numba.testing.dicom import dicom_slice, zip_series

        members = [(f"s/{k}.dcm", dicom_slice(k, shape=(40, 48), pixels=v16[k], slope=1e7)) for k in range(24)]
        (tmp_path / "d.zip").write_bytes(zip_series(members))
        out.append(("dicom", tmp_path / "d.zip", {}))
    except ImportError:
        pass
    return out


def test_predicted_read_bytes_bound_the_measured_peak(tmp_path):
    for name, path, kw in _cases(tmp_path):
        predicted = fio.predict_read_bytes(path, **kw)
        got, held = peak(lambda path=path, kw=kw: fio.read_volume(path, **kw))
        assert not isinstance(got, Exception), (name, got)
        vol = got[0]
        assert held <= predicted, (name, held, predicted)
        # and not absurdly above it: a few copies of the volume plus the fixed overhead
        assert predicted <= 20 * vol.nbytes + 8 * MiB, (name, predicted, vol.nbytes)


def test_predict_counts_what_members_inflate_to(tmp_path):
    """The slice-stack zip of issue 23 (members of 1.5 GiB of zeros each) at a small scale: the
    prediction is what the members inflate to, read from the directory alone (nothing inflated)."""
    members = [(f"s{k}", b"", 16 << 20, None) for k in range(3)]
    p = _write(tmp_path, "stack.zip", crafted_zip(members, DEFLATE))
    assert p.stat().st_size < 200_000
    got, held = peak(lambda: fio.predict_read_bytes(p, shape="3,2048,4096", dtype="uint16", max_voxels=1 << 26))
    assert got >= 2 * 3 * (16 << 20) and held < MiB  # the members held, then the volume made of them


def test_predict_raises_the_readers_errors(tmp_path):
    (tmp_path / "t.npy").write_bytes(npy_member_header((100, 100, 100)) + b"\0" * 10)
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.predict_read_bytes(tmp_path / "t.npy", max_voxels=10**7)
    with pytest.raises(fio.VolumeTooLargeError):
        fio.predict_read_bytes(tmp_path / "t.npy", max_voxels=1000)
    assert fio.read_header(tmp_path / "t.npy")["shape"] == [100, 100, 100]  # the header still answers
    with pytest.raises(TypeError, match="colour"):
        fio.predict_read_bytes(tmp_path / "t.npy", colour="red")
    (tmp_path / "c.zip").write_bytes(b"PK\x03\x04" + bytes(100))
    with pytest.raises(fio.VolumeError, match="not a valid zip"):
        fio.predict_read_bytes(tmp_path / "c.zip")
    with pytest.raises(fio.VolumeError, match="8,000,000 chunks"):
        fio.predict_read_bytes(_write(tmp_path, "a.zip", absurd_chunk_store(200)), fmt="zarr")
