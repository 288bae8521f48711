"""``405 Method Not Allowed`` with the right ``Allow`` header for the API's own routes.

The web client is mounted at ``/`` and answers every path it is asked about; without this,
a method a route does not have (``OPTIONS`` on a ``POST`` route, say) would reach the mount
and be told ``Allow: GET, HEAD``, the mount's methods rather than the route's. The routes
are read from the OpenAPI document, the API's own statement of them.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import orjson
from starlette.routing import compile_path

from services.api.asgi import ASGIApp, HttpMiddleware, Receive, Scope, Send

__all__ = ["MethodNotAllowed"]

_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})


class MethodNotAllowed(HttpMiddleware):
    """Answer a request whose path is a documented operation's but whose method is none of
    that path's, with the documented methods in ``Allow``."""

    def __init__(self, app: ASGIApp, spec: Callable[[], dict[str, Any]]) -> None:
        super().__init__(app)
        self.spec = spec
        self._paths: list[tuple[re.Pattern[str], frozenset[str]]] | None = None

    def _table(self) -> list[tuple[re.Pattern[str], frozenset[str]]]:
        if self._paths is None:
            self._paths = [
                (compile_path(path)[0], frozenset(m.upper() for m in ops if m in _METHODS))
                for path, ops in self.spec().get("paths", {}).items()
            ]
        return self._paths

    async def handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        method = scope["method"]
        allowed: set[str] = set()
        for regex, methods in self._table():
            if regex.match(scope["path"]):
                if method in methods or (method == "HEAD" and "GET" in methods):
                    await self.app(scope, receive, send)
                    return
                allowed.update(methods)
        if not allowed:
            await self.app(scope, receive, send)
            return
        body = orjson.dumps({"detail": "Method Not Allowed"})
        await send(
            {
                "type": "http.response.start",
                "status": 405,
                "headers": [
                    (b"allow", ", ".join(sorted(allowed)).encode()),
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
