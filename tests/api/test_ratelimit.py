"""Rate limiters: the in-memory sliding window on a fake clock, the Redis one shared by several
limiters (processes) and apps, its key naming and TTL, and its fail-open behaviour without Redis.

Tests that need a Redis server use ``ECOLEAF_TEST_REDIS_URL`` (set by .ci/run), each under its own
key prefix, deleted afterwards; without it they skip on a developer machine.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Iterator

import pytest
import redis
from pydantic import ValidationError

from app.api.ratelimit import RateLimiter, RedisRateLimiter, make_rate_limiter, redis_key
from app.config import Settings
from app.main import create_app
from tests.conftest import TestClient, skip_unless_ci

REDIS_ENV = "ECOLEAF_TEST_REDIS_URL"


class FakeClock:
    def __init__(self, now_s: float = 0.0) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def _closed_port_url() -> str:
    with socket.socket() as sock:  # a port nothing listens on once the socket is closed
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f"redis://127.0.0.1:{port}/0"


# --- in memory -----------------------------------------------------------------------------------


def test_memory_window_allows_n_then_waits_until_the_oldest_leaves() -> None:
    clock = FakeClock()
    limiter = RateLimiter(3, clock=clock)
    for t_s in (0.0, 10.0, 20.0):
        clock.now_s = t_s
        assert limiter.check(("token", 1)) is None
    clock.now_s = 30.0
    assert limiter.check(("token", 1)) == 30.0  # the request at 0 s leaves at 60 s
    clock.now_s = 59.5
    assert limiter.check(("token", 1)) == 1.0  # rounded up to whole seconds, never 0
    clock.now_s = 60.0  # refused requests were not recorded: the window slides past 0 s only
    assert limiter.check(("token", 1)) is None
    assert limiter.check(("token", 1)) == 10.0  # now the request at 10 s is the oldest
    clock.now_s = 70.0
    assert limiter.check(("token", 1)) is None
    clock.now_s = 200.0  # a whole idle minute empties the window
    assert [limiter.check(("token", 1)) for _ in range(4)] == [None, None, None, 60.0]


def test_memory_keys_are_independent_and_zero_disables() -> None:
    clock = FakeClock()
    limiter = RateLimiter(1, clock=clock)
    assert limiter.check(("token", 1)) is None
    assert limiter.check(("token", 1)) == 60.0
    assert limiter.check(("token", 2)) is None
    assert limiter.check(("failed-auth", "testclient")) is None
    off = RateLimiter(0, clock=clock)
    assert all(off.check(("token", 1)) is None for _ in range(1000))
    with pytest.raises(ValueError, match="per_minute must be >= 0, got -1"):
        RateLimiter(-1)


# --- key naming and the factory --------------------------------------------------------------------


def test_redis_key_is_deterministic_and_unambiguous() -> None:
    assert redis_key(("token", 12)) == 'ecoleaf:rl:["token",12]'
    assert redis_key(("failed-auth", "::1")) == 'ecoleaf:rl:["failed-auth","::1"]'
    assert redis_key(("token", 12), "p:") == 'p:["token",12]'
    assert redis_key(("a:b", "c")) != redis_key(("a", "b:c"))
    assert redis_key(("token", 12)) != redis_key(("token", "12"))
    with pytest.raises(ValueError, match="key must be"):
        redis_key(("token", object()))


def test_make_rate_limiter_follows_the_backend_setting(monkeypatch) -> None:
    memory = make_rate_limiter(Settings(_env_file=None, rate_limit_per_minute=7))
    assert type(memory) is RateLimiter and memory.per_minute == 7
    monkeypatch.setenv("ECOLEAF_RATE_LIMIT_BACKEND", "redis")
    monkeypatch.setenv("ECOLEAF_REDIS_URL", "redis://127.0.0.1:6390/3")
    shared = make_rate_limiter(Settings(_env_file=None, rate_limit_per_minute=9))
    try:  # made without connecting: the server need not be up at start-up
        assert type(shared) is RedisRateLimiter and shared.per_minute == 9
        kwargs = shared.client.connection_pool.connection_kwargs
        assert (kwargs["host"], kwargs["port"], kwargs["db"]) == ("127.0.0.1", 6390, 3)
        assert shared.prefix == "ecoleaf:rl:"
    finally:
        shared.close()
    monkeypatch.setenv("ECOLEAF_RATE_LIMIT_BACKEND", "memcached")
    with pytest.raises(ValidationError, match="rate_limit_backend"):
        Settings(_env_file=None)


# --- Redis unreachable: fail open -------------------------------------------------------------------


class CountingRedis(redis.Redis):
    """A Redis client that counts the scripts it sends (to see when the limiter asks the server)."""

    sent = 0

    def evalsha(self, *args, **kwargs):
        self.sent += 1
        return super().evalsha(*args, **kwargs)


def test_redis_unreachable_fails_open_with_one_warning_a_minute(caplog) -> None:
    clock = FakeClock(1000.0)
    client = CountingRedis.from_url(_closed_port_url(), socket_connect_timeout=0.5, socket_timeout=0.5)
    limiter = RedisRateLimiter(1, client, retry_after_failure_s=5.0, clock=clock)
    caplog.set_level(logging.WARNING, logger="app.api.ratelimit")
    try:
        assert limiter.check(("token", 1)) is None and limiter.check(("token", 1)) is None
        assert client.sent >= 1
        sent_at_failure = client.sent
        clock.now_s = 1004.9  # inside the back-off: allowed without asking Redis
        assert [limiter.check(("token", 1)) for _ in range(3)] == [None] * 3
        assert client.sent == sent_at_failure
        clock.now_s = 1005.1  # back-off over: asked again, fails again, but warned less than 60 s ago
        assert limiter.check(("token", 1)) is None
        assert client.sent > sent_at_failure
        warnings = [r for r in caplog.records if r.name == "app.api.ratelimit"]
        assert len(warnings) == 1 and warnings[0].levelno == logging.WARNING
        assert "Redis unreachable" in warnings[0].getMessage()
        assert "(1 since the last warning)" in warnings[0].getMessage()
        clock.now_s = 1061.0
        assert limiter.check(("token", 1)) is None
        warnings = [r for r in caplog.records if r.name == "app.api.ratelimit"]
        assert len(warnings) == 2 and "(6 since the last warning)" in warnings[1].getMessage()
    finally:
        limiter.close()


# --- a real Redis server ------------------------------------------------------------------------------


@pytest.fixture
def redis_url() -> str:
    url = os.environ.get(REDIS_ENV)
    if not url:
        pytest.skip(f"{REDIS_ENV} unset: no Redis server for the shared rate limit")
    try:
        with redis.Redis.from_url(url, socket_connect_timeout=2) as client:
            client.ping()
    except redis.RedisError:
        skip_unless_ci(f"{REDIS_ENV} unreachable")
    return url


@pytest.fixture
def prefix(redis_url: str) -> Iterator[str]:
    """A key prefix of this test's own; its keys are deleted afterwards."""
    name = f"ecoleaf:rl-test:{uuid.uuid4().hex}:"
    yield name
    with redis.Redis.from_url(redis_url) as client:
        for key in client.scan_iter(match=f"{name}*"):
            client.delete(key)


