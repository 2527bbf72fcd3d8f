"""Transaction hooks: file clean-up and job dispatch fire only for the way the transaction really ended."""

from __future__ import annotations

from app.db import after_commit, after_rollback, make_engine, make_session_factory


def test_commit_and_rollback_callbacks_cancel_each_other() -> None:
    engine = make_engine("sqlite://")
    session = make_session_factory(engine)()
    calls: list[str] = []
    after_commit(session, lambda: calls.append("commit-1"))
    after_rollback(session, lambda: calls.append("rollback-1"))
    session.begin()
    session.commit()
    session.begin()
    session.rollback()  # rollback-1 was cancelled by the commit
    after_rollback(session, lambda: calls.append("rollback-2"))
    after_commit(session, lambda: calls.append("commit-2"))
    session.begin()
    session.rollback()
    session.begin()
    session.commit()  # commit-2 was cancelled by the rollback
    session.close()
    engine.dispose()
    assert calls == ["commit-1", "rollback-2"]


def test_a_savepoint_that_opens_the_transaction_is_rolled_back_with_it(database_url) -> None:
    """pysqlite used to commit a SAVEPOINT that started the transaction; the outer rollback must undo it."""
    from sqlalchemy import func, select

    from app.db import make_engine, make_session_factory
    from app.models import Fleet

    engine = make_engine(database_url)
    try:
        session = make_session_factory(engine)()
        with session.begin_nested():
            session.add(Fleet(name="savepoint fleet"))
        session.rollback()
        session.close()
        with make_session_factory(engine)() as check:
            assert check.scalar(select(func.count()).select_from(Fleet)) == 0
    finally:
        engine.dispose()


def test_json_columns_read_back_what_was_written(database_url, monkeypatch) -> None:
    """JSON columns are parsed with orjson; the NaN and Infinity ``json.dumps`` writes (on SQLite), which only
    the standard library reads, still come back; both databases go through the same parser."""
    import math

    import app.db
    from app.db import json_loads
    from app.models import Fleet, Trip, Vehicle

    assert json_loads('{"a": [1, 2.5, null, "é"]}') == {"a": [1, 2.5, None, "é"]}
    assert json_loads(b"[1e-310, 0.1]") == [1e-310, 0.1]
    assert math.isnan(json_loads("[NaN]")[0]) and json_loads("[Infinity]") == [math.inf]
    assert json_loads("[9223372036854775807, -9223372036854775808]") == [2**63 - 1, -(2**63)]  # exact ints

    calls = []
    monkeypatch.setattr(app.db, "json_loads", lambda text: calls.append(text) or json_loads(text))
    engine = make_engine(database_url)
    try:
        session = make_session_factory(engine)()
        fleet = Fleet(name="json fleet")
        session.add(fleet)
        session.flush()
        car = Vehicle(fleet_id=fleet.id, name="json car", profile="diesel_mpv")
        session.add(car)
        session.flush()
        problems = ["speed: 3 gaps", "rpm in ‰ – repaired", "x" * 1000]
        trip = Trip(
            fleet_id=fleet.id, vehicle_id=car.id, source_format="csv", filename="j.csv",
            blob_sha256="0" * 64, size_bytes=1, duration_s=1.0, problems=problems,
        )  # fmt: skip
        session.add(trip)
        session.flush()
        session.expire_all()  # read back from the database, in the same transaction
        assert session.get(Trip, trip.id).problems == problems
        assert any("rpm in" in (c if isinstance(c, str) else c.decode()) for c in calls)
        session.rollback()
        session.close()
    finally:
        engine.dispose()


def test_a_savepoint_rolled_back_inside_the_transaction_neither_fires_nor_cancels_its_hooks() -> None:
    """The clean-up of a file written before a savepoint is not run when only the savepoint fails (the
    transaction then commits the row naming that file), and the job dispatch registered before it still runs;
    hooks registered inside the failed savepoint end with it."""
    engine = make_engine("sqlite://")
    session = make_session_factory(engine)()
    calls: list[str] = []
    session.begin()
    after_rollback(session, lambda: calls.append("undo-file"))
    after_commit(session, lambda: calls.append("dispatch"))
    try:
        with session.begin_nested():
            after_rollback(session, lambda: calls.append("undo-inner"))
            after_commit(session, lambda: calls.append("dispatch-inner"))
            raise RuntimeError("a unique constraint, a scoring failure")
    except RuntimeError:
        pass
    with session.begin_nested():  # a savepoint that succeeds: its hooks wait for the outer end
        after_commit(session, lambda: calls.append("dispatch-kept"))
    assert calls == ["undo-inner"]
    session.commit()
    assert calls == ["undo-inner", "dispatch", "dispatch-kept"]
    session.begin()
    after_rollback(session, lambda: calls.append("undo-outer"))
    with session.begin_nested(), session.begin_nested():
        after_rollback(session, lambda: calls.append("undo-deep"))
    session.rollback()  # the whole transaction: hooks of every level fire, once
    session.close()
    engine.dispose()
    assert calls[:3] == ["undo-inner", "dispatch", "dispatch-kept"]
    assert sorted(calls[3:]) == ["undo-deep", "undo-outer"]
