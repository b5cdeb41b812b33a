"""Durable storage of the monitoring service: SQLAlchemy 2 models, engines, repositories
and Alembic migrations. SQLite by default, PostgreSQL for real deployments."""
