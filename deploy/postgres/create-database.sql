-- The role and database of trifinger-cluster on PostgreSQL 15 (Debian's postgresql
-- package). Run as the postgres superuser, the password in a psql variable:
--   sudo -u postgres psql -v ON_ERROR_STOP=1 -v password="$DB_PASSWORD" \
--       -f deploy/postgres/create-database.sql
-- The role owns the database, so it may create tables in its public schema (since
-- PostgreSQL 15 only the database owner may); the migrations (`trifinger-cluster db
-- upgrade`) create everything else.
CREATE ROLE trifinger LOGIN PASSWORD :'password';
CREATE DATABASE trifinger OWNER trifinger ENCODING 'UTF8' TEMPLATE template0;
