"""Alembic on SQLite and Postgres: head is exactly the models' schema; down and up again work."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, inspect

from app.migrations import downgrade, head_revision, upgrade
from app.models import Base


def schema_diff(database_url: str) -> list:
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            return compare_metadata(context, Base.metadata)
    finally:
        engine.dispose()


def table_names(database_url: str) -> set[str]:
    engine = create_engine(database_url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_upgrade_from_empty_gives_the_models_schema_and_round_trips(database_url):
    assert table_names(database_url) == set()
    upgrade(database_url)
    assert schema_diff(database_url) == []
    assert table_names(database_url) == set(Base.metadata.tables) | {"alembic_version"}

    downgrade(database_url, "base")
    assert table_names(database_url) - {"alembic_version"} == set()
    upgrade(database_url)
    assert schema_diff(database_url) == []
    engine = create_engine(database_url)
    with engine.connect() as connection:
        assert MigrationContext.configure(connection).get_current_revision() == head_revision()
    engine.dispose()
