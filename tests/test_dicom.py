"""DICOM series uploaded as a .zip of slices: ordering, spacing, Hounsfield units, hostile archives.

The series are made here with pydicom (small: 8 slices of 16 x 20), written as Explicit VR
Little Endian files and zipped in memory.
"""

import io
import zipfile

import numpy as np
import pytest

from fvr_numba import io as fio

pydicom = pytest.importorskip("pydicom")
from fvr_numba.testing.dicom import dicom_slice, series, stored_pixels, zip_series  # noqa: E402


def read(tmp_path, data, name="series.zip", **kw):
    p = tmp_path / "upload.bin"
    p.write_bytes(data)
    return fio.read_volume(p, name=name, **kw)


# ---------------------------------------------------------------------------- good series
def test_sorted_by_position_spacing_and_hu(tmp_path):
    rng = np.random.default_rng(3)
    order = list(rng.permutation(8))  # the archive's order says nothing
    members = [("series/", None), ("series/README.txt", b"not dicom"), ("__MACOSX/series/._IM0001.dcm", b"\0" * 300)]
    members += series(order=order)
    vol, meta = read(tmp_path, zip_series(members))
    assert vol.shape == (8, 16, 20) and vol.dtype == np.int16
    assert meta["format"] == "dicom" and meta["slices"] == 8 and meta["modality"] == "CT"
    assert meta["spacing"] == pytest.approx((1.5, 0.8, 0.6))
    want = np.stack([stored_pixels(k) for k in range(8)]).astype(np.int32) - 1024  # HU = stored * 1 - 1024
    assert np.array_equal(vol, want)


def test_descending_positions_and_an_oblique_orientation(tmp_path):
    # a feet-first series: positions decrease with the instance number; axes rotated 30 degrees
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    iop = (c, s, 0.0, -s, c, 0.0)
    members = series(iop=iop, dz=-2.0)
    vol, meta = read(tmp_path, zip_series(members))
    assert meta["spacing"] == pytest.approx((2.0, 0.8, 0.6))
    # sorted along +normal: the last instance comes first
    assert np.array_equal(vol[0], stored_pixels(7).astype(np.int32) - 1024)
    assert np.array_equal(vol[-1], stored_pixels(0).astype(np.int32) - 1024)


def test_sagittal_and_coronal_series_come_back_in_lps(tmp_path):
    """One chiral object (LPS voxel order) acquired as axial, sagittal and coronal series reads
    back as the same voxels with the same spacing: the readers put every series onto LPS."""
    v = (np.arange(6 * 7 * 8).reshape(6, 7, 8) * 7 % 251).astype(np.int16)  # (z, y, x), LPS
    nz, ny, nx = v.shape
    sx, sy, sz = 0.6, 0.8, 1.5
    # (iop, dz, pixel_spacing (rows, cols), slice k's pixels[j, i]); positions step along r x c
    setups = {
        "axial": ((1, 0, 0, 0, 1, 0), sz, (sy, sx), lambda k: v[k]),  # rows -> +y, cols -> +x, normal +z
        # rows along +y (posterior), columns along -z: normal (0,1,0) x (0,0,-1) = -x
        "sagittal": ((0, 1, 0, 0, 0, -1), sx, (sz, sy), lambda k: v[::-1, :, nx - 1 - k]),
        # rows along +x, columns along -z: normal (1,0,0) x (0,0,-1) = +y
        "coronal": ((1, 0, 0, 0, 0, -1), sy, (sz, sx), lambda k: v[::-1, k, :]),
    }
    counts = {"axial": nz, "sagittal": nx, "coronal": ny}
    for name, (iop, dz, ps, pixels) in setups.items():
        members = [
            (
                f"s/{k}.dcm",
                dicom_slice(
                    k, shape=pixels(k).shape, iop=iop, dz=dz, pixel_spacing=ps, pixels=pixels(k), intercept=0.0
                ),
            )
            for k in range(counts[name])
        ]
        vol, meta = read(tmp_path, zip_series(members))
        assert np.array_equal(vol, v), name
        assert meta["spacing"] == pytest.approx((sz, sy, sx)), name
        assert (meta["reoriented"] == "") == (name == "axial"), (name, meta["reoriented"])


def test_fractional_rescale_gives_float32(tmp_path):
    vol, meta = read(tmp_path, zip_series(series(slope=0.5, intercept=-10.25, unsigned=True)))
    assert vol.dtype == np.float32 and meta["dtype"] == "float32"
    assert np.allclose(vol[2], stored_pixels(2) * 0.5 - 10.25)


def _want(slope, intercept):
    return np.stack([stored_pixels(k) for k in range(8)]).astype(np.float64) * slope + intercept


