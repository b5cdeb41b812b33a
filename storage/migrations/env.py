"""Alembic environment: runs on SQLite and PostgreSQL with scourwatch's engine settings."""

from __future__ import annotations

from alembic import context
from sqlalchemy import text

from storage.db import is_sqlite, make_engine
from storage.models import Base

#: the PostgreSQL advisory lock key migrations hold (any constant shared by every release)
MIGRATION_LOCK_KEY = 0x5C0A_0001

config = context.config
target_metadata = Base.metadata


def run_migrations_offline() -> None:
    url = config.get_main_option("sqlalchemy.url")
    context.configure(url=url, target_metadata=target_metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    url = str(config.get_main_option("sqlalchemy.url"))
    engine = make_engine(url, write=True)
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection,
                target_metadata=target_metadata,
                render_as_batch=is_sqlite(url),
                transaction_per_migration=False,
                # SQLite's DDL is transactional too (the engine sends BEGIN itself): the whole
                # run, its version read included, is one BEGIN IMMEDIATE transaction, so two
                # runs at once serialise. Alembic's SQLite default (False) had committed each
                # statement, and a second `db upgrade` on a new file had failed on creating
                # the tables the first had just created.
                transactional_ddl=True,
            )
            with context.begin_transaction():
                if not is_sqlite(url):
                    # one migration run at a time: a second `db upgrade` (or `serve --upgrade`
                    # of another replica) waits here, then finds the schema migrated; two at
                    # once had failed on creating the same tables. On SQLite the
                    # BEGIN IMMEDIATE of the transaction serialises them.
                    connection.execute(
                        text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY}
                    )
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
