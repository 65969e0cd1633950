"""Zarr chunk codecs decoded with a bound (private; needs zarr and numcodecs).

zarr-python decodes a chunk with numcodecs, whose ``zlib``, ``gzip``, ``bz2`` and ``lzma``
codecs inflate the whole of it (a 1 MiB chunk can hold gigabytes of zeros) and whose ``blosc``,
``zstd`` and ``lz4`` codecs allocate whatever their header declares.  :func:`bounded_array`
gives the same array with every compressor wrapped: the streaming ones are inflated at most to
the chunk's own size (the chunk shape times the item size, plus a little for a codec whose
output is another codec's input) and refused past it; the ones whose header declares the size
are checked against it and decoded into a buffer of that size (numcodecs ``decode(buf,
out=)``).  Codecs whose output cannot be bounded this way are refused by name before any chunk
is read; shape-preserving ones (bytes, transpose, crc32c, sharding -- whose inner codecs are
wrapped in turn -- and numcodecs' size-preserving v2 filters) are kept as they are.
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import math
import struct

import numcodecs
import numcodecs.abc
import numpy as np
from zarr.abc.codec import ArrayArrayCodec, BytesBytesCodec
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, GzipCodec, ShardingCodec, ZstdCodec
from zarr.core.array import Array, AsyncArray

from ..errors import VolumeError
from ._common import _Bounded

#: numcodecs compressors (v2 ``compressor``/``filters`` ids) and how each is bounded.
_V2_KINDS = {
    "zlib": "gzip",
    "gzip": "gzip",
    "bz2": "bzip2",
    "lzma": "lzma",
    "blosc": "blosc",
    "zstd": "zstd",
    "lz4": "lz4",
}
#: numcodecs v2 filters whose output is at most a small multiple of their input.
_V2_FILTERS = ("delta", "fixedscaleoffset", "quantize", "astype", "bitround", "shuffle", "packbits")
_V3_KINDS = ((GzipCodec, "gzip"), (ZstdCodec, "zstd"), (BloscCodec, "blosc"))
_SLACK = 4096


def _zstd_size(data: memoryview, what: str) -> int:
    """The content size a zstd frame header declares (refused when it declares none)."""
    if len(data) < 6 or bytes(data[:4]) != b"\x28\xb5\x2f\xfd":
        raise VolumeError(f"{what}: a chunk could not be read (not a zstd frame)")
    fhd = data[4]
    fcs, single, dict_id = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_id]
    n = (1 if single else 0, 2, 4, 8)[fcs]
    if n == 0 or len(data) < pos + n:
        raise VolumeError(f"{what}: a chunk could not be read (a zstd frame that does not declare its size)")
    return int.from_bytes(bytes(data[pos : pos + n]), "little") + (256 if n == 2 else 0)


def decode(kind: str, data, limit: int, what: str, *, lzma_format=None, lzma_filters=None) -> np.ndarray:
    """One chunk's bytes decoded by a compressor, never to more than ``limit`` bytes.

    Parameters
    ----------
    kind : {"gzip", "bzip2", "lzma", "blosc", "zstd", "lz4"}
        The compressor (``gzip`` also reads zlib streams).
    data : bytes-like
        The encoded chunk.
    limit : int
        The most bytes it may decode to.
    what : str
        The label of every message.
    lzma_format, lzma_filters : optional
        For ``lzma``: numcodecs' ``format`` and ``filters``.

    Returns
    -------
    numpy.ndarray
        The decoded bytes (uint8).

    Raises
    ------
    VolumeError
        The chunk decodes (or declares it decodes) to more than ``limit`` bytes, or is corrupt.
    """
    view = memoryview(data).cast("B")
    if kind in ("gzip", "bzip2", "lzma"):
        stream = _Bounded(io.BytesIO(view), kind, what, lzma_format=lzma_format, lzma_filters=lzma_filters)
        try:
            out, more = stream.read(limit), stream.read(1)
        except VolumeError as exc:  # corrupt data
            raise VolumeError(f"{what}: a chunk could not be read ({str(exc)[len(what) + 2 :]})") from None
        if more:
            raise VolumeError(f"{what}: a chunk inflates to more than its {limit:,} bytes (a decompression bomb?)")
        return np.frombuffer(out, np.uint8)
    if kind == "blosc":
        if len(view) < 16:
            raise VolumeError(f"{what}: a chunk could not be read (shorter than its blosc header)")
        (size,) = struct.unpack("<I", view[4:8])
        codec = numcodecs.Blosc()
    elif kind == "zstd":
        size, codec = _zstd_size(view, what), numcodecs.Zstd()
    elif kind == "lz4":
        if len(view) < 4:
            raise VolumeError(f"{what}: a chunk could not be read (shorter than its lz4 header)")
        (size,) = struct.unpack("<I", view[:4])
        codec = numcodecs.LZ4()
    else:  # pragma: no cover - the kinds come from the tables above
        raise VolumeError(f"{what}: unknown codec {kind!r}")
    if size > limit:
        raise VolumeError(
            f"{what}: a {kind} chunk declares {size:,} bytes, more than its {limit:,} (a decompression bomb?)"
        )
    out = np.empty(size, np.uint8)
    try:
        codec.decode(view, out=out)
    except Exception as exc:  # numcodecs raises RuntimeError, ValueError, ...
        raise VolumeError(f"{what}: a chunk could not be read ({kind}: {type(exc).__name__})") from None
    return out


class _BoundedNumcodec(numcodecs.abc.Codec):
    """A v2 compressor (or compressing filter) decoded with :func:`decode` at most to ``limit``."""

    codec_id = "fvr-bounded"  # the instance's is the wrapped codec's

    def __init__(self, inner, kind: str, limit: int, what: str):
        self.inner, self.kind, self.limit, self.what = inner, kind, int(limit), what
        self.codec_id = inner.codec_id

    def decode(self, buf, out=None):
        cfg = self.inner.get_config() if self.kind == "lzma" else {}
        got = decode(
            self.kind, buf, self.limit, self.what, lzma_format=cfg.get("format"), lzma_filters=cfg.get("filters")
        )
        return numcodecs.compat.ndarray_copy(got, out) if out is not None else got

    def encode(self, buf):
        raise VolumeError(f"{self.what}: the store is read only")

    def get_config(self):
        return self.inner.get_config()


@dataclasses.dataclass(frozen=True)
class _BoundedBytesCodec(BytesBytesCodec):
    """A v3 compressor decoded with :func:`decode` at most to its chunk's size (plus a little)."""

    inner: BytesBytesCodec
    kind: str
    what: str
    is_fixed_size = False

    async def _decode_single(self, chunk_bytes, chunk_spec):
        dt = chunk_spec.dtype.to_native_dtype()
        limit = math.prod(chunk_spec.shape) * dt.itemsize
        limit += limit // 16 + _SLACK
        out = await asyncio.to_thread(decode, self.kind, chunk_bytes.as_numpy_array(), limit, self.what)
        return chunk_spec.prototype.buffer.from_array_like(out)

    async def _encode_single(self, chunk_bytes, chunk_spec):
        raise VolumeError(f"{self.what}: the store is read only")

    def compute_encoded_size(self, input_byte_length, chunk_spec):
        return self.inner.compute_encoded_size(input_byte_length, chunk_spec)

    def resolve_metadata(self, chunk_spec):
        return self.inner.resolve_metadata(chunk_spec)

    def evolve_from_array_spec(self, array_spec):
        return dataclasses.replace(self, inner=self.inner.evolve_from_array_spec(array_spec))

    def validate(self, **kw):
        self.inner.validate(**kw)

    def to_dict(self):
        return self.inner.to_dict()


