"""Volume readers: every format round-trips, and hostile files fail cleanly before allocating."""

import gzip
import io as _io
import struct
import zipfile

import numpy as np
import pytest

from fvr_numba import io as fio
from fvr_numba.io import npy as npy_mod


def _vol(dtype=np.int16, shape=(6, 5, 4)):
    rng = np.random.default_rng(0)
    return (rng.integers(0, 1000, size=shape)).astype(dtype)


def _nrrd(path, vol, encoding="raw", endian="little", spacings="2 3 4", extra=b"", data=None):
    types = {
        np.dtype("int16"): "short",
        np.dtype("uint8"): "uchar",
        np.dtype("float32"): "float",
        np.dtype("uint16"): "ushort",
    }
    nz, ny, nx = vol.shape
    hdr = (
        (
            f"NRRD0004\n# test\ntype: {types[vol.dtype]}\ndimension: 3\nsizes: {nx} {ny} {nz}\n"
            f"endian: {endian}\nencoding: {encoding}\nspacings: {spacings}\n"
        ).encode()
        + extra
        + b"\n"
    )
    raw = vol.astype(vol.dtype.newbyteorder("<" if endian == "little" else ">")).tobytes()
    if data is None:
        data = gzip.compress(raw) if encoding == "gzip" else raw
    path.write_bytes(hdr + data)
    return path


# ---------------------------------------------------------------------------- formats
def test_npy_roundtrip(tmp_path):
    v = _vol()
    np.save(tmp_path / "a.npy", v)
    out, meta = fio.read_volume(tmp_path / "a.npy")
    assert out.dtype == v.dtype and np.array_equal(out, v)
    assert meta["format"] == "npy" and meta["spacing"] == (1.0, 1.0, 1.0)


def test_npy_fortran_and_big_endian(tmp_path):
    v = np.asfortranarray(_vol(np.float32)).astype(">f4")
    np.save(tmp_path / "f.npy", v)
    out, _ = fio.read_volume(tmp_path / "f.npy")
    assert out.dtype == np.float32 and out.dtype.isnative
    assert np.array_equal(out, v.astype(np.float32))


def test_npz_first_and_named(tmp_path):
    a, b = _vol(), _vol(np.uint8, (3, 4, 5))
    np.savez_compressed(tmp_path / "z.npz", first=a, second=b)
    out, meta = fio.read_volume(tmp_path / "z.npz")
    assert np.array_equal(out, a) and meta["array"] == "first"
    out, meta = fio.read_volume(tmp_path / "z.npz", array="second")
    assert np.array_equal(out, b)
    with pytest.raises(fio.VolumeError, match="no array named"):
        fio.read_volume(tmp_path / "z.npz", array="third")


@pytest.mark.parametrize("encoding", ["raw", "gzip"])
@pytest.mark.parametrize("endian", ["little", "big"])
def test_nrrd(tmp_path, encoding, endian):
    v = _vol()
    _nrrd(tmp_path / "a.nrrd", v, encoding, endian)
    out, meta = fio.read_volume(tmp_path / "a.nrrd")
    assert np.array_equal(out, v)
    assert meta["spacing"] == (4.0, 3.0, 2.0)  # (z, y, x) from "spacings: x y z"


def test_nrrd_space_directions(tmp_path):
    v = _vol(np.uint8)
    p = tmp_path / "d.nrrd"
    hdr = (
        b"NRRD0005\ntype: uint8\ndimension: 3\nsizes: 4 5 6\nencoding: raw\n"
        b"space: left-posterior-superior\nspace directions: (0.5,0,0) (0,0.5,0) (0,0,2)\n\n"
    )
    p.write_bytes(hdr + v.tobytes())
    out, meta = fio.read_volume(p)
    assert np.array_equal(out, v) and meta["spacing"] == (2.0, 0.5, 0.5)


def _chiral(shape=(7, 6, 5)):
    """A volume with no symmetry at all (any flip or axis swap changes it)."""
    return np.arange(np.prod(shape), dtype=np.int16).reshape(shape) ** 2 % 251


