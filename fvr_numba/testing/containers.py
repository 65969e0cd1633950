"""Containers for the reader tests (and ``bench.attack``): one chiral object stored several ways
(the orientation tests: whatever the container, the readers must give the same (z, y, x) volume
in LPS, so the same letters and pictures), and hostile archives crafted by hand -- zip members
that declare less than they hold (bombs with valid CRCs, deflate, bzip2 or lzma), zarr stores
with absurd chunk counts or OME level lists."""

from __future__ import annotations

import functools
import lzma
from pathlib import Path

import numpy as np


def chiral_object():
    """A chiral object in LPS voxel order (z, y, x): a body, a block at the patient's Left
    (high x), a rod towards the Head (high z), a bump at the back (Posterior, high y)."""
    nz, ny, nx = 20, 22, 24
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (nz, ny, nx)], indexing="ij")
    v = ((x / 0.55) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1) * 100.0
    v += ((x > 0.65) & (x < 0.9) & (np.abs(y) < 0.3) & (np.abs(z) < 0.3)) * 400.0  # Left
    v += ((z > 0.6) & (z < 0.95) & (np.abs(x) < 0.15) & (np.abs(y) < 0.15)) * 300.0  # Head
    v += ((y > 0.55) & (y < 0.85) & (np.abs(x) < 0.2) & (np.abs(z + 0.3) < 0.2)) * 200.0  # Posterior
    return v.astype(np.int16)


def three_containers(folder):
    """The object as an axial DICOM series, a sagittal DICOM series and a radiological NIfTI
    (LAS storage, negative determinant), written into ``folder``; needs pydicom and nibabel.

    Returns
    -------
    (volume, spacing (dz, dy, dx), {"axial": path, "sagittal": path, "nifti": path})
    """
    import nibabel as nib

    from .dicom import dicom_slice, zip_series

    tmp_path = Path(folder)
    v = chiral_object()
    nz, ny, nx = v.shape
    sx, sy, sz = 0.9, 1.0, 1.2
    out = {}
    axial = [
        (
            f"a/{k}.dcm",
            dicom_slice(
                k, shape=v[k].shape, iop=(1, 0, 0, 0, 1, 0), dz=sz, pixel_spacing=(sy, sx), pixels=v[k], intercept=0.0
            ),
        )
        for k in range(nz)
    ]
    # rows along +y (posterior), columns along -z (feet): the slice normal is -x
    sagittal = [
        (
            f"s/{k}.dcm",
            dicom_slice(
                k,
                shape=(nz, ny),
                iop=(0, 1, 0, 0, 0, -1),
                dz=sx,
                pixel_spacing=(sz, sy),
                pixels=v[::-1, :, nx - 1 - k],
                intercept=0.0,
            ),
        )
        for k in range(nx)
    ]
    for name, members in (("axial", axial), ("sagittal", sagittal)):
        p = tmp_path / f"{name}.zip"
        p.write_bytes(zip_series(members))
        out[name] = p
    # radiological NIfTI: i runs to the patient's left (-R in NIfTI's RAS world), j anterior, k up
    xyz = v.transpose(2, 1, 0)[:, ::-1, :]
    A = np.diag([-sx, sy, sz, 1.0])
    nib.save(nib.Nifti1Image(np.ascontiguousarray(xyz), A), tmp_path / "radiological.nii")
    assert np.linalg.det(A[:3, :3]) < 0
    out["nifti"] = tmp_path / "radiological.nii"
    return v, (sz, sy, sx), out


# ---------------------------------------------------------------------------- hostile archives
# Crafted by hand (not with zipfile) so a member can declare a size other than what it holds:
# the bombs of the reader tests and of bench.attack.  Payloads are compressed in 1 MiB pieces,
# so a member holding gibibytes of zeros is made without holding them.

#: Zip method numbers: stored, deflate, bzip2, lzma.
STORED, DEFLATE, BZIP2, LZMA = 0, 8, 12, 14
_LZMA_PROPS = {"id": lzma.FILTER_LZMA1, "dict_size": 1 << 20, "lc": 3, "lp": 0, "pb": 2}


def _compress(method: int, prefix: bytes, zeros: int) -> bytes:
    import bz2
    import zlib

    if method == STORED:
        return prefix + bytes(zeros)
    if method == DEFLATE and zeros >= 4 << 20:
        return _deflate_zeros(prefix, zeros)
    if method == DEFLATE:
        c = zlib.compressobj(9, zlib.DEFLATED, -15)
    elif method == BZIP2:
        c = bz2.BZ2Compressor(9)
    elif method == LZMA:
        c = lzma.LZMACompressor(lzma.FORMAT_RAW, filters=[_LZMA_PROPS])
    else:
        raise ValueError(f"unknown method {method}")
    out = [c.compress(prefix)]
    block = bytes(min(zeros, 1 << 20))
    left = zeros
    while left > 0:
        out.append(c.compress(block[: min(left, len(block))]))
        left -= len(block)
    out.append(c.flush())
    data = b"".join(out)
    if method == LZMA:  # zip's lzma header: version 9.4, the 5 properties bytes (lc/lp/pb, dictionary)
        p = _LZMA_PROPS
        props = bytes([(p["pb"] * 5 + p["lp"]) * 9 + p["lc"]]) + p["dict_size"].to_bytes(4, "little")
        data = bytes([9, 4]) + len(props).to_bytes(2, "little") + props + data
    return data


