"""An OpenAI-compatible chat server on loopback that replays recorded answers, with injected faults.

It stands in for a provider in tests and benchmarks, and serves a recorded response cache so a run can be
replayed without a key: `POST /v1/chat/completions` answers from a mapping of request keys (the cache's
`request_key`) to texts, or with a fallback text; `GET /v1/models` lists one model. Faults are drawn per
request from a seeded RNG: added latency, 429 with Retry-After, 500, a truncated JSON body, empty content.
"""

from __future__ import annotations

import json
import logging
import math
import random
import socket
import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from hplan.errors import UsageError
from hplan.llm.backends import Request
from hplan.llm.cache import request_key

log = logging.getLogger(__name__)
RESET = -1  # `respond`'s status for "drop the connection"
MAX_BODY_BYTES = 8 * 2**20  # far above any chat request of this project; a larger body is refused (413)
MAX_N = 128  # the most answers one request may ask for (OpenAI's own bound)


@dataclass(frozen=True)
class Faults:
    """What goes wrong and how often: latency is added to every request; the rates (each a probability,
    summing to at most 1) pick one outcome per request."""

    latency_s: float = 0.0
    rate_limit_rate: float = 0.0
    error_rate: float = 0.0
    malformed_rate: float = 0.0
    empty_rate: float = 0.0
    reset_rate: float = 0.0  # the connection is closed without an answer
    timeout_rate: float = 0.0  # the answer comes after `stall_s` (set it past the client's timeout)
    wrong_format_rate: float = 0.0  # a well-formed answer whose text no parser accepts
    stall_s: float = 5.0
    retry_after_s: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        rates = (
            self.rate_limit_rate,
            self.error_rate,
            self.malformed_rate,
            self.empty_rate,
            self.reset_rate,
            self.timeout_rate,
            self.wrong_format_rate,
        )
        if any(r < 0 for r in rates) or sum(rates) > 1:
            raise UsageError(f"fault rates must be probabilities summing to at most 1, got {rates}")
        if self.latency_s < 0 or self.retry_after_s < 0:
            raise UsageError("latency and retry-after must be non-negative seconds")


class LoopbackServer:
    """The server in a background thread: `with LoopbackServer(answers) as srv: srv.base_url`.

    `counts` tallies the outcomes served ("ok", "429", "500", "malformed", "empty", "unknown").
    """

    def __init__(
        self,
        answers: Mapping[str, Sequence[str]] | None = None,
        fallback: str | None = None,
        faults: Faults = Faults(),
        port: int = 0,
    ):
        self.answers = dict(answers or {})
        self.fallback = fallback
        self.faults = faults
        self.counts: Counter[str] = Counter()
        self._rng = random.Random(faults.seed)
        self._lock = threading.Lock()
        if not 0 <= port <= 65535:
            raise UsageError(f"port {port} is out of range: pick one from 1 to 65535, or 0 for a free one")
        try:
            self._httpd = ThreadingHTTPServer(("127.0.0.1", port), _handler_for(self))
        except OSError as error:
            raise UsageError(f"cannot listen on 127.0.0.1:{port} ({error}); pick another port, or 0") from None
        self._httpd.daemon_threads = True
        # serve_forever checks for shutdown every poll_interval (0.5 s by default): stop() would wait that long
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, kwargs={"poll_interval": 0.02}, name="llm-loopback", daemon=True
        )

    @property
    def base_url(self) -> str:
        """The OpenAI-style base URL (ends in /v1) to give a client as its api_base."""
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/v1"

    def start(self) -> LoopbackServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join()

    def __enter__(self) -> LoopbackServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def respond(self, body: bytes) -> tuple[int, dict[str, str], bytes]:
        """Status, extra headers and body for one chat completion request."""
        time.sleep(self.faults.latency_s)
        try:
            payload = json.loads(body)
            request = _request_of(payload)
        except ValueError as error:
            return self._error(400, "invalid_request_error", f"malformed chat request: {error}")
        outcome = self._draw()
        if outcome == "429":
            self._tally("429")
            headers = {"Retry-After": f"{self.faults.retry_after_s:g}"}
            return 429, headers, _error_body("rate_limit_exceeded", "rate limited (injected)")
        if outcome == "500":
            return self._error(500, "server_error", "internal error (injected)")
        if outcome == "reset":
            self._tally("reset")
            return RESET, {}, b""
        if outcome == "timeout":
            self._tally("timeout")
            time.sleep(self.faults.stall_s)
        texts = self.answers.get(request_key(request))
        if texts is None and self.fallback is not None:
            texts = [self.fallback] * request.n
        if texts is None:
            return self._error(404, "not_found_error", "no recorded answer for this request")
        if outcome == "malformed":
            self._tally("malformed")
            return 200, {}, b'{"id": "chatcmpl-loopback", "choices": [{"index": 0, "mess'
        if outcome == "empty":
            texts = [""] * len(texts)
        if outcome == "wrong_format":
            texts = ["I would rather not answer in that format."] * len(texts)
        self._tally(outcome)
        return 200, {}, json.dumps(_completion_body(payload["model"], request, list(texts))).encode()

    def _draw(self) -> str:
        """One outcome by the fault rates."""
        with self._lock:
            u = self._rng.random()
        f = self.faults
        for outcome, rate in (
            ("429", f.rate_limit_rate),
            ("500", f.error_rate),
            ("malformed", f.malformed_rate),
            ("empty", f.empty_rate),
            ("reset", f.reset_rate),
            ("timeout", f.timeout_rate),
            ("wrong_format", f.wrong_format_rate),
        ):
            if u < rate:
                return outcome
            u -= rate
        return "ok"

    def _tally(self, outcome: str) -> None:
        with self._lock:
            self.counts[outcome] += 1

    def _error(self, status: int, kind: str, message: str) -> tuple[int, dict[str, str], bytes]:
        self._tally({404: "unknown"}.get(status, str(status)))
        return status, {}, _error_body(kind, message)


