"""The stream protocol's answers, as the feeder reads them."""

from __future__ import annotations

from datetime import UTC, datetime

import httpx
import pytest

from app.feeder.client import classify, parse_acked, parse_retry_after

pytestmark = pytest.mark.timeout(30)


def _resp(status, body=None, headers=None):
    return httpx.Response(status, json=body, headers=headers)


def test_retry_after_in_seconds_or_as_an_http_date():
    now = datetime(2026, 3, 6, 7, 14, 35, tzinfo=UTC)
    assert parse_retry_after("3") == 3.0
    assert parse_retry_after("Fri, 06 Mar 2026 07:14:45 GMT", now) == 10.0
    assert parse_retry_after("Fri, 06 Mar 2026 07:14:00 GMT", now) == 0.0
    assert parse_retry_after("soon") is None
    assert parse_retry_after(None) is None


def test_acknowledgements_must_be_inclusive_integer_ranges():
    assert parse_acked({"acked": [[1, 5], [7, 7]]}) == [(1, 5), (7, 7)]
    assert parse_acked({"acked": []}) == []
    for bad in ({"acked": [[5, 1]]}, {"acked": [[1]]}, {"acked": [[1.0, 2]]}, {"acked": [[True, 2]]}, {}, []):
        with pytest.raises(ValueError, match="acknowledged range|answer is not"):
            parse_acked(bad)


@pytest.mark.parametrize(
    ("status", "kind"),
    [
        (200, "acked"),
        (400, "refused"),
        (409, "refused"),
        (422, "refused"),
        (413, "too_large"),
        (401, "auth"),
        (403, "auth"),
        (404, "missing"),
        (408, "retry"),
        (429, "retry"),
        (500, "retry"),
        (503, "retry"),
    ],
)
def test_verdicts(status, kind):
    body = {"acked": [[1, 2]]} if status == 200 else {"status": status, "detail": "why"}
    v = classify(_resp(status, body, {"Retry-After": "2"}))
    assert v.kind == kind
    if kind == "retry":
        assert v.retry_after_s == 2.0
    if kind == "refused":
        assert v.problem == body and "why" in v.detail


def test_a_2xx_without_a_readable_acknowledgement_is_retried():
    v = classify(httpx.Response(200, text="ok"))
    assert v.kind == "retry" and "unreadable acknowledgement" in v.detail


def _ws_client(**kw):
    from app.feeder.client import StreamClient

    return StreamClient("http://127.0.0.1:9", "elv_x", **kw)


def test_a_websocket_answer_has_the_verdict_of_the_same_post_answer():
    client = _ws_client(ws="ws")
    assert client.ws_url == "ws://127.0.0.1:9/api/v1/stream/ws"
    assert _ws_client(ws="ws").ws_url.startswith("ws://")
    assert client._classify_message('{"acked":[[1,5],[7,7]]}').acked == [(1, 5), (7, 7)]
    busy = client._classify_message(
        '{"status":503,"code":"database-unavailable","detail":"d","retry_after_s":5}'
    )
    assert (busy.kind, busy.status, busy.retry_after_s) == ("retry", 503, 5.0)
    assert client._classify_message('{"status":409,"code":"seq-conflict","detail":"x"}').kind == "refused"
    assert client._classify_message('{"status":413,"detail":"x"}').kind == "too_large"
    assert client._classify_message('{"status":401,"detail":"revoked"}').kind == "auth"
    assert client._classify_message("not json").kind == "retry"
    from app.feeder.client import StreamClient

    secure = StreamClient("https://ecoleaf.example.com/", "elv_x")
    assert secure.ws_url == "wss://ecoleaf.example.com/api/v1/stream/ws"
    with pytest.raises(ValueError, match="auto, ws or http"):
        _ws_client(ws="carrier-pigeon")


def test_auto_posts_to_a_server_without_the_websocket_endpoint(server):
    """The fake server speaks HTTP only (a GET is 501): ``auto`` sends the batch by POST at once and keeps
    POSTing; ``ws`` insists (a retry verdict)."""
    from app.feeder.client import StreamClient

    auto = StreamClient(server.url, server.token, ws="auto", timeout_s=5.0)
    try:
        header = {"feeder": "f", "session": 1}
        verdict = auto.post(header, ['{"seq":1,"t":1.0,"rpm":800}'])
        assert verdict.kind == "acked" and verdict.acked == [(1, 1)]
        assert not auto.over_websocket
        assert auto.post(header, ['{"seq":2,"t":1.1,"rpm":801}']).acked == [(2, 2)]
    finally:
        auto.close()
    insist = StreamClient(server.url, server.token, ws="ws", timeout_s=5.0)
    try:
        verdict = insist.post({"feeder": "f", "session": 1}, ['{"seq":3,"t":1.2,"rpm":802}'])
        assert (verdict.kind, verdict.status) == ("retry", 501)  # as a POST's 501: sent again later
    finally:
        insist.close()
    assert [s["seq"] for s in server.samples("f")] == [1, 2]
