"""Multipart upload bodies: the app's own form reader (app/api/uploads.py) keeps Starlette's ``Request.form``
answers, byte for byte the stored file, the text fields (the last of each name) and the limits."""

from __future__ import annotations

import hashlib

import pytest
from sqlalchemy import select

from app.models import Trip
from tests.api.helpers import canonical_csv, counts
from tests.api.test_upload_streaming_limit import BOUNDARY, _post_streamed, multipart_body

NOTHING = {"trips": 0, "jobs": 0, "blobs": 0, "traces": 0}
MULTIPART = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
END = f"--{BOUNDARY}--\r\n".encode()


def _post(client, tenant, body: bytes, headers: dict[str, str] | None = None):
    return client.post(
        "/api/v1/trips", content=body, headers={**tenant.auth("vehicle"), **(headers or MULTIPART)}
    )


def _problem(r) -> tuple[int, str, str]:
    assert r.headers["content-type"] == "application/problem+json", r.text
    body = r.json()
    return body["status"], body["code"], body["detail"]


# (body, headers) -> the answer Starlette's form parser gave (recorded before the app read multipart itself)
BAD_BODIES = {
    "no boundary": (
        lambda data: multipart_body("t.csv", data),
        {"Content-Type": "multipart/form-data"},
        (400, "bad-request", "Missing boundary in multipart."),
    ),
    "another boundary": (
        lambda data: multipart_body("t.csv", data),
        {"Content-Type": "multipart/form-data; boundary=zzz"},
        (400, "bad-request", "Invalid multipart data."),
    ),
    "not multipart": (
        lambda data: b"hello world",
        MULTIPART,
        (400, "bad-request", "Invalid multipart data."),
    ),
    "two files": (
        lambda data: multipart_body("t.csv", data)[: -len(END)] + multipart_body("u.csv", data),
        MULTIPART,
        (400, "bad-request", "Too many files. Maximum number of files is 1."),
    ),
    "a part without a name": (
        lambda data: (
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; filename="a.csv"\r\n\r\n'.encode()
            + data
            + b"\r\n"
            + END
        ),
        MULTIPART,
        (400, "bad-request", 'The Content-Disposition header field "name" must be provided.'),
    ),
    "21 fields": (
        lambda data: multipart_body("t.csv", data, {f"f{i}": "x" for i in range(21)}),
        MULTIPART,
        (400, "bad-request", "Too many fields. Maximum number of fields is 20."),
    ),
    "a field over 1 MiB": (
        lambda data: multipart_body("t.csv", data, {"driver_id": "x" * (1024 * 1024 + 1)}),
        MULTIPART,
        (400, "bad-request", "Part exceeded maximum size of 1024KB."),
    ),
    "the file part cut off": (
        lambda data: multipart_body("t.csv", data)[:-40],
        MULTIPART,
        (422, "missing-file", "A multipart upload needs the file in the form field 'file'."),
    ),
    "another content type": (
        lambda data: multipart_body("t.csv", data),
        {"Content-Type": f"multipart/form-datax; boundary={BOUNDARY}"},
        (422, "missing-file", "A multipart upload needs the file in the form field 'file'."),
    ),
    "the file in another field": (
        lambda data: multipart_body("t.csv", data).replace(b'name="file"', b'name="upload"'),
        MULTIPART,
        (422, "missing-file", "A multipart upload needs the file in the form field 'file'."),
    ),
    "a text field named file": (
        lambda data: (
            multipart_body("t.csv", data)[: -len(END)]
            + f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"\r\n\r\nabc\r\n'.encode()
            + END
        ),
        MULTIPART,
        (422, "missing-file", "A multipart upload needs the file in the form field 'file'."),
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_BODIES))
def test_a_bad_multipart_body_gets_the_form_parsers_answer_and_stores_nothing(
    client, tenant, settings, session_factory, case
) -> None:
    make, headers, expected = BAD_BODIES[case]
    r = _post(client, tenant, make(canonical_csv()), headers)
    assert r.status_code == expected[0], r.text
    assert _problem(r) == expected
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_the_stored_blob_is_the_file_part_byte_for_byte_and_the_last_field_counts(
    client, tenant, settings, session_factory
) -> None:
    data = canonical_csv(n=3000).replace(b"\n", b"\r\n")  # CRLF lines: only the delimiter ends the part
    body = multipart_body("trip.csv", data, {"driver_id": "999999", "started_at": "not a date"})
    body = body[: -len(END)]
    body += f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="driver_id"\r\n\r\n{tenant.driver_id}\r\n'.encode()
    body += f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="started_at"\r\n\r\n'.encode()
    body += b"2026-03-06T07:14:35+01:00\r\n" + END
    r = _post(client, tenant, body)
    assert r.status_code == 202, r.text
    sha = hashlib.sha256(data).hexdigest()
    assert (settings.data_dir / "blobs" / sha[:2] / sha[2:]).read_bytes() == data
    with session_factory() as session:
        trip = session.get(Trip, r.json()["id"])
        assert (trip.blob_sha256, trip.size_bytes, trip.filename) == (sha, len(data), "trip.csv")
        assert (
            trip.driver_id == tenant.driver_id
        )  # the last driver_id, not the first (999999: no such driver)
        assert trip.started_at.isoformat().startswith("2026-03-06T06:14:35")


def test_a_latin1_form_decodes_the_file_name_with_its_charset(client, tenant, session_factory) -> None:
    body = multipart_body("x.csv", canonical_csv()).replace(
        b'filename="x.csv"', 'filename="tr\xe9s.csv"'.encode("latin-1")
    )
    r = _post(
        client, tenant, body, {"Content-Type": f"multipart/form-data; charset=latin-1; boundary={BOUNDARY}"}
    )
    assert r.status_code == 202, r.text
    with session_factory() as session:
        assert session.scalars(select(Trip.filename)).all() == ["tr\xe9s.csv"]


def test_a_file_streamed_in_small_chunks_is_stored_whole(client, tenant, settings) -> None:
    class Body:
        def __init__(self, body: bytes) -> None:
            self.body = body

        async def __aiter__(self):
            for start in range(0, len(self.body), 777):  # pieces that split the delimiter and the CRLFs
                yield self.body[start : start + 777]

    data = canonical_csv(n=5000, seed=3)
    r = _post_streamed(client, tenant, Body(multipart_body("trip.csv", data)))
    assert r.status_code == 202, r.text
    sha = hashlib.sha256(data).hexdigest()
    assert (settings.data_dir / "blobs" / sha[:2] / sha[2:]).read_bytes() == data
