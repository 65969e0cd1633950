"""Uploads streamed to disk: a multipart field ``file`` (or a raw body) goes to a temporary file
in the data directory, hashed and counted as it arrives, and is refused (413) the moment it
passes the size limit, so a large upload never sits in memory."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

from fastapi import HTTPException, Request
from python_multipart.multipart import MultipartParser, parse_options_header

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
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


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
        client's file name.  HTTPException 400 / 413 / 415 / 422 for a malformed, too large,
        wrongly typed or empty upload, 507 for one the data directory cannot take (nothing is
        left on disk then).
    """
    limit = settings.max_upload_bytes
    too_large = HTTPException(413, f"upload exceeds the limit of {settings.max_upload_mb:g} MB (FVR_MAX_UPLOAD_MB)")
    clen = request.headers.get("content-length")
    if clen is not None:
        try:
            if int(clen) > limit + (1 << 16):  # allow for the multipart framing
                raise too_large
        except ValueError:
            raise HTTPException(400, "invalid Content-Length") from None
        try:
            free = shutil.disk_usage(tmp_dir).free
        except OSError:
            free = None
        if free is not None and int(clen) > free:
            raise HTTPException(
                507, f"the upload of {int(clen):,} bytes does not fit the data directory's {free:,} free bytes"
            )
    ctype = request.headers.get("content-type", "")
    mime, params = parse_options_header(ctype)
    sink = UploadSink(tmp_dir, limit)
    try:
        if mime == b"multipart/form-data":
            boundary = params.get(b"boundary")
            if not boundary or len(boundary) > 200:
                raise HTTPException(400, "multipart upload without a valid boundary")
            state = {
                "headers": {},
                "field": b"",
                "value": b"",
                "name": None,
                "filename": None,
                "in_file": False,
                "found": False,
                "other": 0,
            }

            def on_part_begin():
                state["headers"] = {}
                state["in_file"] = False

            def on_header_field(data, start, end):
                state["field"] += data[start:end]

            def on_header_value(data, start, end):
                state["value"] += data[start:end]

            def on_header_end():
                if len(state["headers"]) < 16:
                    state["headers"][state["field"].lower()[:64]] = state["value"][:4096]
                state["field"] = b""
                state["value"] = b""

            def on_headers_finished():
                disp, opts = parse_options_header(state["headers"].get(b"content-disposition", b""))
                name = opts.get(b"name", b"").decode("latin-1")
                if name == "file" and not state["found"]:
                    state["in_file"] = True
                    state["found"] = True
                    fn = opts.get(b"filename")
                    state["filename"] = fn.decode("utf-8", "replace") if fn is not None else None

            def on_part_data(data, start, end):
                if state["in_file"]:
                    sink.write(data[start:end])
                else:
                    state["other"] += end - start
                    if state["other"] > 1 << 16:
                        raise HTTPException(413, "form fields other than 'file' are limited to 64 KiB")

            parser = MultipartParser(
                boundary,
                {
                    "on_part_begin": on_part_begin,
                    "on_header_field": on_header_field,
                    "on_header_value": on_header_value,
                    "on_header_end": on_header_end,
                    "on_headers_finished": on_headers_finished,
                    "on_part_data": on_part_data,
                },
            )
            async for chunk in request.stream():
                try:
                    parser.write(chunk)
                except (UploadTooLarge, UploadDiskFull, HTTPException):
                    raise
                except Exception as exc:
                    raise HTTPException(400, f"malformed multipart body ({exc})") from None
            try:
                parser.finalize()
            except Exception as exc:
                raise HTTPException(400, f"malformed multipart body ({exc})") from None
            if not state["found"]:
                raise HTTPException(422, "the multipart form needs a field named 'file' holding the volume")
            filename = state["filename"]
        elif mime in (b"application/octet-stream", b""):
            async for chunk in request.stream():
                sink.write(chunk)
            filename = request.query_params.get("filename")
        else:
            raise HTTPException(
                415,
                "send the volume as multipart/form-data (field 'file') or "
                f"application/octet-stream, not {mime.decode('latin-1')[:60]!r}",
            )
        sink.close()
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
