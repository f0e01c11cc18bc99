from __future__ import annotations

from fastapi import APIRouter, status

from app.deps import AdminDep, SessionDep
from app.tokens import service
from app.tokens.schemas import TokenCreate, TokenCreated, TokenRead

router = APIRouter(tags=["tokens"], dependencies=[AdminDep])


@router.post("/api/tokens", status_code=status.HTTP_201_CREATED)
def create_token(request: TokenCreate, session: SessionDep) -> TokenCreated:
    """A named API token with a role (admin, operator, viewer). The response holds the token,
    shown this once only; the server keeps its sha256. Names are unique."""
    return service.create_token(session, request)


@router.get("/api/tokens")
def list_tokens(session: SessionDep) -> list[TokenRead]:
    """Every named token, revoked ones included (never their values)."""
    return service.list_tokens(session)


@router.delete("/api/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT)
def revoke_token(token_id: int, session: SessionDep) -> None:
    """Revoke a named token: it answers 401 from the next request on."""
    service.revoke_token(session, token_id)
