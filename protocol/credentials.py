"""Who is who on the router: per-cell user/password files in zenoh's dictionary format.

Each cell has one users file, `$XDG_STATE_HOME/workcell/<cell>/users` (default
`~/.local/state/workcell/<cell>/users`), made on first use by `workcell router`,
`workcell up` or `workcell acl`, readable by its owner only (mode 0600, in a 0700
directory), never in the repository.  One line per role, `<role>@<cell>:<password>`:
the file *is* zenoh's `transport/auth/usrpwd/dictionary_file` for the router, and a
client takes its own line from it (or from a file holding only that line, as a compose
secret does).  User names carry the cell, so several cells can share one router, each
with its own passwords.

Why a file and not an environment variable: environment variables leak into `ps e`,
core dumps and every child process; a 0600 file does not.
"""

from __future__ import annotations

import logging
import os
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

USERS_FILE = "users"
PASSWORD_BYTES = 24
"""Random bytes per password (`secrets.token_urlsafe`: 32 characters)."""


@dataclass(frozen=True, slots=True)
class Credentials:
    """One party's zenoh user/password (`transport/auth/usrpwd: {user, password}`)."""

    user: str
    password: str

    def __repr__(self) -> str:  # never print a password into a log
        return f"Credentials(user={self.user!r}, password=***)"


def user_name(cell: str, role: str) -> str:
    """The router's name for `role` of `cell`: `<role>@<cell>`, e.g. `vision@rm501`."""
    return f"{role}@{cell}"


def state_dir() -> Path:
    """`$XDG_STATE_HOME/workcell` (default `~/.local/state/workcell`)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "workcell"


def users_file(cell: str) -> Path:
    """The default users file of one cell."""
    return state_dir() / cell / USERS_FILE


def parse_users(text: str, where: str) -> dict[str, str]:
    """`user:password` lines (blank lines and `#` comments skipped) → {user: password}.

    Raises:
        ValueError: a line without `:`, an empty user or password, or a user twice.
    """
    users: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{where}:{number}: expected user:password")
        if user in users:
            raise ValueError(f"{where}:{number}: user {user!r} appears twice")
        users[user] = password
    return users


def format_users(users: Mapping[str, str]) -> str:
    """{user: password} → the dictionary file's text."""
    return "".join(f"{user}:{password}\n" for user, password in users.items())


def read_users(path: Path) -> dict[str, str]:
    """Read a users file; warns if others may read it.

    Raises:
        OSError: it cannot be read.
        ValueError: it is malformed.
    """
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s is readable by others (mode %o); chmod 600 it", path, mode & 0o777)
    return parse_users(path.read_text(), str(path))


def write_private(path: Path, text: str, *, exclusive: bool = False) -> bool:
    """Write `text` to `path` with mode 0600 from the start (parent made 0700 if missing).

    Args:
        exclusive: only if the file does not exist yet (atomic: of two processes making a
            cell's file at once, one wins and the other reads its file).

    Returns:
        False if `exclusive` and the file existed (nothing written).
    """
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if exclusive else os.O_TRUNC)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        os.fchmod(fd, 0o600)  # an existing file keeps its old mode through O_TRUNC
        f.write(text)
    return True


def ensure_users(path: Path, cell: str, roles: Iterable[str]) -> dict[str, str]:
    """The cell's users, made with fresh random passwords on first use; missing roles added.

    Raises:
        OSError, ValueError: as `read_users`.
    """
    wanted = [user_name(cell, role) for role in roles]
    fresh = {user: secrets.token_urlsafe(PASSWORD_BYTES) for user in wanted}
    if write_private(path, format_users(fresh), exclusive=True):
        log.info("made the credentials of cell %r in %s", cell, path)
        return fresh
    users = read_users(path)
    missing = {user: fresh[user] for user in wanted if user not in users}
    if missing:  # a role added since the file was made
        users |= missing
        write_private(path, format_users(users))
        log.info("added %s to %s", ", ".join(missing), path)
    return users


def credentials_from(path: Path, user: str) -> Credentials:
    """One user's credentials from a users file (the cell's, or a one-line secret).

    Raises:
        OSError: the file cannot be read.
        ValueError: it is malformed or has no line for `user`.
    """
    users = read_users(path)
    if user not in users:
        raise ValueError(f"{path} has no password for user {user!r}")
    return Credentials(user, users[user])
