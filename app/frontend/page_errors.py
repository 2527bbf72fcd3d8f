"""Errors of a page request shown as a page: a browser asking for a page it may not see gets the same status as
the API would answer (404 for another driver's or fleet's id, 403 for a role without the right), in the shell.

The services raise the same ``app.errors.AppError`` for pages as for the API. :func:`install` puts a handler in
front of the API's problem+json one (app/api/errors.py) for that error class: a GET (or HEAD) outside ``/api/``
from a client that accepts HTML, a page being opened, gets ``templates/error.html`` with the error's status, words
and code; every other request (the API, a form post, a script) is answered by the API's handler, unchanged. Call
it after ``install_error_handlers``.
"""

from __future__ import annotations

from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.responses import Response

from app.errors import AppError
from app.frontend.shell import home_path, peek_login, render, wants_html


def install(app: FastAPI) -> None:
    problem_handler = app.exception_handlers[AppError]

    async def handle(request: Request, exc: Exception) -> Response:
        page_view = request.method in ("GET", "HEAD") and wants_html(request)
        if request.url.path.startswith("/api/") or not page_view or not isinstance(exc, AppError):
            return await problem_handler(request, exc)
        with request.app.state.session_factory() as session:
            login = peek_login(request, session)
            session.commit()  # the session's sliding expiry
        return render(
            request,
            "error.html",
            login,
            status_code=exc.status,
            headers=exc.headers or None,
            title=HTTPStatus(exc.status).phrase,
            status=exc.status,
            heading=HTTPStatus(exc.status).phrase,
            detail=exc.detail,
            code=exc.code,
            home=home_path(login.principal) if login else "/",
        )

    app.add_exception_handler(AppError, handle)
