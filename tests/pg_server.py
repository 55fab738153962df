"""A PostgreSQL server of the tests' own: started from the installed binaries, run as the postgres user.

The PostgreSQL tests use it when ``FA_TEST_PG_URL`` names no server, so the suite skips
nothing on a machine with PostgreSQL installed; the fault tests stop and restart one of
these, which disturbs nobody else's server.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def why_no_private_server() -> str | None:
    """None when a private server can be started here, else the reason it cannot."""
    if os.geteuid() != 0 or shutil.which("runuser") is None:
        return "a private PostgreSQL server needs root (to run it as the postgres user)"
    if shutil.which("pg_config") is None and not Path("/usr/lib/postgresql").is_dir():
        return "PostgreSQL is not installed (no pg_config, no /usr/lib/postgresql)"
    return None


def _bindir() -> Path:
    if shutil.which("pg_config"):
        found = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True).stdout.strip()
        if found and (Path(found) / "initdb").exists():
            return Path(found)
    versions = sorted(Path("/usr/lib/postgresql").glob("*/bin"), key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0)
    if not versions:
        raise FileNotFoundError("no PostgreSQL binaries under /usr/lib/postgresql")
    return versions[-1]


class PrivateServer:
    """A PostgreSQL server in a temporary folder on a free port, trust auth on loopback."""

    def __init__(self) -> None:
        self.bin = _bindir()
        self.dir = Path(tempfile.mkdtemp(prefix="fa_pg_"))
        self.port = free_port()
        shutil.chown(self.dir, "postgres", "postgres")
        self._as_postgres(str(self.bin / "initdb"), "-D", str(self.dir / "data"), "--auth=trust", "-U", "postgres")

    def _as_postgres(self, *cmd: str) -> None:
        subprocess.run(["runuser", "-u", "postgres", "--", *cmd], check=True, capture_output=True, timeout=120)

    def start(self) -> None:
        self._as_postgres(str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-l", str(self.dir / "log"), "-w",
                          "-o", f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1", "start")

    def stop(self) -> None:
        self._as_postgres(str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-m", "fast", "-w", "stop")

    def sql(self, *statements: str) -> None:
        """Each statement in its own transaction, all in one session."""
        args = [a for st in statements for a in ("-c", st)]
        subprocess.run(["psql", "-X", "-q", "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres", "-d", "postgres", *args],
                       check=True, capture_output=True, timeout=60)

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def remove(self) -> None:
        with contextlib.suppress(Exception):
            self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


def start_private_server() -> PrivateServer:
    """Create and start one.

    :raises RuntimeError: with the reason, when none can be started here
    """
    reason = why_no_private_server()
    if reason:
        raise RuntimeError(reason)
    try:
        server = PrivateServer()
        server.start()
    except (subprocess.CalledProcessError, FileNotFoundError, KeyError, LookupError) as exc:
        raise RuntimeError(f"cannot start a private PostgreSQL server: {exc}") from exc
    return server
