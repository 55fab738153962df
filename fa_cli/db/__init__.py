"""The database: its tables, opening a store, backups and the Alembic migrations."""
