"""``regula token create|list|revoke``: API bearer tokens (the token is printed once)."""

from __future__ import annotations

import getpass
import json

import typer

from service.api.auth import ROLES, TokenError, create_token, list_tokens, revoke_token


def _store():
    from service.settings import Settings
    from service.store.db import Store

    store = Store(Settings().database_url)
    store.upgrade()
    return store


def _actor() -> str:
    try:
        return f"cli:{getpass.getuser()}"
    except Exception:  # noqa: BLE001 - no user name in some containers
        return "cli"


def register(app: typer.Typer) -> None:
    token_app = typer.Typer(help="API bearer tokens (roles: viewer < operator < admin).", no_args_is_help=True)

    @token_app.command("create")
    def create(
        role: str = typer.Option(..., "--role", help="viewer | operator | admin"),
        name: str = typer.Option(..., "--name", help="Who or what uses the token (shown in the audit log)"),
    ) -> None:
        """Create a token and print it once (only its salted hash is stored)."""
        if role not in ROLES:
            typer.echo(f"unknown role {role!r}; one of {', '.join(ROLES)}", err=True)
            raise typer.Exit(2)
        store = _store()
        try:
            token, row = create_token(store, name, role, created_by=_actor())
        except TokenError as exc:
            typer.echo(str(exc), err=True)
            raise typer.Exit(2)
        finally:
            store.close()
        typer.echo(token)
        typer.echo(f"token {row.name!r} ({row.role}) created; it is not shown again", err=True)

    @token_app.command("list")
    def list_() -> None:
        """Names, roles and state of the tokens (never the tokens)."""
        store = _store()
        try:
            rows = list_tokens(store)
        finally:
            store.close()
        for r in rows:
            typer.echo(json.dumps({"name": r.name, "role": r.role, "key_id": r.key_id,
                                   "created_at": r.created_at.isoformat(),
                                   "revoked": r.revoked_at is not None,
                                   "last_used_at": r.last_used_at.isoformat() if r.last_used_at else None}))

    @token_app.command("revoke")
    def revoke(name: str = typer.Option(..., "--name")) -> None:
        """Revoke a token (other running processes stop accepting it within a minute)."""
        store = _store()
        try:
            revoke_token(store, name, actor=_actor())
        except TokenError as exc:
            typer.echo(str(exc), err=True)
            raise typer.Exit(2)
        finally:
            store.close()
        typer.echo(f"token {name!r} revoked", err=True)

    app.add_typer(token_app, name="token")
