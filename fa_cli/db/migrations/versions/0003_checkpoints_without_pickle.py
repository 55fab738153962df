"""Checkpoints without pickle: every stored checkpoint in the old format is converted.

The old format (fa until revision 0002) held SB3's ``model.zip``, whose data
section carries cloudpickled objects, and two pickles (``vecnormalize.pkl``,
``rng.pkl``): reading one could run code from the database. Each such blob is
rewritten in format 2 (tensors read with ``weights_only=True`` and JSON; see
:mod:`fa_cli.checkpoints.format`) by :func:`fa_cli.checkpoints.format.convert_legacy`, which
runs nothing from it, and its ``size`` and ``sha256`` are updated. Rows are read
a few at a time, so memory holds a few blobs, not the table. A blob that cannot
be converted safely (a pickle naming anything outside the short list the
converter knows, a truncated file) is left as it was and named on stderr; a
resume or render then refuses it with one line.

Forward only: fa never downgrades; the backup copy made before an upgrade is the way back.

Revision ID: 0003
Revises: 0002
"""

import sys

from alembic import op

from fa_cli.checkpoints.legacy import convert_legacy_checkpoints

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    result = convert_legacy_checkpoints(op.get_bind(), batch=8)
    if result.converted:
        print(
            f"fa: converted {result.converted} checkpoint(s) to the format without pickle "
            f"({result.bytes_before / 1e6:.1f} MB -> {result.bytes_after / 1e6:.1f} MB)",
            file=sys.stderr,
        )
    for line in result.failed:
        print(f"fa: checkpoint left unconverted, and refused when read: {line}", file=sys.stderr)
