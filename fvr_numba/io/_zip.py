"""Zip archives, read with a bound (private): the one member reader every zip path goes through.

Python's :mod:`zipfile` bounds a deflated member's output by what is asked for, but inflates a
whole read chunk of a bzip2 or lzma member before cutting it to size: 899 bytes declaring 1000
can hold a gibibyte of zeros, and ``ZipExtFile.read(n)`` then holds it all.  :class:`BoundedZip`
is a :class:`zipfile.ZipFile` whose members are read by :class:`MemberReader` instead: the
compressed bytes are fed to the decompressor (deflate: ``zlib.decompressobj(-15)``, bzip2:
``bz2.BZ2Decompressor``, lzma: ``lzma.LZMADecompressor`` on zip's own 4-byte + properties
header; stored members as they are) asking for no more output than the caller wants, and never
more than the member's declared size plus one byte: a member that inflates past its declared
``file_size`` is refused at once (:class:`~fvr_numba.errors.VolumeError` naming the member and
its declared size), and its CRC is checked once the declared size is reached.  Other
compression methods and encrypted members are refused by name.

Sniffing (:mod:`~fvr_numba.io.formats`), ``.npz``, slice stacks, DICOM series and zipped zarr
stores all open their archive with :func:`open_zip`, so each member costs at most its declared
size (which the readers check against their budgets before reading it) whatever its method.
"""

from __future__ import annotations

import bz2
import lzma
import os
import re
import struct
import threading
import zipfile
import zlib

from ..errors import VolumeError

#: Most entries a zip may list (read from its end record before the central directory is parsed).
MAX_ZIP_ENTRIES = 20000
#: Compression methods read: stored, deflate, bzip2, lzma (zip's method numbers).
METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate", zipfile.ZIP_BZIP2: "bzip2", 14: "lzma"}
_INPUT = 1 << 16  # compressed bytes fed to a decompressor at a time
_LOCAL = struct.Struct("<4s5H3L2H")  # a local file header (30 bytes)


def name_label(name: str) -> str:
    """An archive member's name made safe to show in a message (it is never used as a path).

    Parameters
    ----------
    name : str
        The member's name as the archive gives it.

    Returns
    -------
    str
        The ``repr`` of its last path component, printable characters only, at most 60 of them
        (``'?'`` when none are left).
    """
    base = re.split(r"[\\/]", name.rstrip("/"))[-1]
    base = "".join(ch for ch in base if ch.isprintable())[:60]
    return repr(base or "?")


def _zip_entries(fh, what: str) -> int:
    """The entry count from a zip's end record, before zipfile parses (and allocates) the
    whole central directory."""
    try:
        end = zipfile._EndRecData(fh)  # handles zip64; private but stable since Python 2
    except AttributeError:  # pragma: no cover - a future Python without it: zipfile still bounds
        return 0
    except (OSError, struct.error, ValueError):
        end = None
    if not end:
        raise VolumeError(f"{what}: not a valid zip archive (no end of central directory)")
    return int(end[zipfile._ECD_ENTRIES_TOTAL])


def _lzma_decompressor(props: bytes) -> lzma.LZMADecompressor:
    """A raw LZMA1 decoder from the 5 properties bytes of zip's lzma header (lc/lp/pb, dictionary)."""
    if len(props) != 5 or props[0] >= 9 * 5 * 5:
        raise ValueError("bad lzma properties")
    d, lc = divmod(props[0], 9)
    pb, lp = divmod(d, 5)
    (dict_size,) = struct.unpack("<I", props[1:5])
    filters = [{"id": lzma.FILTER_LZMA1, "dict_size": dict_size, "lc": lc, "lp": lp, "pb": pb}]
    return lzma.LZMADecompressor(lzma.FORMAT_RAW, filters=filters)


