"""docker-compose.yml is kept right by care (no Docker engine runs here): what it passes
and runs must exist in the code it starts."""

from __future__ import annotations

import re
from pathlib import Path

from app.cli import build_parser
from app.config import ENV_PREFIX, Settings

COMPOSE = Path(__file__).resolve().parents[1] / "docker-compose.yml"


def test_every_variable_the_compose_file_sets_is_a_setting():
    text = COMPOSE.read_text()
    variables = set(re.findall(rf"^\s+({ENV_PREFIX}[A-Z0-9_]+):", text, flags=re.MULTILINE))
    assert f"{ENV_PREFIX}DATABASE_URL" in variables  # the pattern finds what is there
    fields = {f"{ENV_PREFIX}{name.upper()}" for name in Settings.model_fields}
    assert sorted(variables - fields) == []


def test_the_compose_services_run_commands_of_the_cli():
    text = COMPOSE.read_text()
    commands = re.findall(r'command: \["hordewatch", "([a-z-]+)"', text)
    assert "worker" in commands
    subcommands = build_parser()._subparsers._group_actions[0].choices
    assert set(commands) <= set(subcommands)
    # the server and the workers share one database and one learner mode
    assert re.search(rf"{ENV_PREFIX}LEARNERS: external", text)
