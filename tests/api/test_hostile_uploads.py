"""Hostile uploads (issue 14, bad input): each refused with a clear problem+json, quickly, in bounded memory, and
nothing stored; or, for files a user would expect to read (UTF-16, Latin-1), read.

The size limits of an ordinary upload (413 over the body or inflated size, a corrupt gzip) are in
tests/api/test_bad_input.py; here the app runs with its default limits (200 MiB body, 1 GiB inflated), as a
new user meets it. Memory is measured while the request runs, in this process (the TestClient runs the app in
a thread here): the peak of the resident set over its level before the request (sampled every 2 ms), and
tracemalloc's peak of Python allocations.
"""

from __future__ import annotations

import gzip
import json
import threading
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.api.helpers import counts

pytestmark = pytest.mark.timeout(180)

MIB = 1024 * 1024
NOTHING = {"trips": 0, "jobs": 0, "blobs": 0, "traces": 0}
PAGE = 4096


def _rss() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * PAGE


@dataclass
class Measured:
    response: object
    seconds: float
    rss_peak_bytes: int  # over the resident set before the request
    py_peak_bytes: int  # tracemalloc's peak during the request


def measure(send) -> Measured:
    """Run ``send()`` while sampling this process's resident set; return the response and the peaks."""
    base = _rss()
    peak = [base]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], _rss())
            time.sleep(0.002)

    sampler = threading.Thread(target=sample, daemon=True)
    tracemalloc.start()
    tracemalloc.reset_peak()
    sampler.start()
    t0 = time.perf_counter()
    try:
        response = send()
    finally:
        seconds = time.perf_counter() - t0
        done.set()
        sampler.join()
        _, py_peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return Measured(response, seconds, max(peak[0], _rss()) - base, py_peak)


def _post(client, tenant, name: str, data: bytes, **kw):
    return client.post("/api/v1/trips", files={"file": (name, data)}, headers=tenant.auth("vehicle"), **kw)


def _problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert (body["status"], body["code"]) == (status, code)
    assert body["detail"] and body["type"] == f"urn:ecoleaf:problem:{code}"
    return body


def _report(name: str, m: Measured) -> None:
    print(
        f"\nHOSTILE {name}: {m.response.status_code} in {m.seconds:.2f} s, "
        f"RSS +{m.rss_peak_bytes / MIB:.1f} MiB, Python peak {m.py_peak_bytes / MIB:.1f} MiB"
    )


