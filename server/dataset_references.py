"""The datasets' own values, the leaderboard's 'data' column: where they come from.

A reference is looked up in ``SOURCES`` in order, and the first source that knows the
dataset wins: first a dataset recorded here, by the collection of the dataset's name
(the statistics of its last build), then the values an operator entered
(``PUT /datasets/{task}/{dataset}/reference``), the fallback for datasets made
elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DatasetReferencePublic,
    DatasetReferenceSet,
)
from trifinger_cluster.policy_interface.protocol.collection_api import DatasetBuildState

from .errors import Invalid, NotFound
from .models import Collection, DatasetBuild, DatasetReference, utcnow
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


class CollectionReferences:
    """A dataset recorded here: the collection named as the dataset, and the statistics
    of its last dataset build (``collection_dataset.py``)."""

    def lookup(self, session: Session, task: str, dataset: str) -> Reference | None:
        row = session.execute(
            select(DatasetBuild.statistics)
            .join(Collection, Collection.id == DatasetBuild.collection_id)
            .where(
                Collection.name == dataset,
                Collection.task == task,
                DatasetBuild.state == DatasetBuildState.READY.value,
            )
        ).first()
        if row is None:
            return None
        statistics: dict[str, float | None] = row[0] or {}
        values = {}
        for metric, key in (("success", "success_rate"), ("return", "mean_return")):
            value = statistics.get(key)
            if value is not None:
                values[metric] = float(value)
        return Reference(values, f"collection {dataset}") if values else None


SOURCES: list[ReferenceSource] = [CollectionReferences(), OperatorReferences()]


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
