"""HTTP routes of the server; thin: each calls a service."""
