"""The trifinger-cluster web API (FastAPI), database and dispatcher. Built in issue 4."""
