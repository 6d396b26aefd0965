"""A local OpenAI-compatible HTTP server that replays a script (for tests and
offline demos of the planner client over real HTTP).

``ScriptedServer(script)`` listens on 127.0.0.1 at an ephemeral port in a
daemon thread and answers ``POST /v1/chat/completions`` with the next entry
of ``script`` (``GET /v1/models`` lists one model). Entries are
``ScriptedReply`` objects made by ``reply_content`` (an assistant message;
a dict is sent as its JSON text), ``reply_tool_calls`` (an assistant message
with function tool calls), ``reply_error`` (an HTTP error such as 429 or 500)
``reply_raw`` (a body sent verbatim: empty, not JSON, odd JSON types),
a callable ``(request_body) -> ScriptedReply`` (an answer made from the
request, e.g. echoing its observation id), or any of them with ``delay_s`` (the reply waits, to provoke client
timeouts). Every request body is parsed and kept in ``requests`` (with its
path and headers), in arrival order.

Bounded: after the script is used up every further completion request gets
``default`` when one is given (a server that always answers 401 or 500:
``ScriptedServer([], default=reply_error(401))``), else HTTP 410 "script
exhausted"; the server stops itself after ``lifetime_s`` seconds, on
``close()`` or on leaving its ``with`` block.

Stdlib only (``http.server``); no network beyond the loopback interface.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

__all__ = [
    "ScriptedReply",
    "ScriptedServer",
    "reply_content",
    "reply_tool_calls",
    "reply_error",
    "reply_raw",
    "tool_call",
]

_ids = itertools.count(1)


@dataclasses.dataclass(frozen=True)
class ScriptedReply:
    """One scripted HTTP answer: ``status``, JSON ``body`` (or ``raw`` bytes
    sent verbatim), extra ``headers``, and ``delay_s`` before answering."""

    status: int
    body: Any
    headers: tuple[tuple[str, str], ...] = ()
    delay_s: float = 0.0
    raw: bytes | None = None

    def delayed(self, seconds: float) -> ScriptedReply:
        return dataclasses.replace(self, delay_s=float(seconds))


def tool_call(name: str, arguments: Mapping[str, Any] | str, call_id: str | None = None) -> dict:
    """One OpenAI function tool call (``arguments`` as a dict or raw text)."""
    args = arguments if isinstance(arguments, str) else json.dumps(arguments)
    return {"id": call_id or f"call_{next(_ids)}", "type": "function", "function": {"name": name, "arguments": args}}


def _completion(message: dict, finish_reason: str, model: str) -> dict:
    return {
        "id": f"chatcmpl-scripted-{next(_ids)}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "message": message, "finish_reason": finish_reason, "logprobs": None}],
        "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
    }


def reply_content(content: str | Mapping[str, Any], *, finish_reason: str = "stop",
                  model: str = "scripted-model") -> ScriptedReply:
    """An assistant message whose content is ``content`` (a mapping is sent as
    JSON text; a string verbatim, so malformed JSON can be scripted)."""
    text = content if isinstance(content, str) else json.dumps(content)
    return ScriptedReply(200, _completion({"role": "assistant", "content": text}, finish_reason, model))


def reply_tool_calls(*calls: dict | tuple[str, Mapping[str, Any] | str], content: str | None = None,
                     model: str = "scripted-model") -> ScriptedReply:
    """An assistant message with tool calls: each a ``tool_call(...)`` dict or
    a ``(name, arguments)`` pair."""
    tcs = [c if isinstance(c, dict) else tool_call(*c) for c in calls]
    return ScriptedReply(200, _completion({"role": "assistant", "content": content, "tool_calls": tcs},
                                          "tool_calls", model))


def reply_error(status: int, message: str = "", *, headers: Mapping[str, str] | None = None,
                error_type: str | None = None) -> ScriptedReply:
    """An HTTP error reply (e.g. 429 rate limit, 500 / 503 server error)."""
    body = {"error": {"message": message or f"scripted HTTP {status}", "type": error_type or "scripted_error",
                      "param": None, "code": str(status)}}
    return ScriptedReply(int(status), body, tuple((headers or {}).items()))


def reply_raw(body: str | bytes, *, status: int = 200, content_type: str = "application/json") -> ScriptedReply:
    """A reply whose body is sent verbatim (an empty body, text that is not
    JSON, or JSON of the wrong shape)."""
    raw = body.encode("utf-8") if isinstance(body, str) else bytes(body)
    return ScriptedReply(int(status), None, (("Content-Type", content_type),), raw=raw)


class ScriptedServer:
    """Replays ``script`` to OpenAI-compatible chat-completion requests.

    Use as a context manager; ``base_url`` is ``http://127.0.0.1:PORT/v1``.
    ``requests``: list of ``{"path", "headers", "body"}`` (body parsed JSON,
    or ``{"_raw": text}`` when not JSON). ``served``: script entries used.
    ``max_in_flight``: the most completion requests it answered at once
    (a client-side concurrency limit's check).
    """

    def __init__(self, script: Iterable[ScriptedReply | Callable[[dict], ScriptedReply]] = (), *, lifetime_s: float = 60.0,
                 model: str = "scripted-model", default: ScriptedReply | None = None):
        self.script: list[ScriptedReply] = list(script)
        self.default = default
        self.requests: list[dict] = []
        self.served = 0
        self.in_flight = self.max_in_flight = 0  # completion requests answered concurrently (now / at most)
        self.model = model
        self.lifetime_s = float(lifetime_s)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._timer: threading.Timer | None = None

    # -- lifecycle --------------------------------------------------------
    def start(self) -> ScriptedServer:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep test output quiet
                pass

            def _send(self, status: int, body: Any, headers: Sequence[tuple[str, str]] = (),
                      raw: bytes | None = None):
                data = raw if raw is not None else json.dumps(body).encode("utf-8")
                try:
                    self.send_response(status)
                    if not any(k.lower() == "content-type" for k, _ in headers):
                        self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for k, v in headers:
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    pass

            def do_GET(self):
                if self.path.rstrip("/").endswith("/models"):
                    self._send(200, {"object": "list", "data": [
                        {"id": server.model, "object": "model", "created": 0, "owned_by": "scripted"}]})
                else:
                    self._send(404, {"error": {"message": f"no route {self.path}", "type": "not_found"}})

            def do_POST(self):
                n = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(n).decode("utf-8", "replace") if n else ""
                try:
                    body = json.loads(raw) if raw else {}
                except json.JSONDecodeError:
                    body = {"_raw": raw}
                if not self.path.rstrip("/").endswith("/chat/completions"):
                    self._send(404, {"error": {"message": f"no route {self.path}", "type": "not_found"}})
                    return
                with server._lock:
                    server.requests.append({"path": self.path, "headers": dict(self.headers.items()), "body": body})
                    entry = server.script[server.served] if server.served < len(server.script) else None
                    if entry is not None:
                        server.served += 1
                    else:
                        entry = server.default
                if entry is None:
                    self._send(410, {"error": {"message": "script exhausted", "type": "script_exhausted"}})
                    return
                if callable(entry):
                    entry = entry(body)
                with server._lock:  # completion requests being answered now (``max_in_flight``)
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                try:
                    if entry.delay_s > 0 and server._stop.wait(entry.delay_s):
                        return
                    self._send(entry.status, entry.body, entry.headers, entry.raw)
                finally:
                    with server._lock:
                        server.in_flight -= 1

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="knowbody-scripted-openai", daemon=True)
        self._thread.start()
        self._timer = threading.Timer(self.lifetime_s, self.close)
        self._timer.daemon = True
        self._timer.start()
        return self

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        if self._timer is not None:
            self._timer.cancel()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)

    def __enter__(self) -> ScriptedServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- info ---------------------------------------------------------------
    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("server not started")
        return self._httpd.server_address[1]

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    @property
    def remaining(self) -> int:
        return len(self.script) - self.served

    def bodies(self) -> list[dict]:
        """The parsed JSON bodies of the completion requests, in order."""
        with self._lock:
            return [r["body"] for r in self.requests]