@pytest.mark.parametrize("storage", ["lps", "ras", "flip_z", "sagittal"])
def test_nifti_orientation_never_mirrors(tmp_path, storage):
    """The same physical object stored in LPS, RAS, flipped or with another axis order (and an
    affine, in NIfTI's RAS world, that says so) reads back as the same voxels in LPS order
    with the same spacing, so it is never rendered as its mirror image; sform or qform alone
    both count."""
    nib = pytest.importorskip("nibabel")
    v = _chiral()  # (z, y, x) in LPS: x to the patient's left, y posterior, z superior
    sp = np.array([0.5, 0.75, 2.0])  # x, y, z
    xyz = v.transpose(2, 1, 0)
    A = np.diag([-sp[0], -sp[1], sp[2], 1.0])  # LPS voxels in the RAS world
    if storage == "ras":  # the usual NIfTI storage: i runs right, j anterior
        xyz, A[0, 0], A[1, 1] = xyz[::-1, ::-1], sp[0], sp[1]
    elif storage == "flip_z":
        xyz, A[2, 2] = xyz[:, :, ::-1], -sp[2]
    elif storage == "sagittal":  # stored as (y, z, x): index i = posterior, j = superior, k = left
        xyz = xyz.transpose(1, 2, 0)
        A[:3, :3] = 0
        A[1, 0], A[2, 1], A[0, 2] = -sp[1], sp[2], -sp[0]
    for code in ("sform", "qform"):
        img = nib.Nifti1Image(np.ascontiguousarray(xyz), None)
        getattr(img, f"set_{code}")(A, code=1)
        nib.save(img, tmp_path / f"{code}.nii")
        out, meta = fio.read_volume(tmp_path / f"{code}.nii")
        assert np.array_equal(out, v), (storage, code)
        assert np.allclose(meta["spacing"], sp[::-1]), (storage, code, meta["spacing"])
        assert (meta["reoriented"] == "") == (storage == "lps")
    # without sform/qform codes the stored frame is taken as is (the NIfTI standard's method 1)
    img = nib.Nifti1Image(np.ascontiguousarray(xyz), None)
    img.set_sform(A, code=0)
    img.set_qform(A, code=0)
    nib.save(img, tmp_path / "none.nii")
    out, meta = fio.read_volume(tmp_path / "none.nii")
    assert np.array_equal(out, np.ascontiguousarray(xyz.transpose(2, 1, 0))) and meta["reoriented"] == ""


def test_nifti_oblique_and_sheared(tmp_path):
    nib = pytest.importorskip("nibabel")
    v = _chiral()
    t = np.radians(10)
    rot = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    A = np.eye(4)
    A[:3, :3] = np.diag([-1.0, -1.0, 1.0]) @ rot * 2.0  # LPS voxels turned 10 degrees: kept as is
    nib.save(nib.Nifti1Image(v.transpose(2, 1, 0).copy(), A), tmp_path / "o.nii")
    out, meta = fio.read_volume(tmp_path / "o.nii")
    assert np.array_equal(out, v) and np.allclose(meta["spacing"], (2.0, 2.0, 2.0)) and meta["reoriented"] == ""
    A[:3, :3] = np.array([[1, 0.2, 0], [0, 1, 0], [0, 0, 1]])  # sheared
    nib.save(nib.Nifti1Image(v.transpose(2, 1, 0).copy(), A), tmp_path / "s.nii")
    with pytest.raises(fio.VolumeError, match="not perpendicular"):
        fio.read_volume(tmp_path / "s.nii")


def test_one_scan_one_frame_across_containers(tmp_path):
    """The same LPS-ordered voxels written as NIfTI (RAS world) and as NRRD in RAS and LPS
    spaces read back identically."""
    nib = pytest.importorskip("nibabel")
    v = _chiral().astype(np.int16)
    xyz = v.transpose(2, 1, 0)
    img = nib.Nifti1Image(np.ascontiguousarray(xyz[::-1, ::-1]), np.diag([1.0, 1.0, 1.0, 1.0]))  # RAS-stored
    nib.save(img, tmp_path / "a.nii")
    outs = [fio.read_volume(tmp_path / "a.nii")[0]]
    nz, ny, nx = v.shape
    for space, data, dirs in (
        ("left-posterior-superior", v, "(1,0,0) (0,1,0) (0,0,1)"),
        ("right-anterior-superior", v[:, ::-1, ::-1], "(1,0,0) (0,1,0) (0,0,1)"),
        ("right-anterior-superior", v, "(-1,0,0) (0,-1,0) (0,0,1)"),
    ):
        p = tmp_path / "b.nrrd"
        hdr = (
            f"NRRD0005\ntype: short\ndimension: 3\nsizes: {nx} {ny} {nz}\nendian: little\nencoding: raw\n"
            f"space: {space}\nspace directions: {dirs}\n\n"
        ).encode()
        p.write_bytes(hdr + np.ascontiguousarray(data).astype("<i2").tobytes())
        outs.append(fio.read_volume(p)[0])
    for out in outs:
        assert np.array_equal(out, v)


