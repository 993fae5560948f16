"""The contract between the researcher's client, the server and the robot workers.

Every name that crosses a process boundary is declared here once and imported by both
sides: job states, task and clock names, the API prefix, the Celery task and queue names
(:mod:`.names`), and the request and response models of the HTTP API (the ``*_api``
modules). Nothing here imports anything of the project outside ``policy_interface``
(the task constants), so the client can use it without the server or the worker
installed.

This ``__init__`` imports nothing, so that ``import trifinger_cluster.policy_interface``
inside a policy never pulls pydantic in.
"""
