"""`hplan llm …`: serve a recorded response cache as an OpenAI-compatible endpoint on loopback."""

from __future__ import annotations

import threading
from pathlib import Path

import typer

from hplan.errors import HplanError, UsageError
from hplan.llm.cache import ResponseCache
from hplan.llm.server import Faults, LoopbackServer

app = typer.Typer(help="The LLM layer: replay recorded answers from a loopback OpenAI-compatible server.")


@app.callback()
def main() -> None:
    """The LLM layer's tools."""


@app.command()
def serve(
    cache: Path = typer.Option(None, help="A response cache (SQLite) whose answers to replay."),
    fallback: str = typer.Option(None, help="The answer to any request the cache has no answer for."),
    port: int = typer.Option(0, help="The port on 127.0.0.1 (0 picks a free one)."),
    latency: float = typer.Option(0.0, help="Seconds added to every request."),
    rate_limit_rate: float = typer.Option(0.0, help="Share of requests answered 429 with Retry-After."),
    error_rate: float = typer.Option(0.0, help="Share of requests answered 500."),
    malformed_rate: float = typer.Option(0.0, help="Share of requests answered with a truncated JSON body."),
    empty_rate: float = typer.Option(0.0, help="Share of requests answered with empty content."),
    retry_after: float = typer.Option(1.0, help="The Retry-After seconds sent with a 429."),
    seed: int = typer.Option(0, help="Seed of the fault draws."),
) -> None:
    """Serve POST /v1/chat/completions on loopback and print its base URL; runs until Ctrl-C."""
    try:
        answers = _answers(cache)
        if not answers and fallback is None:
            raise UsageError("nothing to serve: give --cache with recorded answers, or --fallback")
        faults = Faults(
            latency_s=latency,
            rate_limit_rate=rate_limit_rate,
            error_rate=error_rate,
            malformed_rate=malformed_rate,
            empty_rate=empty_rate,
            retry_after_s=retry_after,
            seed=seed,
        )
        server = LoopbackServer(answers, fallback=fallback, faults=faults, port=port)
    except HplanError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(error.exit_code) from None
    with server:
        typer.echo(server.base_url)
        typer.echo(f"{len(answers)} recorded answer(s); Ctrl-C to stop", err=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass


def _answers(cache: Path | None) -> dict[str, list[str]]:
    """The recorded answers of `cache` (none without one), read without changing the file."""
    if cache is None:
        return {}
    if not cache.exists():
        raise UsageError(f"{cache}: no such response cache (record one with a run that sets llm.cache_path)")
    responses = ResponseCache(cache, readonly=True)
    try:
        return responses.answers()
    finally:
        responses.close()