def test_nrrd_space_directions_flips_and_permutations(tmp_path):
    """Space directions that flip or swap axes: the voxels come back along +x, +y, +z of the
    space (never mirrored), with the spacing of the axes they land on."""
    v = _chiral().astype(np.uint8)  # (z, y, x)
    stored = np.ascontiguousarray(v[::-1, :, ::-1].transpose(1, 0, 2))  # axes (y, z, x), x and z reversed
    p = tmp_path / "f.nrrd"
    ny, nz, nx = stored.shape
    hdr = (
        f"NRRD0005\ntype: uint8\ndimension: 3\nsizes: {nx} {nz} {ny}\nencoding: raw\n"
        "space: left-posterior-superior\nspace directions: (-0.5,0,0) (0,0,-2) (0,0.75,0)\n\n"
    ).encode()
    p.write_bytes(hdr + stored.tobytes())
    out, meta = fio.read_volume(p)
    assert np.array_equal(out, v) and meta["spacing"] == (2.0, 0.75, 0.5)
    assert "flipped" in meta["reoriented"] and "->" in meta["reoriented"]


def test_mrc_axis_order(tmp_path):
    """MAPC/MAPR/MAPS other than 1, 2, 3: columns, rows and sections are put on x, y, z."""
    mrcfile = pytest.importorskip("mrcfile")
    v = _chiral().astype(np.float32)  # (z, y, x)
    with mrcfile.new(tmp_path / "a.mrc") as m:
        m.set_data(np.ascontiguousarray(v.transpose(2, 1, 0)))  # sections = x, rows = y, columns = z
        m.header.mapc, m.header.mapr, m.header.maps = 3, 2, 1
    out, meta = fio.read_volume(tmp_path / "a.mrc")
    assert np.array_equal(out, v) and meta["reoriented"]
    with mrcfile.new(tmp_path / "b.mrc") as m:
        m.set_data(v)
        m.header.mapc, m.header.mapr, m.header.maps = 1, 1, 3
    with pytest.raises(fio.VolumeError, match="MAPC"):
        fio.read_volume(tmp_path / "b.mrc")


def test_demo_archive_header_matches_nrrd_reader(tmp_path):
    """The real VTK headsq header (detached data) is refused with a clear message."""
    p = tmp_path / "quarter.nhdr"
    p.write_bytes(
        b"NRRD0004\ndimension: 3\nsizes: 64 64 93\nspacings: 3.2 3.2 1.5\nendian: little\n"
        b"type: short\nencoding: raw\ndata file: quarter.%d 1 93 1\n\n"
    )
    with pytest.raises(fio.VolumeError, match="detached"):
        fio.read_volume(p)


@pytest.mark.parametrize("order", ["little", "big"])
def test_raw(tmp_path, order):
    v = _vol(np.uint16)
    p = tmp_path / "v.raw"
    p.write_bytes(v.astype("<u2" if order == "little" else ">u2").tobytes())
    out, meta = fio.read_volume(p, shape="6,5,4", dtype="uint16", byteorder=order)
    assert np.array_equal(out, v) and meta["format"] == "raw"


def test_nifti(tmp_path):
    nib = pytest.importorskip("nibabel")
    v = _vol(np.int16)
    img = nib.Nifti1Image(v.transpose(2, 1, 0).copy(), np.diag([0.5, 0.75, 2.0, 1.0]))
    for name in ("a.nii", "a.nii.gz"):
        nib.save(img, tmp_path / name)
        out, meta = fio.read_volume(tmp_path / name)
        assert np.array_equal(out, v[:, ::-1, ::-1]), name  # RAS-stored -> the readers' LPS
        assert meta["spacing"] == (2.0, 0.75, 0.5) and meta["reoriented"] == "flipped x, y"
    # a 4D image with one time point is a 3D volume
    nib.save(nib.Nifti1Image(v.transpose(2, 1, 0)[..., None].copy(), np.eye(4)), tmp_path / "t.nii.gz")
    out, _ = fio.read_volume(tmp_path / "t.nii.gz")
    assert out.shape == v.shape


