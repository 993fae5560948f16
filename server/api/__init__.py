"""HTTP routes of the server; thin: each calls a service.

``router`` is every route, put together here once: the API under ``API_PREFIX`` (the
prefix is written nowhere else), and beside it the few routes a browser or a probe
expects at the root (the dashboard's pages, ``/healthz``, ``/readyz``).
"""

from __future__ import annotations

from fastapi import APIRouter

from trifinger_cluster.policy_interface.protocol.names import API_PREFIX

from . import (
    benchmark_setup,
    campaigns,
    collections,
    dashboard,
    evaluations,
    internal,
    jobs,
    leaderboards,
    operators,
    robots,
)

api = APIRouter(prefix=API_PREFIX)
api.include_router(jobs.router)
api.include_router(evaluations.router)
api.include_router(campaigns.router)
api.include_router(collections.router)
api.include_router(leaderboards.router)
api.include_router(benchmark_setup.router)
api.include_router(robots.router)
api.include_router(internal.router)
api.include_router(operators.router)
api.include_router(dashboard.router)

router = APIRouter()
router.include_router(api)
router.include_router(robots.health)
router.include_router(dashboard.pages)

__all__ = ["router"]
