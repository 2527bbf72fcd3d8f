"""Reading an upload body with limits: size of the request, size once decompressed.

Accepts ``multipart/form-data`` (file in field ``file``, other fields as form fields) or a raw body
(``?filename=`` and the other fields as query parameters). ``Content-Encoding: gzip``, ``.gz`` files
and single-file ``.zip`` archives are inflated through a bounded reader: past ``max_inflated_bytes``
the upload is refused with 413 before the whole output is produced, and so is one that inflates more than
``MAX_INFLATE_RATIO`` times its packed size once past ``RATIO_FLOOR_BYTES`` (a decompression bomb: 200 KB of
gzip that would be 200 MB of CSV stops after 20 MB, in a fraction of a second).

The request body itself is bounded while it streams in, with or without ``Content-Length``: a raw
body stops at ``max_upload_bytes``, a multipart body (parsed from the ASGI messages through a
counting ``receive``) at ``max_upload_bytes + MULTIPART_OVERHEAD``, so a chunked upload is never
spooled past the limit.
"""

from __future__ import annotations

import io
import zipfile
import zlib
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from starlette.datastructures import UploadFile
from starlette.types import Message, Receive

from app.api.deps import SettingsDep
from app.errors import PayloadTooLarge, UnprocessableContent

CHUNK = 1024 * 1024
MULTIPART_OVERHEAD = 64 * 1024
GZIP_MAGIC = b"\x1f\x8b"
#: A compressed upload may inflate to at most this many times its packed size (real trip logs: 3-20x)...
MAX_INFLATE_RATIO = 100
#: ...once it is past this size; smaller outputs are bounded by ``max_inflated_bytes`` alone [bytes].
RATIO_FLOOR_BYTES = 16 * 1024 * 1024
ZIP_MAGIC = b"PK\x03\x04"


@dataclass(frozen=True)
class UploadBody:
    """The decoded file, its name as uploaded, the name its format is read from (inside a .gz or
    .zip), and the upload's optional fields (raw strings, validated by the route)."""

    data: bytes
    filename: str
    parse_name: str
    fields: dict[str, str]


def _too_large(limit: int, what: str) -> PayloadTooLarge:
    return PayloadTooLarge(f"The {what} exceeds the limit of {limit} bytes.", limit_bytes=limit)


def _bomb(limit: int, packed: int, filename: str | None) -> PayloadTooLarge:
    return PayloadTooLarge(
        f"The upload inflates more than {MAX_INFLATE_RATIO} times its compressed size of {packed} bytes "
        f"(past {limit} bytes): a compression ratio no trip log has; refused as a decompression bomb.",
        limit_bytes=limit,
        filename=filename,
    )


def _ratio_limit(limit: int, packed: int) -> int:
    return min(limit, max(RATIO_FLOOR_BYTES, MAX_INFLATE_RATIO * packed))


def inflate_gzip(data: bytes, limit: int, filename: str | None = None) -> bytes:
    """Decompress gzip ``data`` (all members), refusing output larger than ``limit`` bytes or than the
    ratio limit (``MAX_INFLATE_RATIO`` times the packed size, past ``RATIO_FLOOR_BYTES``)."""
    bound = _ratio_limit(limit, len(data))
    out = bytearray()
    pending = data
    while pending:
        inflater = zlib.decompressobj(16 + zlib.MAX_WBITS)
        try:
            while pending:
                chunk = inflater.decompress(pending, CHUNK)
                out += chunk
                if len(out) > bound:
                    raise (
                        _bomb(bound, len(data), filename)
                        if bound < limit
                        else _too_large(limit, "decompressed upload")
                    )
                pending = inflater.unconsumed_tail
                if inflater.eof:
                    break
            if not inflater.eof:
                raise UnprocessableContent("The gzip stream is truncated.", code="bad-compression")
        except zlib.error as exc:
            raise UnprocessableContent(f"The gzip stream is corrupt: {exc}.", code="bad-compression") from exc
        pending = inflater.unused_data
    return bytes(out)


def inflate_zip(data: bytes, limit: int, filename: str | None = None) -> tuple[bytes, str]:
    """The one file inside a zip archive, read with a bounded reader (the same limits as
    :func:`inflate_gzip`); returns (bytes, member name)."""
    bound = _ratio_limit(limit, len(data))
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = [m for m in archive.infolist() if not m.is_dir()]
        if len(members) != 1:
            raise UnprocessableContent(
                f"A zip upload must hold exactly one file, this one holds {len(members)}.",
                code="bad-compression",
            )
        out = bytearray()
        with archive.open(members[0]) as fh:
            while chunk := fh.read(CHUNK):
                out += chunk
                if len(out) > bound:
                    raise (
                        _bomb(bound, len(data), filename)
                        if bound < limit
                        else _too_large(limit, "decompressed upload")
                    )
        return bytes(out), members[0].filename.rsplit("/", 1)[-1]
    except (zipfile.BadZipFile, zlib.error, EOFError) as exc:
        raise UnprocessableContent(f"The zip archive is corrupt: {exc}.", code="bad-compression") from exc


