#!/bin/sh
# Wait for the database, apply the migrations, then serve.
set -eu
tries=0
until trifinger-cluster db upgrade; do
    tries=$((tries + 1))
    if [ "$tries" -ge 30 ]; then
        echo "database not reachable at TRIFINGER_DATABASE_URL after $tries tries" >&2
        exit 1
    fi
    sleep 2
done
exec trifinger-cluster serve --host 0.0.0.0 --port 8000
