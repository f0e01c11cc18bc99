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


def test_0004_keeps_the_alerts_across_its_upgrade_and_downgrade(database_url):
    """0004 (named tokens, silences, who acknowledged): an alert written at 0003 is still there
    at head with no acknowledger, and again after going back down to 0003."""
    from sqlalchemy import text

    downgrade(database_url, "base")
    upgrade(database_url, "0003")
    engine = create_engine(database_url)
    try:
        with engine.begin() as connection:
            connection.execute(text(
                "INSERT INTO devices (id, name, sensor_spec_name, sensors, engine_profile, ingest_token_sha256, "
                "created_at) VALUES (1, 'arm', 'custom', '[]', '{}', 'x', CURRENT_TIMESTAMP)"))
            connection.execute(text(
                "INSERT INTO alerts (device_id, kind, severity, state, sensors, sensors_key, statistic, threshold, "
                "started_t, last_seen_t, started_at, last_seen_at, acknowledged_at, summary) VALUES (1, 'rising', "
                "'warning', 'firing', '[\"a\"]', 'a', 3.0, 2.5, 0, 1, CURRENT_TIMESTAMP, CURRENT_TIMESTAMP, "
                "CURRENT_TIMESTAMP, 'arm: rising')"))
        upgrade(database_url)
        with engine.connect() as connection:
            row = connection.execute(text("SELECT summary, acknowledged_by, acknowledge_comment FROM alerts")).one()
            assert tuple(row) == ("arm: rising", None, None)
            assert {"api_tokens", "silences"} <= set(inspect(connection).get_table_names())
        downgrade(database_url, "0003")
        with engine.connect() as connection:
            assert connection.execute(text("SELECT summary FROM alerts")).scalar_one() == "arm: rising"
            assert not {"api_tokens", "silences"} & set(inspect(connection).get_table_names())
            assert "acknowledged_by" not in {c["name"] for c in inspect(connection).get_columns("alerts")}
    finally:
        engine.dispose()
    upgrade(database_url)


def test_0007_adds_evidence_and_the_new_kinds_and_goes_back(database_url):
    """0007 (alert evidence, the residual and reading-check kinds): an alert written at 0006 is
    still there at head with no evidence; a 'stuck' alert with evidence can be stored, an unknown
    kind cannot, and the open-alert key is still unique (SQLite's batch copy keeps the partial
    index); back at 0006 the 'stuck' alert is gone, the 'rising' one stays, and 'stuck' is refused."""
    import pytest
    from sqlalchemy import text
    from sqlalchemy.exc import IntegrityError

    def insert_alert(connection, kind, state="firing", sensors_key="a", evidence=None):
        columns = ("device_id, kind, severity, state, sensors, sensors_key, statistic, threshold, started_t, "
                   "last_seen_t, started_at, last_seen_at, summary")
        values = (f"1, '{kind}', 'warning', '{state}', '[\"a\"]', '{sensors_key}', 3.0, 2.5, 0, 1, "
                  "CURRENT_TIMESTAMP, CURRENT_TIMESTAMP, 'arm: " + kind + "'")
        if evidence is not None:
            columns, values = columns + ", evidence", values + f", '{evidence}'"
        connection.execute(text(f"INSERT INTO alerts ({columns}) VALUES ({values})"))

    downgrade(database_url, "base")
    upgrade(database_url, "0006")
    engine = create_engine(database_url)
    try:
        with engine.begin() as connection:
            connection.execute(text(
                "INSERT INTO devices (id, name, sensor_spec_name, sensors, engine_profile, ingest_token_sha256, "
                "created_at) VALUES (1, 'arm', 'custom', '[]', '{}', 'x', CURRENT_TIMESTAMP)"))
            insert_alert(connection, "rising")
        upgrade(database_url)
        assert schema_diff(database_url) == []
        with engine.begin() as connection:
            assert tuple(connection.execute(text("SELECT kind, evidence FROM alerts")).one()) == ("rising", None)
            insert_alert(connection, "stuck", evidence="a: reading constant for 180 s")
        for kind, key in (("bogus", "b"), ("stuck", "a")):  # an unknown kind; a second open 'stuck' of a
            with pytest.raises(IntegrityError), engine.begin() as connection:
                insert_alert(connection, kind, sensors_key=key)
        with engine.connect() as connection:
            rows = connection.execute(text("SELECT kind, evidence FROM alerts ORDER BY id")).all()
            assert [tuple(row) for row in rows] == [("rising", None), ("stuck", "a: reading constant for 180 s")]
        downgrade(database_url, "0006")
        with engine.connect() as connection:
            assert connection.execute(text("SELECT kind FROM alerts")).scalars().all() == ["rising"]
            assert "evidence" not in {c["name"] for c in inspect(connection).get_columns("alerts")}
        with pytest.raises(IntegrityError), engine.begin() as connection:
            insert_alert(connection, "stuck", sensors_key="c")
        with pytest.raises(IntegrityError), engine.begin() as connection:  # the open key, unique again at 0006
            insert_alert(connection, "rising")
    finally:
        engine.dispose()
    upgrade(database_url)
