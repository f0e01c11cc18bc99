"""Where the shared real recordings are: read by path, never copied into this repository.

The first of: ``$HORDEWATCH_SHARED_DATA``; ``../shared/data`` beside the repository (the
layout the recordings ship in); ``/work/shared/data`` (this machine's copy, which a clone made
elsewhere, as CI makes one, still finds). Tests that need a recording fail, never skip, when
it is in none of them: CI has it.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def shared_data_candidates() -> list[Path]:
    """The folders searched, in order."""
    from_environment = os.environ.get("HORDEWATCH_SHARED_DATA")
    return ([Path(from_environment)] if from_environment else []) + [
        REPO.parent / "shared" / "data", Path("/work/shared/data")]


def shared_data_file(*parts: str) -> Path:
    """The first candidate folder's ``parts`` that exists (else the first candidate's, to be named
    in the error of whoever opens it)."""
    candidates = [folder.joinpath(*parts) for folder in shared_data_candidates()]
    return next((path for path in candidates if path.is_file()), candidates[0])


#: The UR3 CobotOps recording (see its README in the shared data folder).
UR3_COBOTOPS = shared_data_file("ur3-cobotops", "ur3-cobotops.csv")