def _codec_name(codec) -> str:
    try:
        name = codec.to_dict().get("name")
    except Exception:
        name = None
    return str(name or type(codec).__name__)[:60]


def _wrap_v3(codec, what: str):
    if isinstance(codec, ShardingCodec):
        return dataclasses.replace(
            codec,
            codecs=tuple(_wrap_v3(c, what) for c in codec.codecs),
            index_codecs=tuple(_wrap_v3(c, what) for c in codec.index_codecs),
        )
    if isinstance(codec, (BytesCodec, Crc32cCodec, ArrayArrayCodec)):
        return codec  # shape-preserving (transpose), endianness, a checksum
    for cls, kind in _V3_KINDS:
        if isinstance(codec, cls):
            return _BoundedBytesCodec(codec, kind, what)
    raise VolumeError(
        f"{what}: the codec {_codec_name(codec)!r} is not read (its output cannot be bounded); "
        "gzip, zstd, blosc, crc32c, transpose and sharding are"
    )


def _wrap_v2(codec, limit: int, what: str, role: str):
    cid = str(getattr(codec, "codec_id", ""))
    if cid in _V2_KINDS:
        return _BoundedNumcodec(codec, _V2_KINDS[cid], limit, what)
    if role == "filter" and cid in _V2_FILTERS:
        return codec
    known = ", ".join(sorted(_V2_KINDS) + (sorted(_V2_FILTERS) if role == "filter" else []))
    raise VolumeError(f"{what}: the {role} {cid[:40]!r} is not read (its output cannot be bounded); {known} are")


def bounded_array(arr, what: str):
    """``arr`` (a zarr v2 or v3 array) with every compressor decoded with a bound (module doc).

    Parameters
    ----------
    arr : zarr.Array
        The array as zarr opened it.
    what : str
        The label of every message.

    Returns
    -------
    zarr.Array
        The same array and store, its codecs wrapped.

    Raises
    ------
    VolumeError
        A codec whose output cannot be bounded (named).
    """
    meta = arr.metadata
    if meta.zarr_format == 2:
        chunk = math.prod(meta.chunks) * np.dtype(arr.dtype).itemsize
        # a compressor before filters gives their input, at most a few times smaller than a chunk
        limit = chunk * (8 if meta.filters else 1) + _SLACK
        new = dataclasses.replace(
            meta,
            compressor=None if meta.compressor is None else _wrap_v2(meta.compressor, limit, what, "compressor"),
            filters=None if not meta.filters else tuple(_wrap_v2(f, limit, what, "filter") for f in meta.filters),
        )
    else:
        new = dataclasses.replace(meta, codecs=tuple(_wrap_v3(c, what) for c in meta.codecs))
    return Array(AsyncArray(new, arr.store_path, arr.config))
