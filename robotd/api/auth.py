"""Bearer-token access for routes that move the robot or change its state.

With no ``api.token`` configured (the sim default, loopback only) everything is
open. With a token, protected routes need ``Authorization: Bearer <token>``;
the comparison is constant-time and the token is never logged.
"""

from __future__ import annotations

import hmac

from fastapi import HTTPException, Request, WebSocket


def token_ok(expected: str | None, given: str | None) -> bool:
    if not expected:
        return True
    if not given:
        return False
    return hmac.compare_digest(expected.encode(), given.encode())


def bearer(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    return value.strip() if scheme.lower() == "bearer" else None


def require_token(request: Request) -> None:
    """FastAPI dependency for protected routes."""
    expected = request.app.state.ctx.cfg.api.token
    if not expected:
        return
    given = bearer(request.headers.get("authorization"))
    if given is None:
        raise HTTPException(
            401,
            detail="this robot requires an API token: send 'Authorization: Bearer <token>' "
            "(the token is api.token in robotd.toml or ROBOTD_TOKEN)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not token_ok(expected, given):
        raise HTTPException(403, detail="wrong API token: check api.token in robotd.toml or ROBOTD_TOKEN")


def websocket_token_ok(ws: WebSocket, given: str | None) -> bool:
    return token_ok(ws.app.state.ctx.cfg.api.token, given)
