"""Slice stacks (fvr_numba.stacks): archives of image or raw slices, detached NRRD headers,
multi-page TIFF, atlases; the real datasets of ../shared/data as they are published; bad
archives."""

import io
import re
import struct
import tarfile
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fvr_numba import io as fio
from fvr_numba.io import stacks

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RNG = np.random.default_rng(7)


def _vol(shape=(12, 9, 14), dtype=np.uint16, hi=4000):
    return RNG.integers(0, hi, size=shape).astype(dtype)


def _png(a: np.ndarray, mode=None) -> bytes:
    bio = io.BytesIO()
    Image.fromarray(a, mode=mode).save(bio, format="PNG") if mode else Image.fromarray(a).save(bio, format="PNG")
    return bio.getvalue()


def _tar(path, members, mode="w:gz"):
    with tarfile.open(path, mode) as tf:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    return path


def _zip(path, members):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return path


def _shuffled(members):
    order = RNG.permutation(len(members))
    return [members[i] for i in order]


# ---------------------------------------------------------------------------- image slices
@pytest.mark.parametrize("container", ["tar.gz", "zip", "tar"])
def test_png_slices_in_natural_order(tmp_path, container):
    """Unpadded numbers (s1 .. s12) in a shuffled archive come back in natural order, 16-bit
    values exact; the format is found from the name alone."""
    v = _vol()
    members = _shuffled([(f"scan/s{k + 1}.png", _png(v[k])) for k in range(len(v))])
    p = tmp_path / f"stack.{container}"
    if container == "zip":
        _zip(p, members)
    else:
        _tar(p, members, "w:gz" if container == "tar.gz" else "w")
    got, meta = fio.read_volume(p)
    assert meta["format"] == "stack" and meta["kind"] == "image slices" and meta["slices"] == len(v)
    assert got.dtype == np.uint16 and np.array_equal(got, v)
    assert meta["spacing"] == (1.0, 1.0, 1.0)
    got2, meta2 = fio.read_volume(p, spacing="2,0.5,0.5")
    assert np.array_equal(got2, v) and meta2["spacing"] == (2.0, 0.5, 0.5)


def test_grey_saved_as_rgb_and_8bit(tmp_path):
    v = _vol(dtype=np.uint8, hi=255)
    members = [(f"{k:03d}.png", _png(np.repeat(v[k][..., None], 3, axis=2))) for k in range(len(v))]
    members.append(("README.txt", b"notes"))
    members.append(("__MACOSX/._000.png", b"junk"))
    got, _ = fio.read_volume(_zip(tmp_path / "rgb.zip", members))
    assert got.dtype == np.uint8 and np.array_equal(got, v)


def test_tiff_slices_and_multipage_tiff(tmp_path):
    v = RNG.standard_normal((6, 10, 7)).astype(np.float32)
    members = []
    for k in range(len(v)):
        bio = io.BytesIO()
        Image.fromarray(v[k], mode="F").save(bio, format="TIFF")
        members.append((f"img_{k}.tif", bio.getvalue()))
    got, _ = fio.read_volume(_tar(tmp_path / "f.tgz", members))
    assert got.dtype == np.float32 and np.array_equal(got, v)
    # one multi-page TIFF: a page a slice
    u = _vol((5, 8, 11))
    frames = [Image.fromarray(s) for s in u]
    p = tmp_path / "pages.tif"
    frames[0].save(p, save_all=True, append_images=frames[1:])
    got, meta = fio.read_volume(p)
    assert meta["format"] == "tiff" and meta["slices"] == 5 and np.array_equal(got, u)
    assert fio.sniff_format(p, None) == "tiff"  # by its magic bytes too


