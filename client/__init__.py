"""`trifinger-submit` CLI and Python client. Built in issue 5."""
