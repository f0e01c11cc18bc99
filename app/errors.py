"""What a service raises when it cannot do what it was asked: domain errors, not HTTP.

Services raise these with a ``detail`` for the caller; the HTTP layer (``app.main``) maps
each class to its status and answers ``{"detail": ...}``. Other callers (the fleet worker)
catch them as they are. The classes are named for what happened, not for a status code.
"""

from __future__ import annotations


class ServiceError(Exception):
    """A request a service refuses or could not complete; ``detail`` says why, for the caller."""

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class NotFound(ServiceError):
    """What the request names does not exist (a device, sensor, alert, silence, token, baseline...)."""


class Conflict(ServiceError):
    """The request clashes with the current state: a name taken, a learner not running yet or
    refusing the request."""


class Unavailable(ServiceError):
    """Nobody could serve the request now (no worker took it); it was not done and will not be."""


class TimedOut(ServiceError):
    """The request was taken but not finished within its bound; it may still complete."""


class Invalid(ServiceError):
    """What the request says breaks a rule its schema cannot express (a query's sensor name, a
    silence's matchers, an engine profile): ``errors`` in FastAPI's validation shape, each
    ``{"type", "loc", "msg", "input"}`` with ``loc`` naming where in the request."""

    def __init__(self, errors: list[dict]):
        super().__init__("; ".join(str(error["msg"]) for error in errors))
        self.errors = errors