# ---------------------------------------------------------------------------- atlases
def test_atlas_tiles_row_by_row(tmp_path):
    """One image of 2 x 3 tiles holding 5 slices (the sixth tile spare), as PNG and as a
    one-page TIFF; tile k at row k // 3, column k % 3."""
    v = _vol((5, 6, 7))
    atlas = np.zeros((2 * 6, 3 * 7), np.uint16)
    for k in range(5):
        r, c = divmod(k, 3)
        atlas[r * 6 : (r + 1) * 6, c * 7 : (c + 1) * 7] = v[k]
    (tmp_path / "a.png").write_bytes(_png(atlas))
    got, meta = fio.read_volume(tmp_path / "a.png", shape="5,6,7")
    assert meta["format"] == "atlas" and meta["tiles"] == [2, 3] and np.array_equal(got, v)
    Image.fromarray(atlas).save(tmp_path / "a.tif")
    got, meta = fio.read_volume(tmp_path / "a.tif", shape="5,6,7")
    assert meta["format"] == "atlas" and np.array_equal(got, v)
    with pytest.raises(fio.VolumeError, match="atlas needs shape"):
        fio.read_volume(tmp_path / "a.tif")
    for shape in ("7,6,7", "5,5,7", "5,6,8"):
        with pytest.raises(fio.VolumeError, match="does not hold"):
            fio.read_volume(tmp_path / "a.png", shape=shape)
    with pytest.raises(fio.VolumeTooLargeError):
        fio.read_volume(tmp_path / "a.png", shape="5,6,7", max_voxels=100)
    # a multi-page TIFF says its layout itself: a shape (say, left over on the page) is ignored
    u = _vol((4, 6, 7))
    frames = [Image.fromarray(s) for s in u]
    frames[0].save(tmp_path / "m.tif", save_all=True, append_images=frames[1:])
    got, meta = fio.read_volume(tmp_path / "m.tif", shape="9,9,9")
    assert meta["format"] == "tiff" and np.array_equal(got, u)