def test_mrc(tmp_path):
    mrcfile = pytest.importorskip("mrcfile")
    v = _vol(np.float32)
    with mrcfile.new(tmp_path / "a.mrc") as m:
        m.set_data(v)
        m.voxel_size = (1.5, 2.0, 2.5)  # x, y, z
    out, meta = fio.read_volume(tmp_path / "a.mrc")
    assert np.array_equal(out, v)
    assert meta["spacing"] == (2.5, 2.0, 1.5)


def test_detect_format_by_name_then_magic(tmp_path):
    v = _vol()
    np.save(tmp_path / "a.npy", v)
    (tmp_path / "noext").write_bytes((tmp_path / "a.npy").read_bytes())
    out, meta = fio.read_volume(tmp_path / "noext")
    assert meta["format"] == "npy"
    (tmp_path / "x.txt").write_bytes(b"hello world" * 10)
    with pytest.raises(fio.UnsupportedFormatError):
        fio.read_volume(tmp_path / "x.txt")
    assert fio.detect_format("../../etc/passwd.nii.gz") == "nii.gz"


# ---------------------------------------------------------------------------- hostile input
def _npy_header(shape, descr="<i2"):
    bio = _io.BytesIO()
    np.lib.format.write_array_header_1_0(bio, {"descr": descr, "fortran_order": False, "shape": shape})
    assert bio.getvalue().startswith(b"\x93NUMPY")
    return bio.getvalue()