@pytest.mark.parametrize(
    "slope, intercept, dtype, exact",
    [
        (1.0, -1024.0, np.int16, True),  # CT in HU
        (1e5, 0.0, np.int32, True),  # integers beyond int16, within int32
        (1e7, 0.0, np.float32, False),  # 0 .. 7.64e9: beyond int32; float32 holds it to 2^-24
        (1e-3, 1e6, np.float64, True),  # a step of 1e-3 on 1e6: float32 would lose it
        (0.25, 3.5, np.float32, True),
    ],
)
def test_rescale_is_stored_in_a_type_that_holds_it(tmp_path, slope, intercept, dtype, exact):
    """Rescaled values are computed in float64 and stored in a type that holds them: never
    wrapped through int32 (a slope of 1e7 once served 0..7.6e9 as -2.1e9..2.1e9)."""
    vol, meta = read(tmp_path, zip_series(series(slope=slope, intercept=intercept, unsigned=True)))
    want = _want(slope, intercept)
    assert vol.dtype == dtype and meta["dtype"] == np.dtype(dtype).name
    err = np.abs(vol.astype(np.float64) - want).max()
    assert err == 0 if exact else err <= np.abs(want).max() * 2.0**-24
    assert err < slope / 16  # within a sixteenth of a stored step in any case
    assert vol.min() >= want.min() - slope and vol.max() <= want.max() + slope


def test_rescale_beyond_float32_is_refused(tmp_path):
    with pytest.raises(fio.VolumeError, match=r"RescaleSlope 1e\+38 .* beyond what float32") as info:
        read(tmp_path, zip_series(series(slope=1e38, intercept=0.0, unsigned=True)))
    assert not isinstance(info.value, OverflowError)


def test_spacing_override_and_magic_detection(tmp_path):
    data = zip_series(series())
    vol, meta = read(tmp_path, data, name="noext", spacing="3,2,1")
    assert meta["format"] == "dicom" and meta["spacing"] == (3.0, 2.0, 1.0)
    assert fio.detect_format("scan.ZIP") == "dicom"
    with pytest.raises(fio.UnsupportedFormatError, match="as a .zip"):
        fio.detect_format("IM0001.dcm")


def test_render_with_dicom_spacing(tmp_path):
    """The series renders with its physical spacing: an axis view is the sum times dz."""
    import fvr_numba as fvr

    vol, meta = read(tmp_path, zip_series(series(pixels=None)))
    spec = fvr.prepare(vol.astype(np.float32), quality="high", spacing=meta["spacing"])
    img = fvr.render(spec, fvr.View(0, 0, 0), size=(16, 20), pixel_size=0.8, center=(0, 0))
    assert img.shape == (16, 20)
    # rows are 0.8 mm apart in the image and the volume; columns 0.8 vs 0.6: compare the row sums
    want = vol.astype(np.float64).sum(axis=0) * 1.5
    got = img.sum(axis=1) * 0.8
    assert np.allclose(got, want.sum(axis=1) * 0.6, rtol=2e-2)


# ---------------------------------------------------------------------------- refused
@pytest.mark.parametrize(
    "members, match",
    [
        (lambda: series()[:1], "at least 2 slices"),
        (lambda: [("a.txt", b"hello"), ("b/", None)], "no DICOM image slices"),
        (lambda: [("d/", None)], "holds no files"),
        (lambda: series(pixel_spacing=(0.0, 0.6)), "PixelSpacing .* must be positive"),
        (lambda: series(pixel_spacing=(-0.8, 0.6)), "must be positive"),
        (lambda: series(pixel_spacing=False), "lacks PixelSpacing"),
        (lambda: series(ipp=False), "lacks ImagePositionPatient"),
        (
            lambda: (
                series()[:4]
                + [(f"x{k}.dcm", dicom_slice(k, shape=(16, 18), pixels=stored_pixels(k, (16, 18)))) for k in (4, 5)]
            ),
            "different sizes",
        ),
        (lambda: [m for i, m in enumerate(series()) if i != 5], "non-uniform slice spacing"),
        (lambda: series() + [("dup.dcm", dicom_slice(3))], "same position"),
        (lambda: [(f"s{k}.dcm", dicom_slice(k, ipp=[0.0, 0.3 * k, 1.5 * k])) for k in range(8)], "gantry tilt"),
        (lambda: series(extra={"GantryDetectorTilt": "12"}), "gantry tilt of 12"),
        (lambda: series(iop=(1, 0, 0, 0.2, 0.98, 0)), "not perpendicular"),
        (
            lambda: series()[:4] + [(f"o{k}.dcm", dicom_slice(k, iop=(0, 1, 0, 0, 0, -1))) for k in (4, 5)],
            "different ImageOrientationPatient",
        ),
        (lambda: series()[:4] + [(f"s{k}.dcm", dicom_slice(k, series="9.9")) for k in (4, 5)], "2 series"),
        (lambda: series()[:3] + [("short.dcm", dicom_slice(3, pixels=np.zeros((16, 10))))], "cannot decode the pixels"),
        (lambda: series(extra={"RescaleSlope": "0"}), "RescaleSlope is 0"),
    ],
)
def test_bad_series(tmp_path, members, match):
    with pytest.raises(ValueError, match=match) as info:
        read(tmp_path, zip_series(members()))
    assert isinstance(info.value, fio.VolumeError)


