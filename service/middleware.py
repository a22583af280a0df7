"""Pure ASGI middleware: request ids, structured access logs, metrics hooks, body-size limit."""
from __future__ import annotations

import json
import logging
import time
import uuid
from collections.abc import Callable

from pipeline.errors import LimitExceededError

log = logging.getLogger("sideview.access")


def _problem_bytes(status: int, title: str, detail: str, slug: str) -> bytes:
    return json.dumps(
        {"type": f"/problems/{slug}", "title": title, "status": status, "detail": detail}
    ).encode()


class RequestIdMiddleware:
    """Give every response an ``X-Request-ID`` (the client's, when it sent a sane one) and log it."""

    def __init__(self, app, on_response: Callable[[str, str, int, float], None] | None = None):
        self.app = app
        self.on_response = on_response

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        rid = None
        for k, v in scope.get("headers", ()):
            if k == b"x-request-id":
                cand = v.decode("latin-1")
                if 0 < len(cand) <= 128 and cand.isprintable():
                    rid = cand
                break
        rid = rid or uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        t0 = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                headers = [(k, v) for k, v in message.get("headers", []) if k != b"x-request-id"]
                headers.append((b"x-request-id", rid.encode("latin-1")))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            ms = (time.perf_counter() - t0) * 1e3
            route = scope.get("route")
            path = getattr(route, "path", None) or scope.get("path", "")
            log.info(
                "request",
                extra={"request_id": rid, "method": scope.get("method"), "path": scope.get("path"),
                       "status": status["code"], "duration_ms": round(ms, 2)},
            )
            if self.on_response is not None:
                self.on_response(scope.get("method", ""), path, status["code"], ms / 1e3)


class BodyLimitMiddleware:
    """Refuse bodies over ``max_bytes``: at once from Content-Length, or while streaming."""

    def __init__(self, app, max_bytes: Callable[[], int]):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.max_bytes()
        declared = None
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                try:
                    declared = int(v)
                except ValueError:
                    declared = None
                break
        if declared is not None and declared > limit:
            body = _problem_bytes(
                413, "Input too large",
                f"the request body of {declared:,} bytes is over the limit of {limit:,} bytes",
                "too-large",
            )
            await send({"type": "http.response.start", "status": 413, "headers": [
                (b"content-type", b"application/problem+json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ]})
            await send({"type": "http.response.body", "body": body})
            return
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise LimitExceededError(
                        f"the request body is over the limit of {limit:,} bytes"
                    )
            return message

        await self.app(scope, limited_receive, send)


class JsonLogFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any ``extra`` fields."""

    _skip = set(logging.makeLogRecord({}).__dict__) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in record.__dict__.items():
            if k not in self._skip:
                out[k] = v
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)
