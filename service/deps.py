"""FastAPI dependencies: the application's store and settings, and the bearer-token check.

The token guards every route that changes the store (:data:`MUTATING`); reading needs none.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from .settings import Settings
from .store import Store


async def get_store(request: Request) -> Store:
    """The application's volume store (made by the lifespan of :func:`fvr_numba.service.app.create_app`)."""
    return request.app.state.store


async def get_settings(request: Request) -> Settings:
    """The settings the application was created with."""
    return request.app.state.settings


async def require_token(request: Request, settings: Annotated[Settings, Depends(get_settings)]) -> None:
    """401 unless the request carries ``Authorization: Bearer <FVR_TOKEN>`` (when a token is set).

    Parameters
    ----------
    request : Request
        The request whose ``Authorization`` header is checked (compared in constant time).
    settings : Settings
        ``token``: None lets every request through.
    """
    token = settings.token
    if not token:
        return
    auth = request.headers.get("authorization", "")
    scheme, _, given = auth.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.encode()):
        raise HTTPException(
            401, "missing or invalid bearer token (FVR_TOKEN is set)", headers={"WWW-Authenticate": "Bearer"}
        )


#: The dependencies of every route that changes the store (upload, delete).
MUTATING = [Depends(require_token)]