def test_npy_truncated_and_huge_header_fail_before_allocating(tmp_path, monkeypatch):
    v = _vol()
    np.save(tmp_path / "a.npy", v)
    (tmp_path / "t.npy").write_bytes((tmp_path / "a.npy").read_bytes()[:150])
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "t.npy")
    # header claims 1000^3 int16 (2 GB) over a 10-byte body: refused before a byte of data is read
    (tmp_path / "h.npy").write_bytes(_npy_header((1000, 1000, 1000)) + b"0123456789")
    reads = []
    monkeypatch.setattr(npy_mod, "_read_into", lambda fh, n, what: reads.append(n))
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "h.npy", max_voxels=10**10)
    with pytest.raises(fio.VolumeTooLargeError):
        fio.read_volume(tmp_path / "h.npy", max_voxels=10**6)
    assert reads == []
    (tmp_path / "g.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    with pytest.raises(fio.VolumeError, match="npy"):
        fio.read_volume(tmp_path / "g.npy")


def test_npy_header_errors_show_no_memory_address(tmp_path):
    """numpy's header parser reports the node it refused as ``<ast.Call object at 0x7f...>``."""
    h = b"{'descr': __import__('os'), 'fortran_order': False, 'shape': (2, 2, 2), }"
    h = h + b" " * (127 - 10 - len(h)) + b"\n"
    (tmp_path / "e.npy").write_bytes(b"\x93NUMPY\x01\x00" + len(h).to_bytes(2, "little") + h + bytes(8))
    with pytest.raises(fio.VolumeError, match="not a valid .npy header") as info:
        fio.read_volume(tmp_path / "e.npy")
    assert " at 0x" not in str(info.value) and "object at" not in str(info.value)
    assert "a Python expression (Call), not a literal" in str(info.value)


def test_pickles_are_never_loaded(tmp_path):
    arr = np.empty((2, 2, 2), dtype=object)
    np.save(tmp_path / "o.npy", arr, allow_pickle=True)
    with pytest.raises(fio.VolumeError, match="pickle"):
        fio.read_volume(tmp_path / "o.npy")
    np.savez(tmp_path / "o.npz", a=arr)
    with pytest.raises(fio.VolumeError, match="pickle"):
        fio.read_volume(tmp_path / "o.npz")


@pytest.mark.parametrize(
    "arr, match",
    [
        (np.zeros((4, 4)), "3D"),
        (np.zeros((2, 3, 4, 5)), "3D"),
        (np.zeros((0, 4, 4)), "positive"),
        (np.zeros((1, 4, 4)), "at least 2"),
        (np.zeros((3, 3, 3), np.complex64), "complex"),
        (np.full((3, 3, 3), np.nan), "NaN"),
        (np.full((3, 3, 3), np.inf, np.float32), "Inf"),
        (np.zeros((3, 3, 3), "U2"), "numeric"),
        (np.zeros((3, 3, 3), [("a", "<i2")]), "structured"),
    ],
)
def test_bad_volumes(tmp_path, arr, match):
    np.save(tmp_path / "b.npy", arr)
    with pytest.raises(fio.VolumeError, match=match):
        fio.read_volume(tmp_path / "b.npy")


def test_npz_corrupt_and_truncated(tmp_path):
    np.savez_compressed(tmp_path / "z.npz", a=_vol(shape=(20, 20, 20)))
    data = (tmp_path / "z.npz").read_bytes()
    (tmp_path / "t.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(fio.VolumeError):
        fio.read_volume(tmp_path / "t.npz")
    bad = bytearray(data)
    bad[200:260] = b"\xff" * 60
    (tmp_path / "c.npz").write_bytes(bytes(bad))
    with pytest.raises(fio.VolumeError):
        fio.read_volume(tmp_path / "c.npz")
    with zipfile.ZipFile(tmp_path / "e.npz", "w") as zf:
        zf.writestr("readme.txt", "no arrays")
    with pytest.raises(fio.VolumeError, match=r"no \.npy array \(it holds 'readme.txt'\)"):
        fio.read_volume(tmp_path / "e.npz")


def test_a_corrupt_zip_is_reported_as_one(tmp_path):
    """Whatever its name, a zip whose directory is fine but a member is damaged is a corrupt zip,
    not ".npz: the archive holds no .npy array" (what sniffing fell back to)."""
    bio = _io.BytesIO()
    with zipfile.ZipFile(bio, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("slice1.bin", bytes(range(256)) * 64)
    data = bytearray(bio.getvalue())
    data[40:60] = b"\xff" * 20  # inside the member's deflate stream
    for name in ("upload.zip", "upload"):
        (tmp_path / name).write_bytes(bytes(data))
        with pytest.raises(fio.VolumeError) as info:
            fio.read_volume(tmp_path / name, name=name)
        assert "slice1.bin" in str(info.value) and "corrupt" in str(info.value), str(info.value)
        assert "no .npy" not in str(info.value)
    (tmp_path / "cut.zip").write_bytes(bytes(data[:30]))
    with pytest.raises(fio.VolumeError, match="not a valid zip archive"):
        fio.read_volume(tmp_path / "cut.zip")


def test_npz_member_header_larger_than_member(tmp_path):
    with zipfile.ZipFile(tmp_path / "h.npz", "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("a.npy", _npy_header((500, 500, 500)) + b"\0" * 100)
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "h.npz", max_voxels=10**9)


def test_nrrd_hostile(tmp_path):
    v = _vol()
    p = _nrrd(tmp_path / "a.nrrd", v, "raw")
    (tmp_path / "t.nrrd").write_bytes(p.read_bytes()[:-10])
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "t.nrrd")
    p = _nrrd(tmp_path / "g.nrrd", v, "gzip")
    (tmp_path / "tg.nrrd").write_bytes(p.read_bytes()[:-30])
    with pytest.raises(fio.VolumeError):
        fio.read_volume(tmp_path / "tg.nrrd")
    _nrrd(tmp_path / "c.nrrd", v, "gzip", data=b"\x1f\x8b\x08\x00" + b"\xff" * 100)
    with pytest.raises(fio.VolumeError, match="corrupt"):
        fio.read_volume(tmp_path / "c.nrrd")
    (tmp_path / "m.nrrd").write_bytes(b"NOTNRRD\n\n")
    with pytest.raises(fio.VolumeError):
        fio.read_volume(tmp_path / "m.nrrd")
    (tmp_path / "s.nrrd").write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: -4 5 6\nencoding: raw\n\n")
    with pytest.raises(fio.VolumeError, match="positive"):
        fio.read_volume(tmp_path / "s.nrrd")
    (tmp_path / "d.nrrd").write_bytes(
        b"NRRD0004\ntype: short\ndimension: 2\nsizes: 4 5\nencoding: raw\n\n" + b"\0" * 40
    )
    with pytest.raises(fio.VolumeError, match="3D"):
        fio.read_volume(tmp_path / "d.nrrd")


def _count_inflated(monkeypatch):
    """A list that receives the size of every piece the bounded decompressor gives."""
    from fvr_numba.io import _common

    pieces, real = [], _common._Bounded._piece

    def piece(self, want):
        out = real(self, want)
        pieces.append(len(out))
        return out

    monkeypatch.setattr(_common._Bounded, "_piece", piece)
    return pieces


def test_nrrd_gzip_bomb_is_bounded(tmp_path, monkeypatch):
    """64 MiB of zeros behind a header that allows 32^3 bytes: stopped after 32 KiB (and a byte)."""
    bomb = gzip.compress(b"\0" * (64 << 20), compresslevel=1)
    v = np.zeros((32, 32, 32), np.uint8)
    _nrrd(tmp_path / "b.nrrd", v, "gzip", data=bomb)
    inflated = _count_inflated(monkeypatch)
    with pytest.raises(fio.VolumeError, match="bomb"):
        fio.read_volume(tmp_path / "b.nrrd")
    assert sum(inflated) == 32**3 + 1


def test_nifti_hostile(tmp_path, monkeypatch):
    nib = pytest.importorskip("nibabel")
    v = _vol(np.float32, (10, 10, 10))
    nib.save(nib.Nifti1Image(v, np.eye(4)), tmp_path / "a.nii")
    data = (tmp_path / "a.nii").read_bytes()
    (tmp_path / "t.nii").write_bytes(data[:1000])
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "t.nii")
    (tmp_path / "t.nii.gz").write_bytes(gzip.compress(data[:1000]))
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "t.nii.gz")
    (tmp_path / "h.nii").write_bytes(b"\0" * 100)
    with pytest.raises(fio.VolumeError):
        fio.read_volume(tmp_path / "h.nii")
    # a bomb: a valid header for 10^3 floats followed by 64 MiB of zeros: inflated to what the
    # header allows (and one byte more, which says it is a bomb)
    (tmp_path / "b.nii.gz").write_bytes(gzip.compress(data + b"\0" * (64 << 20), compresslevel=1))
    inflated = _count_inflated(monkeypatch)
    with pytest.raises(fio.VolumeError, match="bomb"):
        fio.read_volume(tmp_path / "b.nii.gz")
    assert sum(inflated) == len(data) + 1
    # a header claiming a huge shape
    hdr = nib.Nifti1Header()
    hdr.set_data_shape((2000, 2000, 2000))
    hdr.set_data_dtype(np.float32)
    bio = _io.BytesIO()
    hdr.write_to(bio)
    (tmp_path / "big.nii").write_bytes(bio.getvalue() + b"\0" * 64)
    with pytest.raises(fio.VolumeTooLargeError):
        fio.read_volume(tmp_path / "big.nii", max_voxels=10**6)
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "big.nii", max_voxels=10**10)


