"""Optional API-key authentication and CORS, both off by default (``install_security(app, settings)``).

API key (``DIFFREG_API_KEY``): when set, every request needs ``Authorization: Bearer <key>`` or
``X-API-Key: <key>``, except the probes in :data:`OPEN_PATHS` (``/healthz``, ``/readyz``: kubelets and
load balancers do not send credentials) and CORS preflights (``OPTIONS`` with
``Access-Control-Request-Method``: browsers never attach credentials to them).  A missing or wrong key gets
401 ``application/problem+json`` with ``WWW-Authenticate: Bearer``.  The comparison is constant-time
(``hmac.compare_digest`` over SHA-256 digests, so neither the content nor the length of the key leaks through
timing).  With a key set, ``/openapi.json``, ``/docs``, ``/metrics`` (Prometheus: ``authorization:
credentials``) and the viewer need it too.

CORS (``DIFFREG_CORS_ORIGINS``, a JSON list such as ``'["https://app.example"]'``): Starlette's
``CORSMiddleware`` for exactly those origins, only when the list is non-empty.  It wraps the key check, so
preflights are answered and 401s carry the CORS headers a browser needs to read them.

Both are plain ASGI middleware placed inside the request-id middleware of ``service.main``: a 401 carries the
request's ``X-Request-ID`` and is counted in ``diffreg_requests_total`` like any other answer.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import re
import uuid
from typing import Any, Awaitable, Callable, Iterable

from starlette.datastructures import Headers

log = logging.getLogger("diffreg")

# probes, and the viewer's page and static files (they hold no data; the page asks for the key and sends it
# with its API calls, a browser cannot send a header when it opens a page)
OPEN_PATHS: frozenset[str] = frozenset({"/healthz", "/readyz", "/"})
OPEN_PREFIXES: tuple[str, ...] = ("/static/",)
PROBLEM = "application/problem+json"
_RID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def _digest(value: str) -> bytes:
    return hashlib.sha256(value.encode("utf-8", "surrogateescape")).digest()


def presented_key(headers: Headers) -> str | None:
    """The key a request presents: ``Authorization: Bearer <key>`` first, then ``X-API-Key``; None if neither."""
    auth = headers.get("authorization")
    if auth:
        scheme, _, token = auth.strip().partition(" ")
        if scheme.lower() == "bearer" and token.strip():
            return token.strip()
    key = headers.get("x-api-key")
    return key.strip() if key and key.strip() else None


def key_matches(given: str | None, expected: str) -> bool:
    """Constant-time comparison (fixed-length digests, so the key's length does not leak either)."""
    return hmac.compare_digest(_digest(given if given is not None else ""), _digest(expected)) and given is not None


class ApiKeyMiddleware:
    """Refuse requests without the right key (401 problem+json), except ``open_paths`` and CORS preflights."""

    def __init__(self, app: ASGIApp, api_key: str, open_paths: Iterable[str] = OPEN_PATHS) -> None:
        if not api_key:
            raise ValueError("ApiKeyMiddleware needs a non-empty key")
        self.app, self._key, self.open_paths = app, api_key, frozenset(open_paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] not in ("http", "websocket") or path in self.open_paths or path.startswith(OPEN_PREFIXES):
            await self.app(scope, receive, send)          # lifespan, probes
            return
        headers = Headers(scope=scope)
        if scope["type"] == "websocket":                  # none today; fail closed if one is added
            if key_matches(presented_key(headers), self._key):
                await self.app(scope, receive, send)
            else:
                await send({"type": "websocket.close", "code": 1008})
            return
        if scope.get("method") == "OPTIONS" and "access-control-request-method" in headers:
            await self.app(scope, receive, send)      # a preflight; CORSMiddleware (outside) answers it
            return
        given = presented_key(headers)
        if key_matches(given, self._key):
            await self.app(scope, receive, send)
            return
        detail = ("missing API key: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'" if given is None
                  else "invalid API key")
        await _unauthorized(scope, send, detail)


async def _unauthorized(scope: Scope, send: Send, detail: str) -> None:
    state = scope.get("state") or {}
    rid = state.get("request_id") if isinstance(state, dict) else None
    if not rid:
        given = Headers(scope=scope).get("x-request-id", "")
        rid = given if _RID.match(given) else uuid.uuid4().hex
    body = json.dumps({"type": "https://diffreg.dev/problems/unauthorized", "title": "Unauthorized", "status": 401,
                       "detail": detail, "request_id": rid, "instance": scope.get("path", "")}).encode()
    await send({"type": "http.response.start", "status": 401, "headers": [
        (b"content-type", PROBLEM.encode()), (b"content-length", str(len(body)).encode()),
        (b"www-authenticate", b'Bearer realm="diffreg"'), (b"x-request-id", rid.encode())]})
    await send({"type": "http.response.body", "body": body})


def install_security(app: Any, settings: Any) -> None:
    """Add the API-key check when ``settings.api_key`` is set and CORS when ``settings.cors_origins`` is
    non-empty; with the defaults this adds nothing.  Call before the app's own ``@app.middleware`` functions
    so that they stay outermost (Starlette: the last middleware added runs first)."""
    api_key = getattr(settings, "api_key", None)
    origins = list(getattr(settings, "cors_origins", None) or [])
    if api_key is not None and not api_key.strip():
        log.warning("DIFFREG_API_KEY is set but empty: API-key authentication stays off")
    if api_key and api_key.strip():
        app.add_middleware(ApiKeyMiddleware, api_key=api_key.strip())
    if origins:
        from starlette.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST", "DELETE", "OPTIONS"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type", "X-Request-ID"],
                           expose_headers=["X-Request-ID", "Location", "Retry-After", "X-Upstream"], max_age=600)