BOMB = b"\0" * 128 + b"DICM"  # looks like DICOM, so it would be inflated and kept


def test_zip_bomb_is_refused_before_inflating(tmp_path):
    # 8 real slices plus a DICOM-looking member that inflates to 48 MiB of zeros (~50 KiB compressed)
    data = zip_series(series() + [("IM9999.dcm", BOMB + bytes(48 << 20))])
    assert len(data) < 1 << 20
    with pytest.raises(fio.VolumeTooLargeError, match="inflate"):
        read(tmp_path, data, max_voxels=100_000)  # 4 bytes a voxel + 32 MiB of headers
    with pytest.raises(fio.VolumeTooLargeError, match="inflate"):
        read(tmp_path, zip_series(series() + [("IM9999.dcm", BOMB + bytes(1 << 20))]), max_bytes=1 << 20)
    # a large member that is not DICOM is skipped after its first bytes, never inflated whole
    vol, meta = read(tmp_path, zip_series(series() + [("filler.bin", bytes(64 << 20))]), max_voxels=100_000)
    assert vol.shape == (8, 16, 20) and meta["skipped"] == 1


def test_too_many_voxels_and_entries(tmp_path):
    with pytest.raises(fio.VolumeTooLargeError):
        read(tmp_path, zip_series(series()), max_voxels=8 * 16 * 20 - 1, max_bytes=1 << 24)
    members = [(f"e{k}", b"") for k in range(fio.MAX_ZIP_ENTRIES + 1)]
    bio = io.BytesIO()
    with zipfile.ZipFile(bio, "w", zipfile.ZIP_STORED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    with pytest.raises(fio.VolumeError, match="entries"):
        read(tmp_path, bio.getvalue())


def test_corrupt_archives(tmp_path):
    good = zip_series(series())
    with pytest.raises(fio.VolumeError, match="zip"):
        read(tmp_path, good[: len(good) // 2])
    with pytest.raises(fio.VolumeError):
        read(tmp_path, b"PK\x03\x04" + b"\0" * 100)


def test_member_names_are_never_paths(tmp_path):
    members = [(f"../../../../tmp/evil{k}.dcm", d) for k, (_, d) in enumerate(series())]
    vol, _ = read(tmp_path, zip_series(members))
    assert vol.shape == (8, 16, 20)
    assert not any(p.name.startswith("evil") for p in tmp_path.parent.parent.glob("**/evil*"))


# ---------------------------------------------------------------------------- the command line
def test_cli_reads_a_series_and_takes_geometry_options(tmp_path, forked):
    import json

    import fvr_numba as fvr

    z = tmp_path / "series.zip"
    z.write_bytes(zip_series(series()))

    def cli(*args):  # python -m fvr_numba.cli ..., in a process of its own (forked)
        return forked.run(["-m", "fvr_numba.cli", *map(str, args)], timeout=240)

    r = cli("info", z, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["format"] == "dicom" and info["shape_zyx"] == [8, 16, 20]
    assert info["spacing_zyx"] == pytest.approx([1.5, 0.8, 0.6])
    out = tmp_path / "v.npy"
    r = cli(
        "render",
        z,
        "-o",
        out,
        "--spacing",
        "2,1,1",
        "--elevation",
        "90",
        "--size",
        "24",
        "--pixel-size",
        "0.5",
        "--center=3,-2",
        "--quality",
        "high",
    )
    assert r.returncode == 0, r.stderr
    assert "0.5 mm/pixel" in r.stderr
    vol, _ = read(tmp_path, z.read_bytes())
    want = fvr.render(
        fvr.prepare(vol, quality="high", spacing=(2, 1, 1)),
        fvr.View(0, 90, 0),
        (24, 24),
        pixel_size=0.5,
        center=(3, -2),
    )
    assert np.allclose(np.load(out), want, rtol=1e-4, atol=1e-3 * np.abs(want).max())
    for bad, match in (
        (("--spacing", "0,1,1"), "spacing"),
        (("--pixel-size", "-1"), "pixel-size"),
        (("--center", "a,b"), "center"),
    ):
        r = cli("render", z, "-o", out, *bad)
        assert r.returncode == 2 and match in r.stderr, r.stderr
