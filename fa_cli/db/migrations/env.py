"""Alembic's entry point: run the revisions on the connection fa passes in.

fa never runs Alembic on a URL of its own (``alembic upgrade`` from a shell);
``fa upgrade`` or any writing command does it, inside fa's write transaction.
"""

from alembic import context

connection = context.config.attributes["connection"]
context.configure(connection=connection, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
