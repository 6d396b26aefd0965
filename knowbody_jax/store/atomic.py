"""Race-free file creation for the stores.

Two processes may create the same store at once. Every file is therefore
built under a unique temporary name in its final directory and then put in
place in one atomic step:

- ``write_text_atomic``: ``os.replace`` (last writer wins; used for the
  marker, whose content is the same for every writer);
- ``create_sqlite_exclusive``: ``os.link`` (first writer wins, the others
  open the winner's database), so no process ever sees a half-made schema
  or an empty file under the final name.
"""

from __future__ import annotations

import os
import secrets
import sqlite3
from collections.abc import Callable
from pathlib import Path

__all__ = ["fsync_dir", "schema_facts", "write_text_atomic", "create_sqlite_exclusive", "connect", "check_database_file", "SQLITE_MAGIC"]

SQLITE_MAGIC = b"SQLite format 3\x00"


def _tmp_name(path: Path) -> Path:
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp"


def fsync_dir(path: Path) -> None:
    """fsync a directory (so a rename into it is durable); a no-op where the
    platform has no directory file descriptors."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to a unique temporary file beside ``path``, fsync it and
    ``os.replace`` it into place (readers see the old or the new file, whole)."""
    path = Path(path)
    tmp = _tmp_name(path)
    try:
        fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)


def connect(path: str | os.PathLike, *, readonly: bool = False, timeout_s: float = 30.0) -> sqlite3.Connection:
    """A connection in autocommit mode with ``busy_timeout`` set before any
    other statement; ``readonly`` opens the URI ``file:...?mode=ro`` (it
    never writes the database, and never creates it)."""
    path = Path(path)
    if readonly:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=timeout_s,
                               isolation_level=None)
    else:
        conn = sqlite3.connect(str(path), timeout=timeout_s, isolation_level=None)
    conn.execute(f"PRAGMA busy_timeout={int(timeout_s * 1000)}")
    return conn


def create_sqlite_exclusive(path: str | os.PathLike, init: Callable[[sqlite3.Connection], None]) -> bool:
    """Create the database at ``path`` unless it exists; True if this call made it.

    ``init`` builds the schema on a connection to a private temporary file
    (WAL mode is set there: it is persistent, so openers of the final file
    never need the exclusive lock that changing the journal mode takes).
    The finished file is linked to ``path``; if another process linked
    first, ours is discarded and the caller opens theirs.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        return False
    tmp = _tmp_name(path)
    try:
        os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        conn = sqlite3.connect(str(tmp), isolation_level=None)
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            init(conn)
        finally:
            conn.close()
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        fsync_dir(path.parent)
        return True
    finally:
        for p in (tmp, Path(str(tmp) + "-wal"), Path(str(tmp) + "-shm")):
            if p.exists():
                p.unlink()


def check_database_file(path: str | os.PathLike, what: str, error: type[Exception]) -> None:
    """Raise ``error`` (one line: what the file is, what to do) unless ``path``
    starts with SQLite's header; an empty or foreign file is never adopted."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{path} is a directory, not a {what}")
    with open(path, "rb") as f:
        head = f.read(len(SQLITE_MAGIC))
    if not head:
        raise error(f"{path} is an empty file (0 bytes), not a {what}; it was left as it is "
                    "(remove it, or point to the right file)")
    if head != SQLITE_MAGIC:
        raise error(f"{path} is not an SQLite database, so not a {what}; it was left as it is")


def schema_facts(conn: sqlite3.Connection, required) -> tuple[set, list, str, str | None]:
    """What a database holds, for a store's refusal messages: (its tables,
    the ``required`` tables it lacks, a phrase naming what it is, and the
    ``meta`` table's ``format`` value or None)."""
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    missing = [t for t in required if t not in tables]
    what = "an empty SQLite database" if not tables else f"a database with tables {sorted(tables)[:6]}"
    fmt = None
    if not missing:
        row = conn.execute("SELECT value FROM meta WHERE key='format'").fetchone()
        fmt = None if row is None else row[0]
    return tables, missing, what, fmt
