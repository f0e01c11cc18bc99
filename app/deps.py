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
from app.security import tokens_equal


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

_bearer = HTTPBearer(auto_error=False, description="The admin token (or the viewer token, to read).")
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _refuse(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"})


def _given_token(credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None:
        raise _refuse("missing credentials: send 'Authorization: Bearer <token>'")
    return credentials.credentials


def require_admin(runtime: RuntimeDep, credentials: BearerDep) -> None:
    token = _given_token(credentials)
    if runtime.admin_token is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail="no admin token is configured on the server")
    if not tokens_equal(token, runtime.admin_token):
        raise _refuse("invalid admin token")


def require_reader(runtime: RuntimeDep, credentials: BearerDep) -> None:
    token = _given_token(credentials)
    for accepted in (runtime.admin_token, runtime.viewer_token):
        if accepted is not None and tokens_equal(token, accepted):
            return
    raise _refuse("invalid token: reading needs the admin or the viewer token")


AdminDep = Depends(require_admin)
ReaderDep = Depends(require_reader)


# Query parameters shared by the time-series routes (device time t, seq paging).
StartQuery = Annotated[float | None, Query(description="Earliest device time t (inclusive).")]
EndQuery = Annotated[float | None, Query(description="Latest device time t (inclusive).")]
AfterSeqQuery = Annotated[int | None, Query(description="Only after this seq (paging: pass next_after_seq).")]
LimitQuery = Annotated[int, Query(ge=1, le=10_000, description="Most rows returned.")]