@pytest.fixture
def make_limiter(redis_url: str, prefix: str) -> Iterator:
    made: list[RedisRateLimiter] = []

    def make(per_minute: int) -> RedisRateLimiter:
        made.append(RedisRateLimiter.from_url(per_minute, redis_url, prefix=prefix))
        return made[-1]

    yield make
    for limiter in made:
        limiter.close()


def test_two_redis_limiters_share_one_budget(make_limiter) -> None:
    first, second = make_limiter(5), make_limiter(5)  # two "processes"
    results = [(first if i % 2 else second).check(("token", 1)) for i in range(5)]
    assert results == [None] * 5
    for limiter in (first, second):
        wait_s = limiter.check(("token", 1))
        assert wait_s is not None and 59.0 <= wait_s <= 60.0
    assert first.check(("token", 2)) is None  # another key has its own budget
    assert first.client.zcard(first.redis_key(("token", 1))) == 5  # refused requests are not recorded


def test_redis_budget_is_exact_under_concurrent_processes(make_limiter) -> None:
    limiters = [make_limiter(25) for _ in range(2)]
    allowed: list[bool] = []
    lock = threading.Lock()

    def hammer(limiter: RedisRateLimiter) -> None:
        for _ in range(10):
            ok = limiter.check(("token", 7)) is None
            with lock:
                allowed.append(ok)

    threads = [threading.Thread(target=hammer, args=(limiters[i % 2],)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(allowed) == 80 and sum(allowed) == 25


def test_redis_keys_expire_and_the_window_runs_on_server_time(make_limiter) -> None:
    limiter = make_limiter(2)
    name = limiter.redis_key(("token", 3))
    assert limiter.check(("token", 3)) is None
    assert 58 <= limiter.client.ttl(name) <= 60  # an idle key vanishes after one window
    limiter.client.delete(name)
    seconds, micros = limiter.client.time()
    now_us = seconds * 1_000_000 + micros
    # one request 61 s ago (out of the window) and one 50 s ago (in it), stamped on the server's clock
    limiter.client.zadd(name, {"old": now_us - 61_000_000, "recent": now_us - 50_000_000})
    assert limiter.check(("token", 3)) is None  # the old one was trimmed: one in the window
    assert limiter.client.zrange(name, 0, -1)[0] == b"recent"
    assert limiter.client.zcard(name) == 2
    assert limiter.check(("token", 3)) == 10.0  # ceil(60 - 50.0x): "recent" leaves in 10 s
    assert 58 <= limiter.client.ttl(name) <= 60


class FlakyRedis(redis.Redis):
    """A client to a live server that fails like an unreachable one while ``down`` is set."""

    down = False

    def evalsha(self, *args, **kwargs):
        if self.down:
            raise redis.ConnectionError("simulated outage")
        return super().evalsha(*args, **kwargs)


def test_redis_outage_allows_unchecked_then_counts_again(redis_url, prefix, caplog) -> None:
    clock = FakeClock(0.0)
    client = FlakyRedis.from_url(redis_url)
    limiter = RedisRateLimiter(2, client, prefix=prefix, retry_after_failure_s=5.0, clock=clock)
    caplog.set_level(logging.INFO, logger="app.api.ratelimit")
    try:
        assert [limiter.check(("token", 1)) for _ in range(2)] == [None, None]
        client.down = True
        assert [limiter.check(("token", 1)) for _ in range(3)] == [None] * 3  # over budget, unchecked
        client.down = False
        clock.now_s = 4.9  # Redis is back, but the back-off still skips it
        assert limiter.check(("token", 1)) is None
        clock.now_s = 5.1
        wait_s = limiter.check(("token", 1))
        assert wait_s is not None and 59.0 <= wait_s <= 60.0  # the two counted before still count
        assert client.zcard(limiter.redis_key(("token", 1))) == 2
        logged = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "app.api.ratelimit"]
        assert len(logged) == 2
        assert logged[0][0] == logging.WARNING and "ConnectionError: simulated outage" in logged[0][1]
        assert logged[1] == (
            logging.INFO,
            "Rate limiter: Redis answers again after 4 requests allowed unchecked",
        )
    finally:
        limiter.close()


def test_two_apps_share_the_per_token_budget(settings, tenant, redis_url, prefix) -> None:
    shared = settings.model_copy(
        update={"rate_limit_per_minute": 3, "rate_limit_backend": "redis", "redis_url": redis_url}
    )
    with TestClient(create_app(shared)) as one, TestClient(create_app(shared)) as two:
        for client in (one, two):
            assert isinstance(client.app.state.rate_limiter, RedisRateLimiter)
            client.app.state.rate_limiter.prefix = prefix  # this test's own keys
        viewer = tenant.auth("viewer")
        assert [one.get("/api/v1/me", headers=viewer).status_code for _ in range(2)] == [200, 200]
        assert two.get("/api/v1/me", headers=viewer).status_code == 200
        r = two.get("/api/v1/me", headers=viewer)
        assert r.status_code == 429 and r.headers["content-type"] == "application/problem+json"
        assert r.json()["code"] == "rate-limited" and 59 <= int(r.headers["retry-after"]) <= 60
        assert one.get("/api/v1/me", headers=viewer).status_code == 429
        assert two.get("/api/v1/me", headers=tenant.auth("admin")).status_code == 200
    for client in (one, two):
        client.app.state.rate_limiter.close()