def zero_time_csv(total_bytes: int) -> bytes:
    """A CSV whose time column is all zeros (every row ``0,10``), about ``total_bytes`` long."""
    row = b"0,10\n"
    return b"t_s,speed_kmh\n" + row * (total_bytes // len(row))


@pytest.fixture(scope="module")
def bomb() -> bytes:
    """The issue's upload: a gzip of ~200 MB of a CSV whose time column is all zeros (about 200 KB packed)."""
    packed = gzip.compress(zero_time_csv(200 * MIB), compresslevel=9)
    assert len(packed) < 400_000
    return packed


def test_decompression_bomb_is_refused_before_it_is_inflated(client, tenant, settings, session_factory, bomb):
    m = measure(lambda: _post(client, tenant, "trip.csv.gz", bomb))
    _report("gzip bomb 200 MB", m)
    body = _problem(m.response, 413, "payload-too-large")
    assert "ratio" in body["detail"] and body["filename"] == "trip.csv.gz"
    assert body["limit_bytes"] < 200 * MIB  # the ratio's limit, far below the 200 MB it inflates to
    assert m.seconds < 10
    assert m.rss_peak_bytes < 150 * MIB and m.py_peak_bytes < 100 * MIB
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_decompression_bomb_as_content_encoding(client, tenant, settings, session_factory, bomb):
    m = measure(
        lambda: client.post(
            "/api/v1/trips?filename=trip.csv",
            content=bomb,
            headers={**tenant.auth("vehicle"), "Content-Encoding": "gzip"},
        )
    )
    _report("gzip bomb as Content-Encoding", m)
    _problem(m.response, 413, "payload-too-large")
    assert m.seconds < 10 and m.rss_peak_bytes < 150 * MIB
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_a_time_axis_that_does_not_advance_is_not_a_trip(client, tenant, settings, session_factory):
    """Within the ratio limit (a 4 MB zero-time CSV packed to ~40 KB would pass it at once as plain text),
    the trace's rule refuses it: every sample at t = 0."""
    m = measure(lambda: _post(client, tenant, "trip.csv", zero_time_csv(4 * MIB)))
    _report("zero time axis 4 MB", m)
    body = _problem(m.response, 422, "time-does-not-advance")
    assert body["location"].startswith("trip.csv line")
    assert m.seconds < 30  # (11 s seen on the shared 2-core machine under load, 2 s idle)
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_a_million_columns(client, tenant, settings, session_factory):
    header = ",".join(f"c{i}" for i in range(1_000_000)).encode()
    data = b"t_s,speed_kmh," + header + b"\n" + b"0,10," + b"1," * 999_999 + b"1\n"
    m = measure(lambda: _post(client, tenant, "wide.csv", data))
    _report("CSV with 1e6 columns", m)
    body = _problem(m.response, 422, "too-many-columns")
    assert body["location"] == "wide.csv line 1" and "1000002 columns" in body["detail"]
    assert m.seconds < 10 and m.rss_peak_bytes < 200 * MIB
    assert counts(session_factory, settings.data_dir) == NOTHING


@pytest.mark.parametrize("where", ["header", "row"])
def test_a_20_mb_single_line(client, tenant, settings, session_factory, where):
    line = b"x" * (20 * MIB)
    data = line if where == "header" else b"t_s,speed_kmh\n0," + line + b"\n0.1,10\n"
    m = measure(lambda: _post(client, tenant, "long.csv", data))
    _report(f"20 MB single line ({where})", m)
    body = _problem(m.response, 422, "line-too-long")
    assert body["location"] == ("long.csv line 1" if where == "header" else "long.csv line 2")
    assert body["filename"] == "long.csv" and len(body["detail"]) < 200  # the line is not echoed back
    assert m.seconds < 10 and m.rss_peak_bytes < 200 * MIB
    assert counts(session_factory, settings.data_dir) == NOTHING


def test_deeply_nested_json(client, tenant, settings, session_factory):
    depth = 100_000
    line = b'{"t_s": 0, "speed_kmh": ' + b"[" * depth + b"1" + b"]" * depth + b"}\n"
    data = line + b'{"t_s": 0.1, "speed_kmh": 10}\n'
    m = measure(lambda: _post(client, tenant, "deep.ndjson", data))
    _report("NDJSON nested 1e5 deep", m)
    assert 400 <= m.response.status_code < 500, m.response.text[:300]
    assert m.response.headers["content-type"] == "application/problem+json"
    assert m.response.json()["filename"] == "deep.ndjson"
    assert m.seconds < 10 and m.rss_peak_bytes < 200 * MIB
    assert counts(session_factory, settings.data_dir) == NOTHING


def _table(n: int = 300, temp_header: str = "coolant_c") -> str:
    rows = [f"t_s,speed_kmh,{temp_header}"] + [f"{i / 10:.1f},{40 + i % 7},{85 + i % 3}" for i in range(n)]
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-be-bom", "utf-8-sig"])
def test_unicode_encodings_with_a_bom_are_read(client, tenant, encoding):
    text = _table()
    if encoding == "utf-16-be-bom":
        data = b"\xfe\xff" + text.encode("utf-16-be")
    else:
        data = text.encode(encoding)
    r = _post(client, tenant, "trip.csv", data)
    assert r.status_code == 202, r.text
    trip = client.get(f"/api/v1/trips/{r.json()['id']}", headers=tenant.auth("admin")).json()
    assert trip["duration_s"] == pytest.approx(29.9, abs=0.2)


def test_latin1_csv_with_a_degree_sign_is_read(client, tenant):
    """A logger on a Windows PC writes its headers in Latin-1 / cp1252: ``Temp (°C)`` is byte 0xB0."""
    data = _table(temp_header="Temp (°C)").encode("latin-1")
    assert b"\xb0" in data
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    r = _post(client, tenant, "trip.csv", data)
    assert r.status_code == 202, r.text
    trip = client.get(f"/api/v1/trips/{r.json()['id']}", headers=tenant.auth("admin")).json()
    assert trip["duration_s"] == pytest.approx(29.9, abs=0.2)


@pytest.mark.parametrize(
    ("sent", "stored"),
    [
        ("../../../../etc/passwd.csv", "passwd.csv"),
        ("..\\..\\windows\\system32\\trip.csv", "trip.csv"),
        ("/abs/path/trip.csv", "trip.csv"),
        ("C:\\Users\\ann\\trip.csv", "trip.csv"),
        ("tr\x00ip.csv", "tr%00ip.csv"),  # the multipart parser's escape: a name, never a path
    ],
    ids=["dotdot", "backslashes", "absolute", "drive", "nul"],
)
def test_path_names_in_multipart_filenames(client, tenant, settings, sent, stored):
    from tests.api.helpers import canonical_csv

    before = {p for p in Path(settings.data_dir).parent.rglob("*")}
    r = _post(client, tenant, sent, canonical_csv(seed=len(sent)))
    assert r.status_code == 202, r.text
    trip = client.get(f"/api/v1/trips/{r.json()['id']}", headers=tenant.auth("admin")).json()
    assert trip["filename"] == stored
    created = {p for p in Path(settings.data_dir).parent.rglob("*")} - before
    data_dir = Path(settings.data_dir).resolve()
    assert created and all(p.resolve().is_relative_to(data_dir) for p in created)
    assert not any(stored in p.name or "passwd" in p.name for p in created)  # the name is never a path


def test_a_filename_too_long_or_only_dots(client, tenant, settings, session_factory):
    from tests.api.helpers import canonical_csv

    r = _post(client, tenant, "a" * 400 + ".csv", canonical_csv(seed=99))
    assert r.status_code == 202, r.text
    trip = client.get(f"/api/v1/trips/{r.json()['id']}", headers=tenant.auth("admin")).json()
    assert trip["filename"] == "a" * 255  # the column's width (PostgreSQL would refuse more)
    huge = _post(client, tenant, "a" * 20_000 + ".csv", canonical_csv(seed=97))  # past the part-header limit
    _problem(huge, 400, "bad-request")
    assert counts(session_factory, settings.data_dir)["trips"] == 1
    for name in ("..", "../", "."):
        body = _problem(_post(client, tenant, name, canonical_csv(seed=98)), 422, "missing-filename")
        assert json.dumps(body)
