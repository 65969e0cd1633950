"""The prepared spectrum: arrays plus the parameters that made them, saved as one file.

File layout (little-endian): the magic ``b"FVRSPEC1"``, a uint64 header length, a UTF-8 JSON
header, zero padding to a 4096-byte boundary, then each array's raw bytes at the offset the
header names (each 4096-aligned, so :meth:`Spectrum.load` can memory-map them).  The header
carries a CRC-32 of every array; ``load(verify=True)`` checks them, so a truncated or corrupt
file is reported, never rendered.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .filters import Filter

MAGIC = b"FVRSPEC1"
_ALIGN = 4096
FORMAT_VERSION = 1


def fsync_dir(path) -> None:
    """Make a rename in the folder ``path`` durable (fsync of the directory; a no-op where the
    system cannot open a directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


class SpectrumFileError(ValueError):
    """A spectrum file is missing, truncated, corrupt or of an unknown version."""


@dataclass
class Spectrum:
    """A volume's prepared frequency-domain representation (see :func:`fvr_numba.prepare`).

    ``data`` is the fftshifted Hartley transform of the premultiplied, zero-padded volume, scaled
    by ``scale`` and stored as float16 (``uint16`` bits) or float32 (``uint32`` bits), flat in
    x-rows with a periodic halo (:mod:`fvr_numba.layout`); the lowest mantissa bit of weak entries is the
    adaptive filter's mark.  ``grad`` is the same for |grad f|
    (``shading=True``) or ``None``.
    """

    shape: tuple  # the volume's (nz, ny, nx)
    padded: tuple  # (Nz, Ny, Nx)
    filter: Filter
    quality: str
    storage: str  # "float16" | "float32"
    data: np.ndarray
    scale: float
    grad: np.ndarray | None = None
    grad_scale: float = 1.0
    background: float = 0.0
    adaptive_db: float | None = None
    spacing: tuple = (1.0, 1.0, 1.0)
    info: dict = field(default_factory=dict)

    @property
    def halo(self) -> int:
        from .layout import halo_for

        return halo_for(self.filter.width)

    @property
    def row_stride(self) -> int:
        return self.padded[2] + self.halo

    def hartley(self, which: str = "data") -> np.ndarray:
        """The stored spectrum as a float32 (Nz, Ny, Nx) fftshifted Hartley array (unscaled)."""
        from .layout import from_rows

        arr = self.data if which == "data" else self.grad
        vals = arr.view(np.float16 if self.storage == "float16" else np.float32)
        sc = self.scale if which == "data" else self.grad_scale
        with np.errstate(over="ignore"):  # a spectrum of values near float32's limits may not fit
            return (from_rows(vals, self.padded, self.halo).astype(np.float64) / sc).astype(np.float32)

    @property
    def shading(self) -> bool:
        return self.grad is not None

    @property
    def nbytes(self) -> int:
        """Bytes of all stored spectra (the marks live inside them)."""
        return int(self.data.nbytes + (self.grad.nbytes if self.grad is not None else 0))

    @property
    def bytes_per_voxel(self) -> float:
        return self.nbytes / float(np.prod(self.shape))

    def __repr__(self) -> str:
        return (
            f"Spectrum(shape={self.shape}, padded={self.padded}, quality={self.quality!r}, "
            f"storage={self.storage!r}, shading={self.shading}, nbytes={self.nbytes})"
        )

    # ------------------------------------------------------------------ persistence
    def _header(self) -> dict:
        return {
            "version": FORMAT_VERSION,
            "shape": list(self.shape),
            "padded": list(self.padded),
            "filter": {"sigma": self.filter.sigma, "width": self.filter.width, "beta": self.filter.beta},
            "quality": self.quality,
            "storage": self.storage,
            "scale": self.scale,
            "grad_scale": self.grad_scale,
            "background": self.background,
            "adaptive_db": self.adaptive_db,
            "spacing": list(self.spacing),
            "info": self.info,
        }

    def save(self, path) -> Path:
        """Write atomically: a temporary file in the same folder, fsync, then rename."""
        path = Path(path)
        arrays = {"data": self.data}
        if self.grad is not None:
            arrays["grad"] = self.grad
        header = self._header()
        header["arrays"] = {}
        offset = 0
        for name, arr in arrays.items():
            a = np.ascontiguousarray(arr)
            header["arrays"][name] = {
                "dtype": a.dtype.str,
                "shape": list(a.shape),
                "offset": offset,
                "nbytes": int(a.nbytes),
                "crc32": zlib.crc32(memoryview(a).cast("B")) & 0xFFFFFFFF,
            }
            offset += -(-a.nbytes // _ALIGN) * _ALIGN
        hbytes = json.dumps(header).encode()
        start = -(-(len(MAGIC) + 8 + len(hbytes)) // _ALIGN) * _ALIGN
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            with open(tmp, "wb") as fh:
                fh.write(MAGIC)
                fh.write(struct.pack("<Q", len(hbytes)))
                fh.write(hbytes)
                fh.write(b"\0" * (start - fh.tell()))
                for name, arr in arrays.items():
                    meta = header["arrays"][name]
                    fh.seek(start + meta["offset"])
                    fh.write(memoryview(np.ascontiguousarray(arr)).cast("B"))
                fh.truncate(start + offset)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        fsync_dir(path.parent)  # make the rename durable
        return path

    @classmethod
    def load(cls, path, mmap: bool = True, verify: bool = True) -> Spectrum:
        """Read a spectrum file; ``mmap=True`` maps the arrays read-only instead of reading them."""
        path = Path(path)
        try:
            size = path.stat().st_size
            with open(path, "rb") as fh:
                magic = fh.read(len(MAGIC))
                if magic != MAGIC:
                    raise SpectrumFileError(f"{path.name}: not a fvr-numba spectrum file")
                (hlen,) = struct.unpack("<Q", fh.read(8))
                if hlen > 1 << 20:
                    raise SpectrumFileError(f"{path.name}: header too large")
                header = json.loads(fh.read(hlen).decode())
        except (OSError, struct.error, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SpectrumFileError(f"{path.name}: unreadable spectrum header ({exc})") from None
        if header.get("version") != FORMAT_VERSION:
            raise SpectrumFileError(f"{path.name}: unsupported spectrum version {header.get('version')}")
        start = -(-(len(MAGIC) + 8 + hlen) // _ALIGN) * _ALIGN
        arrays = {}
        for name, meta in header["arrays"].items():
            dtype = np.dtype(meta["dtype"])
            shape = tuple(meta["shape"])
            if dtype not in (np.dtype("<u2"), np.dtype("<u4")) or len(shape) != 1:
                raise SpectrumFileError(f"{path.name}: bad array {name}")
            if start + meta["offset"] + meta["nbytes"] > size or meta["nbytes"] != dtype.itemsize * int(np.prod(shape)):
                raise SpectrumFileError(f"{path.name}: truncated (array {name})")
            if mmap:
                arr = np.memmap(path, dtype=dtype, mode="r", offset=start + meta["offset"], shape=shape)
            else:
                arr = np.fromfile(path, dtype=dtype, count=int(np.prod(shape)), offset=start + meta["offset"]).reshape(
                    shape
                )
            if verify and zlib.crc32(memoryview(np.ascontiguousarray(arr)).cast("B")) & 0xFFFFFFFF != meta["crc32"]:
                raise SpectrumFileError(f"{path.name}: checksum mismatch in {name} (file is corrupt)")
            arrays[name] = arr
        f = header["filter"]
        return cls(
            shape=tuple(header["shape"]),
            padded=tuple(header["padded"]),
            filter=Filter(f["sigma"], f["width"], f["beta"]),
            quality=header["quality"],
            storage=header["storage"],
            data=arrays["data"],
            scale=header["scale"],
            grad=arrays.get("grad"),
            grad_scale=header["grad_scale"],
            background=header["background"],
            adaptive_db=header["adaptive_db"],
            spacing=tuple(header["spacing"]),
            info=header.get("info", {}),
        )
