"""``regula status``: the running daemon's summary (GET /api/v1/status): the start-up block and the
status line, from its API. A daemon that does not answer is said so, with the URL tried; exit 1."""

from __future__ import annotations

from typing import Optional

import typer

from service.cli.common import fail, print_json


def status(
    url: Optional[str] = typer.Option(None, "--url", envvar="REGULA_URL",
                                      help="The daemon's base URL (default http://REGULA_API_HOST:REGULA_API_PORT)"),
    token: Optional[str] = typer.Option(None, "--token", envvar="REGULA_TOKEN",
                                        help="A viewer (or higher) API token: regula token create"),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON"),
    timeout_s: float = typer.Option(5.0, "--timeout", min=0.1, max=120, help="Seconds to wait for the daemon"),
) -> None:
    """The running daemon's summary: site, store, URLs, policies, ticks, degraded zones, decisions, energy."""
    import httpx

    from service.console_out import render_block
    from service.run_status import status_text

    if url is None:
        from service.settings import Settings

        s = Settings()
        host = "127.0.0.1" if s.api_host in ("0.0.0.0", "::", "") else s.api_host
        url = f"http://{host}:{s.api_port}"
    base = url.rstrip("/")
    endpoint = f"{base}/api/v1/status"
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        r = httpx.get(endpoint, headers=headers, timeout=timeout_s)
    except httpx.HTTPError as exc:
        fail(f"regula status: no daemon answers at {endpoint} ({type(exc).__name__}: {exc})", code=1)
    if r.status_code == 401:
        fail(f"regula status: {endpoint} wants a valid API token (--token or REGULA_TOKEN; "
             "regula token create --role viewer --name NAME)", code=1)
    if r.status_code != 200:
        try:
            msg = r.json()["error"]["message"]
        except Exception:  # noqa: BLE001 - not Regula's error shape: not a Regula daemon
            msg = r.text[:200]
        fail(f"regula status: {endpoint} answered HTTP {r.status_code}: {msg}", code=1)
    try:
        body = r.json()
        start, live = body["start"], body["status"]
    except (ValueError, KeyError, TypeError):
        fail(f"regula status: {endpoint} did not answer with a Regula status (is it a Regula daemon?)", code=1)
    if as_json:
        print_json(body)
        return
    print(render_block(start))
    print("  " + status_text(live))