# ---------------------------------------------------------------------------- raw slices
def test_raw_slices_need_and_use_their_layout(tmp_path):
    v = _vol(dtype=np.int16, hi=3000)
    p = _tar(
        tmp_path / "ct.tar.gz", _shuffled([(f"CT/ct.{k + 1}", v[k].astype(">i2").tobytes()) for k in range(len(v))])
    )
    with pytest.raises(fio.VolumeError, match="raw slices need shape"):
        fio.read_volume(p)
    nz, ny, nx = v.shape
    got, meta = fio.read_volume(p, shape=f"{nz},{ny},{nx}", dtype="int16", byteorder="big")
    assert meta["kind"] == "raw slices" and got.dtype == np.int16 and np.array_equal(got, v)
    with pytest.raises(fio.VolumeError, match=f"needs {nz + 1} slices"):
        fio.read_volume(p, shape=f"{nz + 1},{ny},{nx}", dtype="int16")
    with pytest.raises(fio.VolumeError, match="needs exactly"):
        fio.read_volume(p, shape=f"{nz},{ny},{nx + 1}", dtype="int16")
    # square slices of equal size: the refusal suggests the layout (the page fills it in), with
    # the byte order under which a slice is smooth, or in which 8-bit values stored in 16 bits
    # are not all multiples of 256
    yy, xx = np.mgrid[0:32, 0:32]
    smooth = (1000 + 900 * np.sin(xx / 5.0) * np.cos(yy / 7.0)).astype(np.uint16)
    for order, data, want in (
        ("big", smooth.astype(">u2").tobytes(), "byteorder=big"),
        ("little", smooth.astype("<u2").tobytes(), "byteorder=little"),
        ("8 in 16", (smooth // 8).astype("<u2").tobytes(), "byteorder=little"),
        ("empty", bytes(2 * 32 * 32), "dtype=uint16$"),
    ):
        sq = _tar(tmp_path / "sq.tar", [(f"s{k}", data) for k in range(5)], "w")
        with pytest.raises(fio.VolumeError, match="shape=5,32,32 dtype=uint16") as info:
            fio.read_volume(sq)
        assert re.search(want, str(info.value)), (order, str(info.value))
    # nameless upload: the gzip stream is sniffed as a tar, not taken for a NIfTI
    assert fio.sniff_format(p, None) == "stack" and fio.sniff_format(p, "upload.bin") == "stack"


# ---------------------------------------------------------------------------- detached NRRD
@pytest.mark.parametrize("form", ["pattern", "padded", "list", "single", "gzip"])
def test_detached_nrrd_header_with_its_data_files(tmp_path, form):
    v = _vol(dtype=np.int16, hi=3000)
    nz, ny, nx = v.shape
    enc = "gzip" if form == "gzip" else "raw"
    slices = [v[k].astype("<i2").tobytes() for k in range(nz)]
    if form == "gzip":
        import gzip

        slices = [gzip.compress(s) for s in slices]
    names = {
        "pattern": [f"q.{k + 1}" for k in range(nz)],
        "padded": [f"q{k:03d}.raw" for k in range(nz)],
        "list": [f"data/part{k}" for k in range(nz)],
        "single": ["all.raw"],
        "gzip": [f"q.{k + 1}" for k in range(nz)],
    }[form]
    spec = {
        "pattern": f"q.%d 1 {nz} 1",
        "padded": f"q%03d.raw 0 {nz - 1} 1",
        "list": "LIST",
        "single": "all.raw",
        "gzip": f"q.%d 1 {nz} 1",
    }[form]
    hdr = (
        f"NRRD0004\ndimension: 3\nsizes: {nx} {ny} {nz}\nspacings: 0.5 0.7 2.5\nendian: little\n"
        f"type: short\nencoding: {enc}\ndata file: {spec}\n"
    )
    if form == "list":
        hdr += "".join(n + "\n" for n in names)
    datas = [b"".join(slices)] if form == "single" else slices
    members = [(f"head/{n}", d) for n, d in zip(names, datas)] + [("head/vol.nhdr", hdr.encode())]
    got, meta = fio.read_volume(_tar(tmp_path / "h.tar.gz", _shuffled(members)))
    assert meta["kind"] == "detached NRRD" and np.array_equal(got, v)
    assert meta["spacing"] == (2.5, 0.7, 0.5) and meta["slices"] == len(names)


def test_detached_nrrd_never_leaves_the_archive(tmp_path):
    hdr = b"NRRD0004\ndimension: 3\nsizes: 4 4 2\ntype: uchar\nencoding: raw\ndata file: ../../etc/passwd\n"
    with pytest.raises(fio.VolumeError, match="inside the archive"):
        fio.read_volume(_zip(tmp_path / "a.zip", [("v.nhdr", hdr)]))
    hdr = b"NRRD0004\ndimension: 3\nsizes: 4 4 2\ntype: uchar\nencoding: raw\ndata file: missing.raw\n"
    with pytest.raises(fio.VolumeError, match="not in the archive"):
        fio.read_volume(_zip(tmp_path / "b.zip", [("v.nhdr", hdr)]))
    hdr = b"NRRD0004\ndimension: 3\nsizes: 4 4 2\ntype: uchar\nencoding: raw\ndata file: d.%d 1 2 1\n"
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(_zip(tmp_path / "c.zip", [("v.nhdr", hdr), ("d.1", b"\0" * 16), ("d.2", b"\0" * 3)]))
    # a lone .nhdr (not in an archive) says where its data must come from
    (tmp_path / "v.nhdr").write_bytes(hdr + b"\n")
    with pytest.raises(fio.VolumeError, match="archive"):
        fio.read_volume(tmp_path / "v.nhdr")


# ---------------------------------------------------------------------------- bad archives
def _huge_png(w, h) -> bytes:
    """A valid 1x1 PNG whose header claims w x h (its pixels are never decoded)."""
    png = bytearray(_png(np.zeros((1, 1), np.uint8)))
    ihdr = png.index(b"IHDR")
    png[ihdr + 4 : ihdr + 12] = struct.pack(">II", w, h)
    crc = zlib.crc32(bytes(png[ihdr : ihdr + 17]))
    png[ihdr + 17 : ihdr + 21] = struct.pack(">I", crc)
    return bytes(png)


def test_bad_stacks_are_refused_with_the_reason(tmp_path):
    v = _vol(dtype=np.uint8, hi=255)
    pngs = [(f"{k}.png", _png(v[k])) for k in range(len(v))]
    cases = [
        (
            "colour",
            [
                ("0.png", _png(RNG.integers(0, 255, (5, 5, 3)).astype(np.uint8))),
                ("1.png", _png(RNG.integers(0, 255, (5, 5, 3)).astype(np.uint8))),
            ],
            "colour",
        ),
        ("sizes", pngs[:3] + [("9.png", _png(np.zeros((4, 4), np.uint8)))], "the first is"),
        ("dtypes", pngs[:3] + [("9.png", _png(np.zeros(v.shape[1:], np.uint16)))], "uint16"),
        ("mixed", pngs[:3] + [("notes.bin", b"abc")], "mixes image slices"),
        ("one", pngs[:1], "at least 2"),
        ("corrupt", pngs[:3] + [("9.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 40)], "not a readable image"),
        ("empty", [("README.txt", b"nothing here")], "no DICOM image slices"),
        ("two headers", [("a.nhdr", b"NRRD0004\n"), ("b.nhdr", b"NRRD0004\n")], "2 .nhdr"),
    ]
    for what, members, msg in cases:
        with pytest.raises(fio.VolumeError, match=msg):
            fio.read_volume(_zip(tmp_path / f"{what}.zip", members))
    # too many voxels: found from the image header, before anything is decoded
    with pytest.raises(fio.VolumeTooLargeError):
        fio.read_volume(
            _zip(tmp_path / "big.zip", [("0.png", _huge_png(30000, 30000)), ("1.png", _huge_png(30000, 30000))]),
            max_voxels=1 << 20,
        )
    with pytest.raises(fio.VolumeTooLargeError, match="voxels"):
        fio.read_volume(_zip(tmp_path / "big2.zip", pngs), max_voxels=100)
    with pytest.raises(fio.VolumeError, match="no slice files"):
        fio.read_volume(_tar(tmp_path / "e.tar", [("README.txt", b"nothing here")], "w"))
    # not an archive at all, a truncated one, a corrupt gzip
    (tmp_path / "x.tar.gz").write_bytes(b"\x1f\x8b\x08\x00" + bytes(RNG.integers(0, 255, 300, dtype=np.uint8)))
    with pytest.raises(fio.VolumeError, match="tar"):
        fio.read_volume(tmp_path / "x.tar.gz")
    good = _tar(tmp_path / "g.tar.gz", pngs).read_bytes()
    (tmp_path / "t.tar.gz").write_bytes(good[: len(good) // 2])
    with pytest.raises(fio.VolumeError):
        fio.read_volume(tmp_path / "t.tar.gz")
    # a single image is one slice unless a shape says how it is tiled
    (tmp_path / "one.png").write_bytes(pngs[0][1])
    with pytest.raises(fio.VolumeError, match="atlas needs shape"):
        fio.read_volume(tmp_path / "one.png")


def test_archive_bombs_stop_at_the_budget(tmp_path):
    """Members whose declared sizes exceed the budget are refused before they are read: a tar
    of 16 MiB of zeros (a 16 KiB gzip; four members of 4 MiB) against a 1 MiB budget; so is a
    zip."""
    p = tmp_path / "bomb.tar.gz"
    with tarfile.open(p, "w:gz") as tf:
        for k in range(4):
            ti = tarfile.TarInfo(f"s{k}")
            ti.size = 4 << 20
            tf.addfile(ti, io.BytesIO(bytes(4 << 20)))
    assert p.stat().st_size < 1 << 20
    with pytest.raises(fio.VolumeTooLargeError, match="bytes"):
        stacks.read_stack(p, shape="4,1024,2048", dtype="uint16", max_bytes=1 << 20)
    # tarfile reads a pax header whole whatever size it claims: 64 MiB of it from a small gzip
    p = tmp_path / "pax.tar.gz"
    with tarfile.open(p, "w:gz", format=tarfile.PAX_FORMAT) as tf:
        ti = tarfile.TarInfo("s0")
        ti.size = 4
        ti.pax_headers = {"comment": "x" * (64 << 20)}  # beyond the room left for pax records
        tf.addfile(ti, io.BytesIO(b"abcd"))
    assert p.stat().st_size < 1 << 20
    with pytest.raises(fio.VolumeTooLargeError, match="bomb"):
        stacks.read_stack(p, shape="1,1,2", dtype="uint16", max_bytes=1 << 20)
    z = _zip(tmp_path / "bomb.zip", [(f"s{k}", bytes(4 << 20)) for k in range(4)])
    with pytest.raises(fio.VolumeTooLargeError, match="bytes"):
        fio.read_volume(z, shape="4,1024,2048", dtype="uint16", max_bytes=1 << 20)


def test_zip_kinds_are_told_apart(tmp_path):
    """A .zip is an npz (npy members), a slice stack (images, a .nhdr, raw slices) or a DICOM
    series (members with the DICM preamble)."""
    v = _vol(dtype=np.uint8, hi=255)
    assert fio.sniff_format(_zip(tmp_path / "i.zip", [(f"{k}.png", _png(v[k])) for k in range(3)]), "i.zip") == "stack"
    assert fio.sniff_format(_zip(tmp_path / "r.zip", [(f"s{k}", v[k].tobytes()) for k in range(3)]), "r.zip") == "stack"
    dcm = b"\0" * 128 + b"DICM" + b"\0" * 64
    assert fio.sniff_format(_zip(tmp_path / "d.zip", [("IM1", dcm), ("IM2", dcm)]), "d.zip") == "dicom"
    bio = io.BytesIO()
    np.savez(bio, a=v)
    (tmp_path / "n.zip").write_bytes(bio.getvalue())
    assert fio.sniff_format(tmp_path / "n.zip", "n.zip") == "npz"


# ---------------------------------------------------------------------------- the real datasets
def _need(name):
    p = DATA / name
    if not p.exists():
        pytest.skip(f"{name} not in ../shared/data")
    return p


def test_real_stacks_read_as_published():
    """The classic volumes of ../shared/data read straight from their published files equal
    what the data README's own loaders give (CThead: 113 raw big-endian slices; engine: 128
    PNGs; teapot: a 16 x 16 atlas in one RGBA PNG; headsq: a .nhdr over 93 raw files, with its
    spacing)."""
    p = _need("cthead_stanford_256x256x113_uint16be_slices.tar.gz")
    v, meta = fio.read_volume(p, shape="113,256,256", dtype="uint16", byteorder="big")
    with tarfile.open(p) as t:
        ref = np.stack(
            [np.frombuffer(t.extractfile(f"CThead/CThead.{i}").read(), ">u2").reshape(256, 256) for i in range(1, 114)]
        )
    assert np.array_equal(v, ref) and meta["slices"] == 113
    p = _need("engine_256x256x128_uint8_png_slices.tar")
    v, _ = fio.read_volume(p)
    with tarfile.open(p) as t:
        ref = np.stack([np.array(Image.open(t.extractfile(f"Dataset-Engine/engine.{i:03d}.png"))) for i in range(128)])
    assert v.dtype == np.uint8 and np.array_equal(v, ref)
    p = _need("teapot_256x256x178_uint8_atlas.raw.png")
    v, meta = fio.read_volume(p, shape="178,256,256")
    a = np.array(Image.open(p))[..., 3]
    ref = a.reshape(16, 256, 16, 256).transpose(0, 2, 1, 3).reshape(256, 256, 256)[:178]
    assert v.dtype == np.uint8 and meta["tiles"] == [16, 16] and np.array_equal(v, ref)
    p = _need("headsq_quarter_64x64x93_int16le_slices.tar.gz")
    v, meta = fio.read_volume(p)
    demo, dmeta = fio.load_demo()
    assert np.array_equal(v, demo) and meta["spacing"] == dmeta["spacing"] == (1.5, 3.2, 3.2)


def test_dicom_series_with_a_thumbnail_stays_a_series(tmp_path):
    dcm = b"\0" * 128 + b"DICM" + b"\0" * 64
    png = _png(np.zeros((4, 4), np.uint8))
    p = _zip(tmp_path / "s.zip", [("IM1", dcm), ("IM2", dcm), ("preview.png", png), ("a_filler.bin", bytes(1000))])
    assert fio.sniff_format(p, "s.zip") == "dicom"
