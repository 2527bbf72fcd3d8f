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
