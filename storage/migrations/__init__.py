"""Alembic migration scripts of the scourwatch database."""
