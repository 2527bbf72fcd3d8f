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

import codecs
import io
import zipfile
import zlib
from contextlib import aclosing
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.exceptions import HTTPException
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
    out: list[bytes] = []  # joined once: a buffer grown piece by piece is page-faulted in again and again
    size = 0
    pending = data
    while pending:
        inflater = zlib.decompressobj(16 + zlib.MAX_WBITS)
        try:
            while pending:
                chunk = inflater.decompress(pending, CHUNK)
                out.append(chunk)
                size += len(chunk)
                if size > bound:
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
    return b"".join(out)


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
        out: list[bytes] = []
        size = 0
        with archive.open(members[0]) as fh:
            while chunk := fh.read(CHUNK):
                out.append(chunk)
                size += len(chunk)
                if size > bound:
                    raise (
                        _bomb(bound, len(data), filename)
                        if bound < limit
                        else _too_large(limit, "decompressed upload")
                    )
        return b"".join(out), members[0].filename.rsplit("/", 1)[-1]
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
    out: list[bytes] = []
    size = 0
    async for chunk in stream:
        out.append(chunk)
        size += len(chunk)
        if size > limit:
            raise _too_large(limit, "upload")
    return b"".join(out)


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


#: Starlette's ``Request.form`` limits, as the upload used them: one file, 20 text fields of at most 1 MiB each.
MAX_FILES = 1
MAX_FIELDS = 20
MAX_FIELD_BYTES = 1024 * 1024


def _decode_text(raw: bytes, charset: str) -> str:
    try:
        return raw.decode(charset)
    except (UnicodeDecodeError, LookupError):
        return raw.decode("latin-1")


class _Form:
    """python-multipart callbacks that collect a form: text fields as str, a file part as its name and the list
    of its pieces (joined once at the end). Limits and messages are those of Starlette's ``Request.form`` (a
    :class:`_FormError` is its 400): what the upload used before, which spooled the file to a temporary file
    past 1 MiB (a thread hand-off for every chunk, and the file read back) and copied it twice more."""

    def __init__(self, charset: str) -> None:
        self.charset = charset
        self.items: list[tuple[str, str | tuple[str, list]]] = []
        self.files = self.fields = 0
        self._header = self._value = self._disposition = b""
        self._name = ""
        self._text: bytearray | None = None
        self._pieces: list[bytes | memoryview] | None = None
        self._filename = ""

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
        }

    def on_part_begin(self) -> None:
        self._disposition = b""

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def on_header_end(self) -> None:
        if self._header.lower() == b"content-disposition":
            self._disposition = self._value
        self._header = self._value = b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._disposition)
        if b"name" not in options:
            raise _FormError('The Content-Disposition header field "name" must be provided.')
        self._name = _decode_text(options[b"name"], self.charset)
        if b"filename" in options:
            self.files += 1
            if self.files > MAX_FILES:
                raise _FormError(f"Too many files. Maximum number of files is {MAX_FILES}.")
            self._filename = _decode_text(options[b"filename"], self.charset)
            self._pieces, self._text = [], None
        else:
            self.fields += 1
            if self.fields > MAX_FIELDS:
                raise _FormError(f"Too many fields. Maximum number of fields is {MAX_FIELDS}.")
            self._pieces, self._text = None, bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._pieces is not None:
            # a view of the received bytes, not a copy (a piece over 128 KiB would be page-faulted in afresh)
            self._pieces.append(memoryview(data)[start:end] if type(data) is bytes else data[start:end])
            return
        if len(self._text) + end - start > MAX_FIELD_BYTES:
            raise _FormError(f"Part exceeded maximum size of {MAX_FIELD_BYTES // 1024}KB.")
        self._text += data[start:end]

    def on_part_end(self) -> None:
        if self._pieces is not None:
            self.items.append((self._name, (self._filename, self._pieces)))
        else:
            self.items.append((self._name, _decode_text(self._text, self.charset)))


class _FormError(Exception):
    """A multipart body the form parser refuses (400, as ``Request.form`` answers)."""


async def _read_multipart(request: Request, limit: int) -> tuple[bytes, str, dict[str, str]]:
    """The file (field ``file``), its name and the text fields of a multipart body (the last of each name, as
    Starlette's ``FormData`` has it). The body is bounded by ``request``'s receive already."""
    kind, params = parse_options_header(request.headers.get("content-type"))
    form = _Form("utf-8")
    if kind == b"multipart/form-data":  # another type: no form, hence no file (as Request.form reads it)
        charset = params.get(b"charset", b"utf-8").decode("latin-1")
        try:
            form.charset = codecs.lookup(charset).name
        except LookupError:
            form.charset = "latin-1"
        try:
            if b"boundary" not in params:
                raise _FormError("Missing boundary in multipart.")
            try:
                parser = MultipartParser(params[b"boundary"], form.callbacks())
                async with aclosing(request.stream()) as stream:
                    async for chunk in stream:
                        parser.write(chunk)
                parser.finalize()
            except FormParserError as exc:
                raise _FormError("Invalid multipart data.") from exc
        except _FormError as exc:
            raise HTTPException(status_code=400, detail=str(exc)) from exc
    last = dict(form.items)
    upload = last.get("file")
    if not isinstance(upload, tuple):
        raise UnprocessableContent(
            "A multipart upload needs the file in the form field 'file'.", code="missing-file"
        )
    filename, pieces = upload
    # one allocation: a buffer grown chunk by chunk (bytearray, BytesIO) is page-faulted in again and again
    data = b"".join(pieces)
    if len(data) > limit:
        raise _too_large(limit, "upload")
    return data, filename, {k: v for k, v in last.items() if isinstance(v, str)}


async def read_upload(request: Request, settings: SettingsDep) -> UploadBody:
    """Dependency: the upload's bytes (decompressed, within limits), file name and fields."""
    limit = settings.max_upload_bytes
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit + MULTIPART_OVERHEAD:
        raise _too_large(limit, "upload")
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        # Parse from a Request on the same scope whose receive stops at the limit: Starlette's form
        # parser reads the whole body before returning, whatever Content-Length says.
        limited = Request(request.scope, _LimitedReceive(request.receive, limit + MULTIPART_OVERHEAD, limit))
        data, filename, fields = await _read_multipart(limited, limit)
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