@functools.cache
def _deflate_zero_mib() -> bytes:
    """1 MiB of zeros deflated, ending in a full flush: a piece that starts and ends on a byte
    boundary and refers to nothing before it, so that copies of it follow each other in one
    stream."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    return c.compress(bytes(1 << 20)) + c.flush(zlib.Z_FULL_FLUSH)


def _deflate_zeros(prefix: bytes, zeros: int) -> bytes:
    """A raw deflate stream of ``prefix`` then ``zeros`` zero bytes, its MiBs of zeros copies of
    one compressed piece (:func:`_deflate_zero_mib`: 60 times faster than deflating them)."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(prefix) + c.flush(zlib.Z_FULL_FLUSH)
    n, rest = divmod(zeros, 1 << 20)
    t = zlib.compressobj(9, zlib.DEFLATED, -15)
    return head + _deflate_zero_mib() * n + t.compress(bytes(rest)) + t.flush()


def _crc_of(prefix: bytes, zeros: int, size: int) -> int:
    import zlib

    crc = zlib.crc32(prefix[:size])
    left = max(0, size - len(prefix))
    block = bytes(min(left, 1 << 20))
    while left > 0:
        crc = zlib.crc32(block[: min(left, len(block))], crc)
        left -= len(block)
    return crc


def crafted_zip(members, method: int = DEFLATE) -> bytes:
    """A zip (bytes) whose members may declare other sizes than they hold.

    Parameters
    ----------
    members : iterable of tuples
        ``(name, data)`` for an honest member, or ``(name, prefix, zeros, declared)``: the
        member holds ``prefix`` then ``zeros`` zero bytes but declares ``declared`` bytes (None:
        the truth), with the CRC of its first ``declared`` bytes (what a reader that stops at
        the declared size checks: a bomb with a valid CRC).
    method : int
        :data:`STORED`, :data:`DEFLATE`, :data:`BZIP2` or :data:`LZMA`, for every member.

    Returns
    -------
    bytes
    """
    import struct

    version = {STORED: 20, DEFLATE: 20, BZIP2: 46, LZMA: 63}[method]
    flags = 0x02 if method == LZMA else 0  # lzma: an end-of-stream marker is present
    body, central, count = bytearray(), bytearray(), 0
    for m in members:
        name, prefix, zeros, declared = (m[0], m[1], 0, None) if len(m) == 2 else m
        size = len(prefix) + zeros if declared is None else int(declared)
        crc = _crc_of(prefix, zeros, size)
        comp = _compress(method, prefix, zeros)
        raw = name.encode()
        offset = len(body)
        body += struct.pack(
            "<4s5H3L2H", b"PK\x03\x04", version, flags, method, 0, 0x21, crc, len(comp), size, len(raw), 0
        )
        body += raw + comp
        central += struct.pack(
            "<4s6H3L5H2L",
            b"PK\x01\x02",
            version,
            version,
            flags,
            method,
            0,
            0x21,
            crc,
            len(comp),
            size,
            len(raw),
            0,
            0,
            0,
            0,
            0,
            offset,
        )
        central += raw
        count += 1
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, count, count, len(central), len(body), 0)
    return bytes(body + central + end)


def raw_nrrd(vol, spacings: str) -> bytes:
    """A raw little-endian float32 NRRD of ``vol`` (z, y, x) whose ``spacings`` line is given
    verbatim (absurd values included: the upload checks are what is tested)."""
    z, y, x = vol.shape
    head = (
        f"NRRD0004\ntype: float\ndimension: 3\nsizes: {x} {y} {z}\nspacings: {spacings}\n"
        "encoding: raw\nendian: little\n\n"
    )
    return head.encode() + vol.astype("<f4").tobytes()


def npy_member_header(shape, descr: str = "|u1") -> bytes:
    """The bytes of a ``.npy`` header for ``shape`` (no data)."""
    import io

    bio = io.BytesIO()
    np.lib.format.write_array_header_1_0(bio, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    return bio.getvalue()


def zarr_v2_metadata(
    shape, chunks, dtype: str = "<u2", *, compressor=None, fill_value=0, separator: str = "."
) -> bytes:
    """A zarr v2 ``.zarray`` (bytes) for a store written by hand."""
    import json

    return json.dumps(
        {
            "zarr_format": 2,
            "shape": list(shape),
            "chunks": list(chunks),
            "dtype": dtype,
            "compressor": compressor,
            "fill_value": fill_value,
            "order": "C",
            "filters": None,
            "dimension_separator": separator,
        }
    ).encode()


def absurd_chunk_store(n: int = 200) -> bytes:
    """A zipped zarr store of a few hundred bytes declaring n^3 voxels in 1 x 1 x 1 chunks (and
    holding none of them): read chunk by chunk it would take n^3 look-ups."""
    return crafted_zip([(".zarray", zarr_v2_metadata((n, n, n), (1, 1, 1), "|u1"))])


def ome_store(datasets: int, shape=(4, 4, 4)) -> bytes:
    """A zipped OME-Zarr 0.4 group listing ``datasets`` levels (metadata only: only level "0"
    exists as an array, with no chunks)."""
    import json

    attrs = {
        "multiscales": [
            {
                "version": "0.4",
                "axes": [{"name": a, "type": "space"} for a in "zyx"],
                "datasets": [
                    {"path": str(k), "coordinateTransformations": [{"type": "scale", "scale": [1.0, 1.0, 1.0]}]}
                    for k in range(datasets)
                ],
            }
        ]
    }
    return crafted_zip(
        [
            (".zgroup", json.dumps({"zarr_format": 2}).encode()),
            (".zattrs", json.dumps(attrs).encode()),
            ("0/.zarray", zarr_v2_metadata(shape, shape, "|u1")),
        ]
    )
