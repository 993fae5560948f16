"""Insert-or-update of one row, atomic on SQLite and PostgreSQL.

Reading a row and then inserting it races with a concurrent request doing the same: on
PostgreSQL the second insert fails on the primary key. ``INSERT ... ON CONFLICT DO
UPDATE`` (both databases have it) makes a definition that two operators send at once end
with the last one's values, never with a 500.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import inspect
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import DeclarativeBase, Session


def upsert(session: Session, model: type[DeclarativeBase], values: dict[str, Any]) -> None:
    """Insert ``values`` as a row of ``model``, or update the row with its primary key."""
    keys = [column.name for column in inspect(model).primary_key]
    dialect = session.get_bind().dialect.name
    insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
    statement = insert(model).values(**values)
    statement = statement.on_conflict_do_update(
        index_elements=keys, set_={k: v for k, v in values.items() if k not in keys}
    )
    session.execute(statement)
    session.expire_all()