def _request_of(payload: Any) -> Request:
    """The `Request` a chat body stands for, with this project's defaults for what it leaves out; a missing
    field or one of the wrong type is a ValueError naming it (answered 400)."""
    if not isinstance(payload, dict):
        raise ValueError("the body is not a JSON object")
    messages = payload.get("messages")
    stop = payload.get("stop") or []
    stop = [stop] if isinstance(stop, str) else stop
    n = payload.get("n") or 1
    temperature = payload.get("temperature", 0.0)
    max_tokens = payload.get("max_tokens") or payload.get("max_completion_tokens") or Request.max_tokens
    valid = {
        "model": isinstance(payload.get("model"), str),
        "messages": isinstance(messages, list)
        and all(isinstance(m, dict) and isinstance(m.get("role"), str) and isinstance(m.get("content"), str)
                for m in messages),
        "n": _count(n) and n <= MAX_N,
        "temperature": isinstance(temperature, int | float) and not isinstance(temperature, bool)
        and math.isfinite(temperature),
        "max_tokens": _count(max_tokens),
        "stop": isinstance(stop, list) and all(isinstance(x, str) for x in stop),
    }  # fmt: skip
    if wrong := [name for name, ok in valid.items() if not ok]:
        raise ValueError(f"missing or wrong field(s): {', '.join(wrong)} (see OpenAI's chat completions API)")
    return Request(
        model=payload["model"],
        messages=tuple((m["role"], m["content"]) for m in messages),
        n=n,
        temperature=temperature,
        max_tokens=max_tokens,
        stop=tuple(stop),
    )


def _count(value: Any) -> bool:
    """Whether `value` is a positive integer (JSON's true is not one)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _completion_body(model: str, request: Request, texts: list[str]) -> dict[str, Any]:
    """An OpenAI chat.completion object; token counts are whitespace word counts."""
    prompt_tokens = sum(len(content.split()) for _, content in request.messages)
    return {
        "id": "chatcmpl-loopback",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [
            {"index": i, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}
            for i, text in enumerate(texts)
        ],
        "usage": {
            "prompt_tokens": prompt_tokens,
            "completion_tokens": sum(len(t.split()) for t in texts),
            "total_tokens": prompt_tokens + sum(len(t.split()) for t in texts),
        },
    }


def _error_body(kind: str, message: str) -> bytes:
    return json.dumps({"error": {"message": message, "type": kind, "code": kind}}).encode()


def _handler_for(server: LoopbackServer) -> type[BaseHTTPRequestHandler]:
    """A request handler class bound to `server` (http.server builds one handler per request)."""

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        disable_nagle_algorithm = True

        def do_GET(self) -> None:  # http.server's naming
            if self.path.rstrip("/") != "/v1/models":
                self._send(404, {}, _error_body("not_found_error", f"no route {self.path}"))
                return
            models = {"object": "list", "data": [{"id": "loopback", "object": "model", "owned_by": "hplan"}]}
            self._send(200, {}, json.dumps(models).encode())

        def do_POST(self) -> None:  # http.server's naming
            length = self.headers.get("Content-Length") or "0"
            size = int(length) if length.isascii() and length.isdigit() else -1
            if not 0 <= size <= MAX_BODY_BYTES:
                self.close_connection = True  # the body stays unread
                status, kind = (413, "request_too_large") if size > 0 else (400, "invalid_request_error")
                self._send(
                    status,
                    {"Connection": "close"},
                    _error_body(kind, f"Content-Length {length!r} refused (at most {MAX_BODY_BYTES} bytes)"),
                )
                return
            body = self.rfile.read(size)
            if self.path.rstrip("/") != "/v1/chat/completions":
                self._send(404, {}, _error_body("not_found_error", f"no route {self.path}"))
                return
            status, headers, payload = server.respond(body)
            if status == RESET:
                self.close_connection = True
                self.connection.shutdown(socket.SHUT_RDWR)
                return
            self._send(status, headers, payload)

        def _send(self, status: int, headers: dict[str, str], body: bytes) -> None:
            """The reply; a client that hung up first (its timeout ran out while a reply stalled) is no error
            of the server's: the connection is closed, nothing printed."""
            try:
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                for name, value in headers.items():
                    self.send_header(name, value)
                self.end_headers()
                self.wfile.write(body)
            except (BrokenPipeError, ConnectionResetError):
                self.close_connection = True
                log.debug("loopback: the client hung up before its %d reply", status)

        def log_message(self, format: str, *args: Any) -> None:  # http.server's signature
            log.debug("loopback %s", format % args)

    return Handler
