"""Typed dependencies: the session, the runtime and its parts, and who is calling."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from app.config import Settings
from app.ingest.service import IngestHub
from app.learning.pool import LearnerPool
from app.runtime import Runtime
from app.tokens.service import Caller, identify


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def get_settings_dep(runtime: RuntimeDep) -> Settings:
    return runtime.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


def get_session(runtime: RuntimeDep) -> Iterator[Session]:
    with runtime.session_factory() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def get_learners(runtime: RuntimeDep) -> LearnerPool:
    return runtime.learners


LearnersDep = Annotated[LearnerPool, Depends(get_learners)]


def get_ingest_hub(runtime: RuntimeDep) -> IngestHub:
    return runtime.ingest


IngestHubDep = Annotated[IngestHub, Depends(get_ingest_hub)]

_bearer = HTTPBearer(auto_error=False, description="An API token: the bootstrap admin token, the viewer token, "
                     "or a named token (POST /api/tokens) with its role.")
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _refuse(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"})


def _given_token(credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None:
        raise _refuse("missing credentials: send 'Authorization: Bearer <token>'")
    return credentials.credentials


def caller_for(runtime: Runtime, credentials: HTTPAuthorizationCredentials | None) -> Caller:
    """Who holds the bearer token (any role); 401 if nobody does (unknown or revoked)."""
    token = _given_token(credentials)
    caller = identify(runtime.session_factory, token, runtime.admin_token, runtime.viewer_token)
    if caller is None:
        raise _refuse("invalid token (unknown or revoked)")
    return caller


def _requiring(role: str, what: str):
    def require(request: Request, runtime: RuntimeDep, credentials: BearerDep) -> Caller:
        # Once per request: a router's reader requirement and its route's admin one share it.
        caller = getattr(request.state, "caller", None)
        if caller is None:
            caller = request.state.caller = caller_for(runtime, credentials)
        if not caller.may(role):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                detail=f"{what} needs the {role} role; token {caller.name!r} is {caller.role}")
        return caller
    require.__name__ = f"require_{role}"
    return require


#: Any valid token (admin, operator or viewer).
require_reader = _requiring("viewer", "reading")
#: operator or admin: acknowledge, silences.
require_operator = _requiring("operator", "this action")
#: admin only: devices, tokens, baselines, everything else that changes state.
require_admin = _requiring("admin", "this action")

AdminDep = Depends(require_admin)
OperatorDep = Depends(require_operator)
ReaderDep = Depends(require_reader)
#: The caller, for routes that record who acted (e.g. ``caller: OperatorCaller``).
AdminCaller = Annotated[Caller, AdminDep]
OperatorCaller = Annotated[Caller, OperatorDep]
ReaderCaller = Annotated[Caller, ReaderDep]


# Query parameters shared by the time-series routes (device time t, seq paging).
StartQuery = Annotated[float | None, Query(description="Earliest device time t (inclusive).")]
EndQuery = Annotated[float | None, Query(description="Latest device time t (inclusive).")]
AfterSeqQuery = Annotated[int | None, Query(description="Only after this seq (paging: pass next_after_seq).")]
LimitQuery = Annotated[int, Query(ge=1, le=10_000, description="Most rows returned.")]