class MemberReader:
    """One member of a :class:`BoundedZip`, decompressed with a bound (module doc): ``read(n)``
    inflates at most ``n`` bytes (and never past the declared size plus one, which is refused);
    ``readinto``, ``tell``, ``readable`` and the context manager as for a binary file.

    Every failure is a :class:`~fvr_numba.errors.VolumeError` naming the member: an unknown
    method, encryption, a bad local header, truncated or corrupt data, output past the declared
    size, a CRC mismatch.
    """

    def __init__(self, zf: BoundedZip, info: zipfile.ZipInfo):
        self._zf, self.info = zf, info
        self._label = f"{zf.what}: member {name_label(info.filename)}"
        if info.flag_bits & 0x1:
            raise VolumeError(f"{self._label} is encrypted")
        if info.compress_type not in METHODS:
            raise VolumeError(
                f"{self._label} uses compression method {info.compress_type}; {', '.join(METHODS.values())} are read"
            )
        self.size = int(info.file_size)
        self._method = info.compress_type
        self._pos = self._data_start()
        self._end = self._pos + int(info.compress_size)
        self._out = 0  # bytes given so far
        self._crc = 0
        self._d = None  # the decompressor
        self._tail = b""  # deflate: the input it has not consumed yet
        if self._method == zipfile.ZIP_STORED and info.compress_size != info.file_size:
            raise VolumeError(f"{self._label} is stored but its sizes differ (a corrupt archive)")

    def _data_start(self) -> int:
        head = self._zf.raw_read(self.info.header_offset, _LOCAL.size)
        if len(head) != _LOCAL.size or head[:4] != b"PK\x03\x04":
            raise VolumeError(f"{self._label}: bad local file header (a corrupt archive)")
        fields = _LOCAL.unpack(head)
        start = self.info.header_offset + _LOCAL.size + fields[-2] + fields[-1]
        if start + int(self.info.compress_size) > self._zf.archive_size:
            raise VolumeError(f"{self._label} is truncated (the archive ends inside it)")
        return start

    # ------------------------------------------------------------------ the compressed input
    def _input(self, n: int = _INPUT) -> bytes:
        n = min(n, self._end - self._pos)
        if n <= 0:
            return b""
        data = self._zf.raw_read(self._pos, n)
        if not data:
            raise VolumeError(f"{self._label} is truncated")
        self._pos += len(data)
        return data

    def _start(self):
        if self._method == zipfile.ZIP_DEFLATED:
            self._d = zlib.decompressobj(-15)
        elif self._method == zipfile.ZIP_BZIP2:
            self._d = bz2.BZ2Decompressor()
        elif self._method == 14:
            head = self._input(4)
            if len(head) < 4:
                raise VolumeError(f"{self._label}: truncated lzma header")
            (psize,) = struct.unpack("<H", head[2:4])
            props = self._input(psize)
            if len(props) != psize:
                raise VolumeError(f"{self._label}: truncated lzma header")
            try:
                self._d = _lzma_decompressor(props)
            except (ValueError, lzma.LZMAError) as exc:
                raise VolumeError(f"{self._label}: bad lzma header ({exc})") from None

    def _some(self, want: int) -> bytes:
        """At most ``want`` (>= 1) more output bytes; b"" at the end of the member's data."""
        if self._method == zipfile.ZIP_STORED:
            return self._input(min(want, _INPUT))
        if self._d is None:
            self._start()
        d = self._d
        if d.eof:
            return b""
        if self._method == zipfile.ZIP_DEFLATED:
            while True:
                data = self._tail or self._input()
                if not data:
                    return b""
                piece = d.decompress(data, want)
                self._tail = d.unconsumed_tail
                if piece or d.eof:
                    return piece
        idle = 0
        while True:  # bzip2, lzma: the decompressor keeps the input it was given
            data = self._input() if d.needs_input else b""
            if d.needs_input and not data:
                return b""
            piece = d.decompress(data, max_length=want)
            if piece or d.eof:
                return piece
            idle = 0 if data else idle + 1
            if idle > 2:  # no input taken and no output given: a stream that goes nowhere
                raise VolumeError(f"{self._label} is corrupt (the compressed data make no progress)")

    def read(self, n: int = -1) -> bytes:
        """Up to ``n`` bytes (all the rest, at most the declared size, when ``n`` is negative).

        Parameters
        ----------
        n : int
            The most bytes wanted.

        Returns
        -------
        bytes
            Fewer than ``n`` only at the end of the member (which is then checked: its size and CRC).

        Raises
        ------
        VolumeError
            As the class says.
        """
        if n is None or n < 0:
            n = self.size - self._out
        out = bytearray()
        try:
            while len(out) < n:
                # one byte past the declared size is asked for at the end: it must not exist
                want = min(n - len(out), self.size + 1 - self._out - len(out))
                piece = self._some(max(want, 1))
                if not piece:
                    break
                out += piece
                if self._out + len(out) > self.size:
                    raise VolumeError(
                        f"{self._label} inflates to more than its declared size of {self.size:,} bytes "
                        "(a decompression bomb?)"
                    )
                if self._out + len(out) == self.size:
                    self._crc = zlib.crc32(out, self._crc)
                    self._out += len(out)
                    self._finish()
                    return bytes(out)
        except (zlib.error, lzma.LZMAError, OSError, EOFError) as exc:
            raise VolumeError(f"{self._label} is corrupt ({type(exc).__name__}: {exc})"[:300]) from None
        self._crc = zlib.crc32(out, self._crc)
        self._out += len(out)
        if len(out) < n and self._out < self.size:
            raise VolumeError(
                f"{self._label} is truncated or corrupt: it holds {self._out:,} of its declared {self.size:,} bytes"
            )
        return bytes(out)

    def _finish(self) -> None:
        """At the declared size: nothing may follow, and the CRC must match."""
        if self._some(1):
            raise VolumeError(
                f"{self._label} inflates to more than its declared size of {self.size:,} bytes (a decompression bomb?)"
            )
        if self._crc != self.info.CRC:
            raise VolumeError(f"{self._label} fails its CRC check (a corrupt archive)")

    def readinto(self, buf) -> int:
        """Fill ``buf`` with up to ``len(buf)`` bytes; returns how many (0 at the end).

        Parameters
        ----------
        buf : writable buffer
            Where the bytes go.

        Returns
        -------
        int
        """
        view = memoryview(buf).cast("B")
        data = self.read(len(view))
        view[: len(data)] = data
        return len(data)

    def tell(self) -> int:
        """Bytes read so far.

        Returns
        -------
        int
        """
        return self._out

    def readable(self) -> bool:
        """True.

        Returns
        -------
        bool
        """
        return True

    def close(self) -> None:
        """Drop the decompressor.

        Returns
        -------
        None
        """
        self._d = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class BoundedZip(zipfile.ZipFile):
    """A zip opened for reading whose members are read with a bound (:class:`MemberReader`):
    ``open(member)`` gives a reader, ``read(member)`` its whole declared size.  ``what`` labels
    every message."""

    def __init__(self, fh, what: str, *, own: bool = False):
        self.what = what
        self._raw, self._own = fh, own
        self._raw_lock = threading.RLock()
        fh.seek(0, os.SEEK_END)
        self.archive_size = fh.tell()
        fh.seek(0)
        super().__init__(fh)

    def close(self) -> None:
        """Close the archive (and its file, when :func:`open_zip` opened it).

        Returns
        -------
        None
        """
        super().close()
        if self._own:
            self._raw.close()

    def raw_read(self, offset: int, n: int) -> bytes:
        """``n`` bytes of the archive file at ``offset`` (fewer at its end).

        Parameters
        ----------
        offset : int
            Where, from the start of the archive.
        n : int
            How many.

        Returns
        -------
        bytes
        """
        with self._raw_lock:
            self._raw.seek(offset)
            return self._raw.read(n)

    def open(self, name, mode="r", pwd=None, **kw):
        """A :class:`MemberReader` of a member (``mode="r"``, the only one).

        Parameters
        ----------
        name : str or zipfile.ZipInfo
            The member.
        mode : {"r"}
            Read only.
        pwd : None
            Encrypted members are refused.
        **kw
            Ignored.

        Returns
        -------
        MemberReader
        """
        if mode != "r" or pwd:
            raise ValueError("a BoundedZip is read without a password")
        info = name if isinstance(name, zipfile.ZipInfo) else self.getinfo(name)
        return MemberReader(self, info)

    def read(self, name, pwd=None) -> bytes:
        """A member's bytes, at most its declared size (module doc).

        Parameters
        ----------
        name : str or zipfile.ZipInfo
            The member.
        pwd : None
            Encrypted members are refused.

        Returns
        -------
        bytes
        """
        with self.open(name, pwd=pwd) as f:
            return f.read()


