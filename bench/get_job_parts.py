"""Where the server CPU of ``GET /api/v1/jobs/{id}`` goes, part by part, in-process (no
HTTP, no uvicorn, no thread hop): the same calls the route makes, on the same database as
``bench/api_throughput.py`` (10,000 jobs of 50 users, SQLite), timed with the thread's
CPU clock over random jobs of their owners. Beside ``api_throughput.py``'s ``/healthz``
floor (uvicorn, routing, the thread hop, JSON) this splits the request's CPU into the
framework's and ours.

    python bench/get_job_parts.py [--jobs 10000] [--requests 3000]
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from pathlib import Path

from fastapi.security import HTTPAuthorizationCredentials

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
import api_throughput

from trifinger_cluster.server import jobs as job_service
from trifinger_cluster.server.api.deps import user_of
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.settings import ServerSettings

PARTS = (
    "read session opened",
    "token check (hash, token and user rows)",
    "the job (by id, owner's or visible)",
    "public view (attempts, queue position)",
    "JSON of the answer",
    "read session closed",
)


def measure(db: Database, settings: ServerSettings, sample: list[tuple[str, int]]) -> list[float]:
    """CPU ms per request of each part, averaged over ``sample``."""
    totals = [0.0] * len(PARTS)
    for token, job_id in sample:
        credentials = HTTPAuthorizationCredentials(scheme="Bearer", credentials=token)
        marks = [time.thread_time()]
        with db.read() as session:
            marks.append(time.thread_time())
            user = user_of(session, credentials, settings)
            marks.append(time.thread_time())
            job = job_service.get_job(session, user, job_id)
            marks.append(time.thread_time())
            public = job_service.job_public(job, job_service.QueueSnapshot(session), settings)
            marks.append(time.thread_time())
            public.model_dump_json()
            marks.append(time.thread_time())
        marks.append(time.thread_time())
        for index in range(len(PARTS)):
            totals[index] += marks[index + 1] - marks[index]
    return [total / len(sample) * 1000 for total in totals]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=10_000)
    parser.add_argument("--requests", type=int, default=3000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-get-parts-") as tmp:
        url = f"sqlite:///{tmp}/jobs.db"
        fixture = api_throughput.fill_api_db(url, args.jobs, 2, seed=1)
        settings = ServerSettings(database_url=url, token_pepper=api_throughput.PEPPER)
        db = Database(url)
        owned = [(fixture.tokens[u], j) for u, jobs in fixture.jobs.items() for j, _ in jobs]
        rng = random.Random(0)
        sample = [rng.choice(owned) for _ in range(args.requests)]
        measure(db, settings, sample)  # warm-up: statement caches, imports
        parts = measure(db, settings, sample)
        db.dispose()
    print(
        f"GET /jobs/{{id}} in-process, {args.jobs} jobs, {args.requests} requests "
        "(thread CPU ms per request):"
    )
    for name, value in zip(PARTS, parts, strict=True):
        print(f"  {name}: {value:.3f} ms")
    print(f"  total, ours without HTTP: {sum(parts):.3f} ms")
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