def test_mrc_hostile(tmp_path):
    pytest.importorskip("mrcfile")
    head = bytearray(1024)
    head[0:16] = struct.pack("<4i", 1000, 1000, 1000, 2)
    head[208:212] = b"MAP "
    head[212:214] = b"\x44\x41"
    (tmp_path / "h.mrc").write_bytes(bytes(head) + b"\0" * 100)
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "h.mrc", max_voxels=10**10)
    head[12:16] = struct.pack("<i", 4)  # complex
    (tmp_path / "c.mrc").write_bytes(bytes(head))
    with pytest.raises(fio.VolumeError, match="mode"):
        fio.read_volume(tmp_path / "c.mrc")
    (tmp_path / "s.mrc").write_bytes(b"\0" * 100)
    with pytest.raises(fio.VolumeError, match="truncated"):
        fio.read_volume(tmp_path / "s.mrc")


def test_raw_hostile(tmp_path):
    p = tmp_path / "v.raw"
    p.write_bytes(b"\0" * 100)
    with pytest.raises(fio.VolumeError, match="needs exactly"):
        fio.read_volume(p, shape="4,4,4", dtype="uint16")
    for bad in ("0,4,4", "-1,4,4", "4,4", "a,b,c", "4,4,4,4"):
        with pytest.raises(fio.VolumeError):
            fio.read_volume(p, shape=bad)
    with pytest.raises(fio.VolumeTooLargeError):
        fio.read_volume(p, shape="100000,100000,100000")
    with pytest.raises(fio.VolumeError, match="dtype"):
        fio.read_volume(p, shape="5,5,2", dtype="complex64")
    with pytest.raises(fio.VolumeError, match="shape"):
        fio.read_volume(p)


# ---------------------------------------------------------------------------- demo
def test_demo_volume():
    v, meta = fio.load_demo()
    assert v.shape == (93, 64, 64) and v.dtype == np.int16
    assert meta["spacing"] == (1.5, 3.2, 3.2)
    assert 0 <= v.min() and v.max() == 3926