def open_zip(fh, what: str) -> BoundedZip:
    """A zip archive opened for reading, its entry count bounded first (:data:`MAX_ZIP_ENTRIES`)
    and its members read with a bound (:class:`BoundedZip`); every failure a :class:`VolumeError`.

    Parameters
    ----------
    fh : binary file object, str or path-like
        The archive, seekable (a path is opened, and closed with the archive).
    what : str
        The reader's label for the file, the start of every message.

    Returns
    -------
    BoundedZip
        The open archive (the caller closes it).

    Raises
    ------
    VolumeError
        No end of central directory, more than :data:`MAX_ZIP_ENTRIES` entries, or an archive
        zipfile cannot open.
    """
    own = not hasattr(fh, "read")
    if own:
        fh = open(fh, "rb")  # noqa: SIM115 - closed with the archive
    try:
        entries = _zip_entries(fh, what)
        if entries > MAX_ZIP_ENTRIES:
            raise VolumeError(f"{what}: the archive lists {entries:,} entries, more than {MAX_ZIP_ENTRIES:,}")
        try:
            zf = BoundedZip(fh, what, own=own)
        except (zipfile.BadZipFile, ValueError, EOFError, NotImplementedError, struct.error) as exc:
            raise VolumeError(f"{what}: not a valid zip archive ({exc})"[:300]) from None
        except OSError as exc:
            raise VolumeError(f"{what}: not a valid zip archive ({exc.strerror or type(exc).__name__})") from None
    except BaseException:
        if own:
            fh.close()
        raise
    return zf
