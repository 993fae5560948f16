"""The datasets' own values, the leaderboard's 'data' column: where they come from.

A reference is looked up in ``SOURCES`` in order, and the first source that knows the
dataset wins. Today there is one source, the values an operator entered
(``PUT /datasets/{task}/{dataset}/reference``). A source computed from the cluster's own
data-collection campaigns goes in front of it, so that a dataset recorded here is
described by its recording, and an operator's value is the fallback for datasets made
elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DatasetReferencePublic,
    DatasetReferenceSet,
)

from .errors import Invalid, NotFound
from .models import DatasetReference, utcnow
from .upsert import upsert


@dataclass(frozen=True)
class Reference:
    #: metric ("success", "return") -> the dataset's mean
    values: dict[str, float]
    source: str


class ReferenceSource(Protocol):
    def lookup(self, session: Session, task: str, dataset: str) -> Reference | None: ...


class OperatorReferences:
    """Values an operator entered, e.g. from the dataset's published statistics."""

    def lookup(self, session: Session, task: str, dataset: str) -> Reference | None:
        row = session.get(DatasetReference, (task, dataset))
        return None if row is None else Reference(dict(row.values), row.source)


SOURCES: list[ReferenceSource] = [OperatorReferences()]


def reference_for(session: Session, task: str, dataset: str) -> Reference | None:
    for source in SOURCES:
        reference = source.lookup(session, task, dataset)
        if reference is not None:
            return reference
    return None


def set_reference(
    session: Session, operator: str, task: str, dataset: str, request: DatasetReferenceSet
) -> DatasetReference:
    values = {
        metric: value
        for metric, value in (("success", request.success), ("return", request.return_))
        if value is not None
    }
    if not values:
        raise Invalid("give the dataset's success rate, its mean return, or both")
    upsert(
        session,
        DatasetReference,
        {
            "task": task,
            "dataset": dataset,
            "values": values,
            "source": f"operator: {operator}",
            "note": request.note,
            "updated_at": utcnow(),
        },
    )
    return get_reference(session, task, dataset)


def get_reference(session: Session, task: str, dataset: str) -> DatasetReference:
    row = session.get(DatasetReference, (task, dataset))
    if row is None:
        raise NotFound(f"no reference values for dataset {dataset!r} of task {task!r}")
    return row


def reference_public(row: DatasetReference) -> DatasetReferencePublic:
    return DatasetReferencePublic(
        task=row.task,
        dataset=row.dataset,
        values=dict(row.values),
        source=row.source,
        note=row.note,
        updated_at=row.updated_at,
    )
