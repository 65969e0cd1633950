"""Uploads streamed to disk: a multipart field ``file`` (or a raw body) goes to a temporary file
in the data directory, hashed and counted as it arrives, and is refused (413) the moment it
passes the size limit, so a large upload never sits in memory.  A multipart body must end with
its closing boundary: one cut short is a 400, never taken for the whole file.  A second field
``labels`` (a label map for a channel volume, :mod:`fvr_numba.channels`) is streamed the same
way into its own temporary file (``sink.labels``, both within the size limit together)."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

from fastapi import HTTPException, Request
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header

from .settings import Settings


class UploadTooLarge(Exception):
    """More bytes than the limit arrived (answered as 413 by :func:`receive_upload`)."""


class UploadDiskFull(Exception):
    """The data directory could not take the upload (answered as 507 by :func:`receive_upload`)."""


class UploadSink:
    """Streams one multipart field (or a raw body) to a temporary file, hashing and counting."""

    def __init__(self, tmp_dir: Path, limit: int):
        self.limit = limit
        self.size = 0
        self.sha = hashlib.sha256()
        self.labels: UploadSink | None = None  # the multipart field "labels", when sent
        self.labels_name: str | None = None
        fd, name = tempfile.mkstemp(dir=tmp_dir, prefix="upload-")
        self.path = Path(name)
        self.fh = os.fdopen(fd, "wb")

    def write(self, data) -> None:
        self.size += len(data)
        if self.size > self.limit:
            raise UploadTooLarge()
        self.sha.update(data)
        try:
            self.fh.write(data)
        except OSError as exc:
            raise UploadDiskFull(exc.strerror or str(exc)) from None

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.close()

    def discard(self) -> None:
        self.close()
        if self.labels is not None:
            self.labels.discard()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


class _Form:
    """The multipart parser's callbacks: the field ``file`` streamed into ``sink``, its headers
    and file name kept, other fields counted (64 KiB together at most)."""

    def __init__(self, sink: UploadSink):
        self.sink = sink
        self.headers: dict = {}
        self.field = b""
        self.value = b""
        self.in_file = False
        self.found = False
        self.filename: str | None = None
        self.other = 0

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_part_data": self.on_part_data,
        }

    def on_part_begin(self):
        self.headers = {}
        self.in_file = False
        self.in_labels = False

    def on_header_field(self, data, start, end):
        self.field += data[start:end]

    def on_header_value(self, data, start, end):
        self.value += data[start:end]

    def on_header_end(self):
        if len(self.headers) < 16:
            self.headers[self.field.lower()[:64]] = self.value[:4096]
        self.field = b""
        self.value = b""

    def on_headers_finished(self):
        _disp, opts = parse_options_header(self.headers.get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("latin-1")
        if name == "file" and not self.found:
            self.in_file = True
            self.found = True
            fn = opts.get(b"filename")
            self.filename = fn.decode("utf-8", "replace") if fn is not None else None
        elif name == "labels" and self.sink.labels is None:
            self.in_labels = True
            self.sink.labels = UploadSink(self.sink.path.parent, self.sink.limit)
            fn = opts.get(b"filename")
            self.sink.labels_name = fn.decode("utf-8", "replace") if fn is not None else None

    def on_part_data(self, data, start, end):
        if self.in_file:
            self.sink.write(data[start:end])
        elif getattr(self, "in_labels", False):
            if self.sink.size + self.sink.labels.size + end - start > self.sink.limit:
                raise UploadTooLarge()
            self.sink.labels.write(data[start:end])
        else:
            self.other += end - start
            if self.other > 1 << 16:
                raise HTTPException(413, "form fields other than 'file' are limited to 64 KiB")


async def _receive_multipart(request: Request, sink: UploadSink, params: dict) -> str | None:
    """Stream a ``multipart/form-data`` body's field ``file`` into ``sink``; its file name.  A
    body that ends before its closing boundary (cut short) is a 400, not a complete upload."""
    boundary = params.get(b"boundary")
    if not boundary or len(boundary) > 200:
        raise HTTPException(400, "multipart upload without a valid boundary")
    form = _Form(sink)
    parser = MultipartParser(boundary, form.callbacks())
    async for chunk in request.stream():
        try:
            parser.write(chunk)
        except (UploadTooLarge, UploadDiskFull, HTTPException):
            raise
        except Exception as exc:
            raise HTTPException(400, f"malformed multipart body ({exc})") from None
    if parser.state != MultipartState.END:
        raise HTTPException(
            400,
            "malformed multipart body: it ends before its closing boundary (the upload was cut short); send it again",
        )
    try:
        parser.finalize()
    except Exception as exc:
        raise HTTPException(400, f"malformed multipart body ({exc})") from None
    if not form.found:
        raise HTTPException(422, "the multipart form needs a field named 'file' holding the volume")
    return form.filename


def _check_declared_length(request: Request, limit: int, tmp_dir: Path, too_large: HTTPException) -> None:
    """413 / 507 from the Content-Length before a byte is read (400 for one that is not a number)."""
    clen = request.headers.get("content-length")
    if clen is None:
        return
    try:
        n = int(clen)
    except ValueError:
        raise HTTPException(400, "invalid Content-Length") from None
    if n > limit + (1 << 16):  # allow for the multipart framing
        raise too_large
    try:
        free = shutil.disk_usage(tmp_dir).free
    except OSError:
        free = None
    if free is not None and n > free:
        raise HTTPException(507, f"the upload of {n:,} bytes does not fit the data directory's {free:,} free bytes")


async def receive_upload(request: Request, settings: Settings, tmp_dir: Path) -> tuple[UploadSink, str | None]:
    """The uploaded file, streamed to disk with the size limit enforced as bytes arrive.

    Parameters
    ----------
    request : Request
        A ``multipart/form-data`` upload (the field ``file``; other fields are limited to
        64 KiB together) or a raw ``application/octet-stream`` body (the name from the query
        parameter ``filename``).
    settings : Settings
        ``max_upload_mb`` is the limit.
    tmp_dir : Path
        Where the temporary file is written (the data directory's ``tmp``).

    Returns
    -------
    (UploadSink, str | None)
        The closed sink (its ``path``, ``size`` and ``sha``; the caller discards it) and the
        client's file name.

    Raises
    ------
    HTTPException
        400 / 413 / 415 / 422 for a malformed (a multipart body cut short included), too large,
        wrongly typed or empty upload, 507 for one the data directory cannot take (nothing is
        left on disk then).
    """
    limit = settings.max_upload_bytes
    too_large = HTTPException(413, f"upload exceeds the limit of {settings.max_upload_mb:g} MB (FVR_MAX_UPLOAD_MB)")
    _check_declared_length(request, limit, tmp_dir, too_large)
    mime, params = parse_options_header(request.headers.get("content-type", ""))
    if mime not in (b"multipart/form-data", b"application/octet-stream", b""):
        raise HTTPException(
            415,
            "send the volume as multipart/form-data (field 'file') or "
            f"application/octet-stream, not {mime.decode('latin-1')[:60]!r}",
        )
    sink = UploadSink(tmp_dir, limit)
    try:
        if mime == b"multipart/form-data":
            filename = await _receive_multipart(request, sink, params)
        else:
            async for chunk in request.stream():
                sink.write(chunk)
            filename = request.query_params.get("filename")
        sink.close()
        if sink.labels is not None:
            sink.labels.close()
        if sink.size == 0:
            raise HTTPException(400, "the uploaded file is empty")
        return sink, filename
    except UploadTooLarge:
        sink.discard()
        raise too_large from None
    except UploadDiskFull as exc:
        sink.discard()
        raise HTTPException(507, f"the data directory cannot take the upload ({exc})") from None
    except BaseException:
        sink.discard()
        raise