def decode(data: bytes, filename: str, content_encoding: str | None, limit: int) -> tuple[bytes, str]:
    """Undo transport and file compression; returns the log's bytes and the name to detect its format."""
    if content_encoding and content_encoding.strip().lower() not in ("identity", "gzip", "x-gzip"):
        raise UnprocessableContent(
            f"Content-Encoding {content_encoding!r} is not supported (use gzip).", code="bad-compression"
        )
    if content_encoding and content_encoding.strip().lower() in ("gzip", "x-gzip"):
        data = inflate_gzip(data, limit, filename)
    lower = filename.lower()
    if lower.endswith(".gz"):
        if data[:2] != GZIP_MAGIC:
            raise UnprocessableContent(
                f"{filename} is named .gz but is not gzip data.", code="bad-compression"
            )
        data, filename = inflate_gzip(data, limit, filename), filename[:-3]
    elif lower.endswith(".zip"):
        if data[:4] != ZIP_MAGIC:
            raise UnprocessableContent(
                f"{filename} is named .zip but is not a zip archive.", code="bad-compression"
            )
        data, filename = inflate_zip(data, limit, filename)
    if len(data) > limit:
        raise _too_large(limit, "decompressed upload")
    return data, filename


async def _read_limited(stream, limit: int) -> bytes:
    out = bytearray()
    async for chunk in stream:
        out += chunk
        if len(out) > limit:
            raise _too_large(limit, "upload")
    return bytes(out)


class _LimitedReceive:
    """An ASGI ``receive`` that counts the body bytes it passes on and raises 413 past ``limit_bytes``.

    The error is raised before the message that crosses the limit reaches the form parser, so the
    parser (and its spooled temporary files) never sees more than ``limit_bytes`` of the body.
    """

    def __init__(self, receive: Receive, limit_bytes: int, max_upload_bytes: int) -> None:
        self._receive = receive
        self.limit_bytes = limit_bytes
        self.max_upload_bytes = max_upload_bytes
        self.received_bytes = 0

    async def __call__(self) -> Message:
        message = await self._receive()
        if message["type"] == "http.request":
            self.received_bytes += len(message.get("body", b""))
            if self.received_bytes > self.limit_bytes:
                raise _too_large(self.max_upload_bytes, "upload")
        return message


async def read_upload(request: Request, settings: SettingsDep) -> UploadBody:
    """Dependency: the upload's bytes (decompressed, within limits), file name and fields."""
    limit = settings.max_upload_bytes
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit + MULTIPART_OVERHEAD:
        raise _too_large(limit, "upload")
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        # Parse from a Request on the same scope whose receive stops at the limit: Starlette's form
        # parser spools the whole body before returning, whatever Content-Length says.
        limited = Request(request.scope, _LimitedReceive(request.receive, limit + MULTIPART_OVERHEAD, limit))
        form = await limited.form(max_files=1, max_fields=20)
        try:
            upload = form.get("file")
            if not isinstance(upload, UploadFile):
                raise UnprocessableContent(
                    "A multipart upload needs the file in the form field 'file'.", code="missing-file"
                )
            raw = bytearray()
            while chunk := await upload.read(CHUNK):
                raw += chunk
                if len(raw) > limit:
                    raise _too_large(limit, "upload")
            filename = upload.filename or ""
            fields = {k: v for k, v in form.items() if isinstance(v, str)}
        finally:
            await form.close()
        data = bytes(raw)
    else:
        data = await _read_limited(request.stream(), limit)
        fields = dict(request.query_params)
        filename = fields.pop("filename", "")
    # the name as a label, never a path: its last component, without control characters; "." and ".." are none
    filename = filename.replace("\\", "/").rsplit("/", 1)[-1]
    filename = "".join(ch for ch in filename if ch.isprintable()).strip()
    if not filename.strip("."):
        filename = ""
    if not filename:
        raise UnprocessableContent(
            "The upload needs a file name (multipart filename or ?filename=) to tell its format.",
            code="missing-filename",
        )
    if not data:
        raise UnprocessableContent("The uploaded file is empty.", code="empty-file", filename=filename)
    data, inner_name = decode(
        data, filename, request.headers.get("content-encoding"), settings.max_inflated_bytes
    )
    return UploadBody(data=data, filename=filename, parse_name=inner_name, fields=fields)


UploadDep = Annotated[UploadBody, Depends(read_upload)]
