"""Named API tokens: create, list, revoke, and who a bearer token is.

Who a token is (:func:`identify`): the bootstrap admin token (name "admin"), the optional
viewer token (name "viewer"), else a named token that is not revoked, found by its sha256.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.database import utc_now
from app.errors import Conflict, NotFound
from app.security import new_token, token_sha256, tokens_equal
from app.tokens.models import RESERVED_NAMES, ApiToken
from app.tokens.schemas import TokenCreate, TokenCreated, TokenRead

MAX_ID = 2**31 - 1
#: last_used_at is written at most this often per token (a write per request would be a
#: database write for every dashboard call).
LAST_USED_RESOLUTION = timedelta(seconds=60)
ROLE_RANK = {"viewer": 0, "operator": 1, "admin": 2}


@dataclass(frozen=True)
class Caller:
    """Who made a request: the token's name and role (token_id None: a bootstrap token)."""

    name: str
    role: str
    token_id: int | None = None

    def may(self, role: str) -> bool:
        """Whether this caller has ``role`` or a stronger one."""
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


def bootstrap_caller(token: str, admin_token: str | None, viewer_token: str | None) -> Caller | None:
    if admin_token is not None and tokens_equal(token, admin_token):
        return Caller("admin", "admin")
    if viewer_token is not None and tokens_equal(token, viewer_token):
        return Caller("viewer", "viewer")
    return None


def named_caller(session: Session, token: str, now: datetime | None = None) -> Caller | None:
    """The named, unrevoked token with this value, or None; records its use (commits)."""
    row = session.scalars(select(ApiToken).where(ApiToken.token_sha256 == token_sha256(token))).first()
    if row is None or row.revoked_at is not None:
        return None
    now = now or utc_now()
    if row.last_used_at is None or now - row.last_used_at >= LAST_USED_RESOLUTION:
        session.execute(update(ApiToken).where(ApiToken.id == row.id).values(last_used_at=now))
        session.commit()
    return Caller(row.name, row.role, row.id)


def identify(session_factory, token: str, admin_token: str | None, viewer_token: str | None) -> Caller | None:
    """Who ``token`` is (bootstrap tokens first, no database call for them), or None."""
    caller = bootstrap_caller(token, admin_token, viewer_token)
    if caller is not None:
        return caller
    with session_factory() as session:
        return named_caller(session, token)


def create_token(session: Session, request: TokenCreate) -> TokenCreated:
    if request.name.strip().lower() in RESERVED_NAMES:
        raise Conflict(f"{request.name!r} is the name of a bootstrap token; choose another")
    token = new_token()
    row = ApiToken(name=request.name, role=request.role, token_sha256=token_sha256(token), created_at=utc_now())
    session.add(row)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise Conflict(f"a token named {request.name!r} already exists")
    return TokenCreated(id=row.id, name=row.name, role=row.role, created_at=row.created_at, token=token)


def list_tokens(session: Session) -> list[TokenRead]:
    return [TokenRead.model_validate(row) for row in session.scalars(select(ApiToken).order_by(ApiToken.id))]


def revoke_token(session: Session, token_id: int) -> None:
    """Revoke a named token (again: nothing changes); it is refused from the next request on."""
    row = session.get(ApiToken, token_id) if 0 < token_id <= MAX_ID else None
    if row is None:
        raise NotFound(f"no token with id {token_id}")
    if row.revoked_at is None:
        row.revoked_at = utc_now()
        session.commit()
