"""Security headers on every response: pages, the JSON API, static files and errors alike.

The Content-Security-Policy allows scripts, styles and fonts from ecoleaf itself only (no inline script or
style, no CDN), images also as ``data:`` URLs (Swagger UI's icons), no framing, and forms that post only
back to ecoleaf. The API documentation at /docs runs under the same policy: its Swagger UI start-up script is
a static file (app/frontend/static/swagger-init.js), not inline. A header a route set itself is kept.

A response to an HTTPS request (the ASGI scheme: behind a TLS proxy, uvicorn takes it from ``X-Forwarded-Proto``
when the proxy is trusted, ``FORWARDED_ALLOW_IPS``) also carries ``Strict-Transport-Security`` for a year, so a
browser that reached ecoleaf over HTTPS once never signs in over plain HTTP again; over HTTP it would be ignored
(RFC 6797 §8.1) and is not sent.
"""

from __future__ import annotations

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "frame-ancestors 'none'; base-uri 'self'; form-action 'self'"
)

SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "X-Frame-Options": "DENY",
}

STRICT_TRANSPORT_SECURITY = "max-age=31536000"
"""HSTS of HTTPS responses: one year, this host only (subdomains may be other services)."""


class SecurityHeadersMiddleware:
    """Pure ASGI middleware adding :data:`SECURITY_HEADERS` to each HTTP response (streaming untouched)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        https = scope.get("scheme") == "https"

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in SECURITY_HEADERS.items():
                    if name not in headers:
                        headers[name] = value
                if https and "Strict-Transport-Security" not in headers:
                    headers["Strict-Transport-Security"] = STRICT_TRANSPORT_SECURITY
            await send(message)

        await self.app(scope, receive, send_with_headers)
