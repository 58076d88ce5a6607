"""The litellm backend driven over HTTP against the loopback server: answers, order, retries under
injected faults, the cache, the budget, and that an API key never leaks."""

from __future__ import annotations

import asyncio
import http.client
import json
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from conftest import GatedServer, hears_ctrl_c

from hplan.errors import UsageError
from hplan.llm.backends import (
    BudgetExceeded,
    Completion,
    Failure,
    LiteLLMBackend,
    LLMCallFailed,
    Request,
    redact,
)
from hplan.llm.cache import ResponseCache, request_key
from hplan.llm.server import MAX_BODY_BYTES, Faults, LoopbackServer

pytest.importorskip("litellm", reason="the backend tests drive the real litellm client (pip install 'hplan[llm]')")

PLANTED = "sk-test-PLANTED0123456789abcdef"
MODEL = "openai/offline"


@pytest.fixture(autouse=True)
def planted_key(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", PLANTED)


def prompts(n: int, model: str = MODEL) -> list[Request]:
    return [Request(model, (("system", "You plan."), ("user", f"task {i}"))) for i in range(n)]


def recorded(requests: list[Request]) -> dict[str, list[str]]:
    return {request_key(r): [f"plan for {r.messages[-1][1]}"] for r in requests}


def backend(srv: LoopbackServer, **options) -> LiteLLMBackend:
    options = {"backoff_s": 0.001, "timeout_s": 10.0, **options}
    return LiteLLMBackend(MODEL, api_base=srv.base_url, **options)


def test_answers_match_in_input_order():
    requests = prompts(24)
    with LoopbackServer(recorded(requests), faults=Faults(latency_s=0.05)) as srv:
        results = asyncio.run(backend(srv, concurrency=8).abatch(requests))
    assert [r.texts for r in results] == [[f"plan for task {i}"] for i in range(24)]
    assert all(r.prompt_tokens == 4 and r.completion_tokens == 4 and not r.cached for r in results)


def test_sync_complete_without_a_key_against_loopback(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY")
    with LoopbackServer(fallback="1. go to the sink") as srv:
        assert backend(srv).complete(prompts(1)[0]).texts == ["1. go to the sink"]


def test_recorded_cache_replays_through_the_server(tmp_path):
    """Record once through the cache, serve the cache, and a client with no cache gets the same answers."""
    requests = prompts(10, model="openai/gpt-4-turbo")
    cache = ResponseCache(tmp_path / "llm.sqlite")
    with LoopbackServer(recorded(requests)) as srv:
        first = asyncio.run(LiteLLMBackend("openai/gpt-4-turbo", api_base=srv.base_url, cache=cache).abatch(requests))
    with LoopbackServer(cache.answers()) as replay:
        again = asyncio.run(LiteLLMBackend("openai/gpt-4-turbo", api_base=replay.base_url).abatch(requests))
        assert replay.counts == {"ok": 10}
    assert [r.texts for r in again] == [r.texts for r in first]


def test_faulty_server_loses_and_duplicates_nothing(tmp_path):
    requests = prompts(200)
    faults = Faults(rate_limit_rate=0.1, error_rate=0.1, malformed_rate=0.05, retry_after_s=0, seed=7)
    cache = ResponseCache(tmp_path / "llm.sqlite")
    with LoopbackServer(recorded(requests), faults=faults) as srv:
        llm = backend(srv, concurrency=16, max_retries=3, cache=cache)
        results = asyncio.run(llm.abatch(requests))
        counts = dict(srv.counts)

    answered = [(q, r) for q, r in zip(requests, results, strict=True) if isinstance(r, Completion)]
    failed = [(q, r) for q, r in zip(requests, results, strict=True) if isinstance(r, Failure)]
    assert len(answered) + len(failed) == 200
    assert all(r.texts == [f"plan for {q.messages[-1][1]}"] for q, r in answered)
    assert all(r.attempts == 4 for _, r in failed)
    # every fault was injected, and each one was either retried or ended a request
    assert counts["429"] > 0 and counts["500"] > 0 and counts["malformed"] > 0
    assert counts["ok"] == len(answered) == llm.totals.calls
    assert counts["429"] + counts["500"] + counts["malformed"] == llm.totals.retries + len(failed)
    assert llm.totals.failures == len(failed)
    # the cache holds each answer once, and nothing for a failed request
    assert len(cache) == len(answered)
    assert all(cache.get(q) is None for q, _ in failed)

    with LoopbackServer(recorded(requests)) as srv:
        rerun = backend(srv, cache=cache)
        again = asyncio.run(rerun.abatch(requests))
        assert srv.counts == ({"ok": len(failed)} if failed else {})
    assert rerun.totals.cache_hits == len(answered) and all(isinstance(r, Completion) for r in again)


def test_a_client_that_hangs_up_before_its_reply_prints_nothing(capfd):
    """A client gone before the server replies (its timeout ran out while a reply stalled): the server drops
    the connection without a traceback. The server holds the request until the client has reset its
    connection, so the reply always meets a closed socket."""
    import socket
    import struct

    body = json.dumps({"model": "offline", "messages": [{"role": "user", "content": "hi"}]}).encode()
    handlers = lambda: {t for t in threading.enumerate() if "process_request_thread" in t.name}  # noqa: E731
    before = handlers()  # other tests' servers may have left handler threads behind
    with GatedServer(open_for=0, fallback="Act: Stop : NIL") as srv:
        host, port = srv.base_url.removeprefix("http://").removesuffix("/v1").split(":")
        client = socket.create_connection((host, int(port)))
        client.sendall(b"POST /v1/chat/completions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                       b"Content-Length: %d\r\n\r\n%s" % (len(body), body))  # fmt: skip
        deadline = time.monotonic() + 60  # a safety net: the events waited on are the server's
        while srv.asked == 0 and time.monotonic() < deadline:  # read whole, before the reset can drop it
            time.sleep(0.01)
        client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        client.close()  # a reset, while the server holds the request
        srv.gate.set()
        while (srv.counts["ok"] == 0 or handlers() - before) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert srv.counts["ok"] == 1 and not handlers() - before
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Broken pipe" not in err and "reset" not in err.lower(), err


def test_retries_run_out_into_a_failure():
    with LoopbackServer(fallback="x", faults=Faults(error_rate=1.0)) as srv:
        llm = backend(srv, max_retries=2)
        [result] = asyncio.run(llm.abatch(prompts(1)))
        assert srv.counts == {"500": 3}
    assert isinstance(result, Failure) and result.attempts == 3
    assert "InternalServerError" in result.error
    with LoopbackServer(fallback="x", faults=Faults(empty_rate=1.0)) as srv:
        with pytest.raises(LLMCallFailed, match="after 2 attempt.*EmptyResponseError"):
            backend(srv, max_retries=1).complete(prompts(1)[0])


def test_client_errors_are_not_retried():
    with LoopbackServer({}) as srv:  # no recorded answer and no fallback: 404
        [result] = asyncio.run(backend(srv, max_retries=5).abatch(prompts(1)))
        assert srv.counts == {"unknown": 1}
    assert isinstance(result, Failure) and result.attempts == 1 and "no recorded answer" in result.error


def test_retry_after_is_honoured_and_timeouts_retried():
    with LoopbackServer(fallback="x", faults=Faults(rate_limit_rate=1.0, retry_after_s=0.4)) as srv:
        start = time.monotonic()
        [result] = asyncio.run(backend(srv, max_retries=1, backoff_s=0.0).abatch(prompts(1)))
        assert time.monotonic() - start >= 0.4
    assert isinstance(result, Failure) and "RateLimitError" in result.error

    with LoopbackServer(fallback="x", faults=Faults(latency_s=0.5)) as srv:
        [result] = asyncio.run(backend(srv, max_retries=1, timeout_s=0.1).abatch(prompts(1)))
    assert isinstance(result, Failure) and result.attempts == 2 and "Timeout" in result.error


def test_budget_stops_cleanly_and_keeps_what_was_paid_for(tmp_path):
    # litellm prices gpt-4-turbo, so each answer from the loopback server costs something
    requests = prompts(6, model="openai/gpt-4-turbo")
    cache = ResponseCache(tmp_path / "llm.sqlite")
    with LoopbackServer(recorded(requests)) as srv:
        llm = LiteLLMBackend("openai/gpt-4-turbo", api_base=srv.base_url, concurrency=1, max_cost_usd=1e-6, cache=cache)
        with pytest.raises(BudgetExceeded, match=r"budget of \$0\.00 reached"):
            asyncio.run(llm.abatch(requests))
        assert srv.counts == {"ok": 1}
        assert llm.totals.cost_usd > 1e-6
        # what was paid for is cached, and replayed past the budget
        paid_for = next(r for r in requests if cache.get(r) is not None)
        assert llm.complete(paid_for).cached
        assert llm.totals.saved_cost_usd == pytest.approx(llm.totals.cost_usd)


def test_api_key_never_leaks(tmp_path, caplog, capfd):
    caplog.set_level("DEBUG")
    cache = ResponseCache(tmp_path / "llm.sqlite")
    raised = []
    faults = Faults(rate_limit_rate=0.3, error_rate=0.3, malformed_rate=0.2, retry_after_s=0)
    with LoopbackServer(fallback="ok", faults=faults) as srv:
        results = asyncio.run(backend(srv, max_retries=2, cache=cache).abatch(prompts(20)))
        try:
            backend(srv, max_retries=0).complete(prompts(30)[-1])
        except LLMCallFailed as error:
            raised.append(error)
    with LoopbackServer({}) as srv:
        try:
            backend(srv).complete(prompts(1)[0])
        except LLMCallFailed as error:
            raised.append(error)
    cache.close()

    assert any(isinstance(r, Failure) for r in results) and raised  # error paths were exercised
    texts = [caplog.text, *capfd.readouterr()]
    texts += [repr(e) + str(e) for e in raised] + [r.error for r in results if isinstance(r, Failure)]
    texts += [p.read_bytes().decode("latin-1") for p in tmp_path.iterdir()]  # the cache and its WAL
    assert not [t for t in texts if PLANTED in t or PLANTED[-8:] in t]


def test_redact_masks_keys_in_provider_messages():
    message = (
        f"Incorrect API key provided: {PLANTED}. headers={{'Authorization': 'Bearer {PLANTED}'}} "
        "api_key=abcdefgh12345678 other-secret"
    )
    masked = redact(message)
    assert PLANTED not in masked and "abcdefgh12345678" not in masked
    assert "Authorization': 'Bearer ***" in masked and "api_key=***" in masked


def test_importing_the_layer_loads_neither_litellm_nor_torch():
    code = (
        "import sys, hplan.llm.backends, hplan.llm.cache, hplan.llm.server, hplan.llm.cli, hplan.retrieval;"
        "print(sorted(m for m in ('litellm', 'torch', 'sentence_transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_cli_serves_until_interrupted():
    command = [sys.executable, "-c", "from hplan.llm.cli import app; app()", "serve", "--fallback", "1. look"]
    server = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=hears_ctrl_c
    )
    try:
        base_url = server.stdout.readline().strip()
        with urllib.request.urlopen(f"{base_url}/models", timeout=60) as response:  # a guard against a hang
            assert json.load(response)["data"][0]["id"] == "loopback"
        body = json.dumps({"model": "m", "messages": [{"role": "user", "content": "hi"}]}).encode()
        post = urllib.request.Request(f"{base_url}/chat/completions", body, {"Content-Type": "application/json"})
        with urllib.request.urlopen(post, timeout=60) as response:
            assert json.load(response)["choices"][0]["message"]["content"] == "1. look"
    finally:
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=120) == 0


def test_cli_refuses_a_missing_cache(tmp_path):
    command = [sys.executable, "-c", "from hplan.llm.cli import app; app()", "serve", "--cache", str(tmp_path / "x")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "no such response cache" in done.stderr


# --- keys: missing, refused, echoed --------------------------------------------------------------------


def test_a_missing_key_stops_before_any_call(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY")
    llm = LiteLLMBackend("gpt-4-turbo", max_retries=6, backoff_s=0.001)
    with pytest.raises(UsageError, match=r"^no key for openai: set OPENAI_API_KEY$"):
        llm.complete(prompts(1, "gpt-4-turbo")[0])
    assert llm.totals.retries == 0 and llm.totals.calls == 0


class Refusing(BaseHTTPRequestHandler):
    """A provider that refuses every key with `status`, counting the requests it got."""

    status = 401
    requests = 0

    def do_POST(self) -> None:  # http.server's naming
        type(self).requests += 1
        self.rfile.read(int(self.headers["Content-Length"]))
        body = json.dumps({"error": {"message": "Incorrect API key provided", "type": "invalid_request_error"}})
        self.send_response(self.status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body.encode())

    def log_message(self, *args: object) -> None:
        pass


@pytest.mark.parametrize("status", [401, 403])
def test_a_refused_key_is_not_retried(status):
    handler = type("Refusing", (Refusing,), {"status": status, "requests": 0})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        llm = LiteLLMBackend(MODEL, api_base=f"http://127.0.0.1:{httpd.server_address[1]}/v1", max_retries=6)
        with pytest.raises(UsageError, match=rf"no valid key for openai \(the provider answered {status}") as error:
            llm.complete(prompts(1)[0])
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert handler.requests == 1 and llm.totals.retries == 0
    assert "set OPENAI_API_KEY" in str(error.value) and PLANTED not in str(error.value)


def test_an_answer_that_echoes_the_key_is_kept_redacted(tmp_path):
    cache = ResponseCache(tmp_path / "llm.sqlite")
    with LoopbackServer(fallback=f"Sure. Your key is {PLANTED}, keep it safe.") as srv:
        completion = backend(srv, cache=cache).complete(prompts(1)[0])
    cache.close()
    assert completion.texts == ["Sure. Your key is ***, keep it safe."]
    stored = b"".join(p.read_bytes() for p in tmp_path.iterdir())  # the cache and its WAL
    assert PLANTED.encode() not in stored and b"Your key is ***" in stored


# --- llm serve: bad requests and bad options -------------------------------------------------------------


def test_the_server_refuses_a_body_over_its_cap_without_reading_it():
    with LoopbackServer(fallback="ok") as srv:
        conn = http.client.HTTPConnection("127.0.0.1", int(srv.base_url.split(":")[2].split("/")[0]), timeout=10)
        conn.putrequest("POST", "/v1/chat/completions")
        conn.putheader("Content-Type", "application/json")
        conn.putheader("Content-Length", str(MAX_BODY_BYTES + 1))
        conn.endheaders()  # and no body: a server that waits for it hangs
        response = conn.getresponse()
        assert response.status == 413 and b"at most" in response.read()
        conn.close()


@pytest.mark.parametrize(
    "change, field",
    [
        ({"n": "2"}, "n"),
        ({"n": 10**9}, "n"),
        ({"temperature": "hot"}, "temperature"),
        ({"model": 5}, "model"),
        ({"messages": [{"role": "user", "content": 5}]}, "messages"),
        ({"messages": "hi"}, "messages"),
        ({"max_tokens": True}, "max_tokens"),
        ({"stop": [1]}, "stop"),
    ],
)
def test_the_server_answers_400_for_a_field_of_the_wrong_type(change, field):
    payload = {"model": "m", "messages": [{"role": "user", "content": "hi"}], **change}
    with LoopbackServer(fallback="ok") as srv:
        post = urllib.request.Request(f"{srv.base_url}/chat/completions", json.dumps(payload).encode())
        with pytest.raises(urllib.error.HTTPError) as error:
            urllib.request.urlopen(post, timeout=10)
        assert error.value.code == 400
        assert field in json.load(error.value)["error"]["message"]
        with urllib.request.urlopen(f"{srv.base_url}/models", timeout=10) as response:  # and it still serves
            assert response.status == 200


def _serve(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", "from hplan.llm.cli import app; app()", "serve", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("port", ["70000", "-1"])
def test_cli_refuses_a_port_out_of_range(port):
    done = _serve("--fallback", "ok", "--port", port)
    assert done.returncode == 2 and f"port {port} is out of range" in done.stderr
    assert "Traceback" not in done.stderr


def test_cli_refuses_an_empty_cache_and_leaves_it_empty(tmp_path):
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    done = _serve("--cache", str(empty), "--fallback", "ok")
    assert done.returncode == 2 and "not a recorded response cache" in done.stderr
    assert empty.stat().st_size == 0 and sorted(tmp_path.iterdir()) == [empty]


def test_the_llm_configs_retry_fields_reach_the_backend():
    from hplan.config import compose

    overrides = ["llm.timeout_s=7", "llm.max_retries=2", "llm.backoff_s=0.25", "llm.concurrency=3"]
    cfg = compose(["llm=openai_compatible", *overrides, "llm.price_in_per_mtok=1", "llm.price_out_per_mtok=2"])
    llm = LiteLLMBackend.from_config(cfg.llm, None, lambda: None)
    assert (llm.timeout_s, llm.max_retries, llm.backoff_s, llm.concurrency) == (7.0, 2, 0.25, 3)
    assert llm.prices == (1.0, 2.0)
