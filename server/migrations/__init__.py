"""Alembic migrations of the server database; run them with ``server/migrate.py``."""
