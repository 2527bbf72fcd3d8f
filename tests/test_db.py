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
