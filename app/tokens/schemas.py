from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.tokens.models import NAME_MAX_CHARS, ROLES

Role = Literal[ROLES]


class TokenCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=NAME_MAX_CHARS, pattern=r"^[^\x00-\x1f\x7f]*$",
                      description="Unique; recorded as who acknowledged or silenced. "
                                  "'admin' and 'viewer' are the bootstrap tokens' names.")
    role: Role = Field(description="admin: everything; operator: read, acknowledge, silences; viewer: read.")


class TokenRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    role: Role
    created_at: datetime
    revoked_at: datetime | None = Field(description="When it was revoked (it answers 401 since); null: valid.")
    last_used_at: datetime | None = Field(description="Last accepted call (updated at most once a minute).")


class TokenCreated(BaseModel):
    id: int
    name: str
    role: Role
    created_at: datetime
    token: str = Field(description="The bearer token, shown this once only (stored as its sha256).")
