"""The web application: the live page, its static files and the JSON API (read-only).

Routes (``GET`` and ``HEAD`` only; anything else is 405)::

    /                          the page (static HTML; it polls the API every 2 s)
    /static/<name>             the page's script, style sheet and the vendored uPlot
    /api/runs                  [summary, ...] newest first
    /api/runs/<run_id>         summary + "avalanches": [{index, theta_start_deg,
                               start_time, time_s: [...], theta_deg: [[...], ...]}]
    /api/runs/<run_id>/image   the latest frame (the overlay when the estimation
                               publishes one, else the writer's snapshot)

With a token every request must carry it, as ``Authorization: Bearer TOKEN`` or as the
query parameter ``token``; without it the answer is 401.
"""

from __future__ import annotations

import hmac
import importlib.resources
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import parse_qs

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, PlainTextResponse, Response
from starlette.routing import Route

from labctl.serve._runs import RunIndex
from labctl.store import check_run_id

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

STATIC_FILES: dict[str, str] = {
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
    "uPlot.iife.min.js": "text/javascript; charset=utf-8",
    "uPlot.min.css": "text/css; charset=utf-8",
    "uPlot-LICENSE.txt": "text/plain; charset=utf-8",
}
"""The only files under ``/static/``: a fixed list, read from the package."""

_NO_STORE = {"Cache-Control": "no-store"}


def _static(name: str) -> bytes:
    return (importlib.resources.files("labctl.serve") / "static" / name).read_bytes()


class TokenGuard:
    """ASGI middleware: 401 for every request that does not carry ``token``."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app = app
        self.token = token.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and not self._allowed(scope):
            response = PlainTextResponse("401: a token is required", status_code=401)
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)

    def _allowed(self, scope: Scope) -> bool:
        given: list[bytes] = []
        for key, value in scope.get("headers", []):
            if key.lower() == b"authorization" and value[:7].lower() == b"bearer ":
                given.append(value[7:].strip())
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        given.extend(v.encode() for v in query.get("token", []))
        return any(hmac.compare_digest(g, self.token) for g in given)


def build_app(index: RunIndex, token: str | None = None) -> ASGIApp:
    """The application serving ``index``; every request needs ``token`` if one is given."""

    def page(request: Request) -> Response:
        return Response(_static("index.html"), media_type="text/html; charset=utf-8")

    def static(request: Request) -> Response:
        name = str(request.path_params["name"])
        if name not in STATIC_FILES:
            return PlainTextResponse("404: no such file", status_code=404)
        return Response(_static(name), media_type=STATIC_FILES[name])

    def runs(request: Request) -> Response:
        return JSONResponse(index.summaries(), headers=_NO_STORE)

    def run(request: Request) -> Response:
        run_id = _run_id(request)
        doc = None if run_id is None else index.summary(run_id, series=True)
        if doc is None:
            return JSONResponse({"error": "no such run"}, status_code=404)
        return JSONResponse(doc, headers=_NO_STORE)

    def image(request: Request) -> Response:
        run_id = _run_id(request)
        found = None if run_id is None else index.image(run_id)
        if found is None:
            return PlainTextResponse("404: no image yet", status_code=404)
        data, media = found
        return Response(data, media_type=media, headers=_NO_STORE)

    methods = ["GET", "HEAD"]
    app = Starlette(
        routes=[
            Route("/", page, methods=methods),
            Route("/static/{name}", static, methods=methods),
            Route("/api/runs", runs, methods=methods),
            Route("/api/runs/{run_id}", run, methods=methods),
            Route("/api/runs/{run_id}/image", image, methods=methods),
        ]
    )
    return app if token is None else TokenGuard(app, token)


def _run_id(request: Request) -> str | None:
    run_id = str(request.path_params["run_id"])
    try:
        check_run_id(run_id)
    except ValueError:
        return None
    return run_id
