"""Token files: the shared secret a client must send in its hello (SPEC.md 6), read the way
OpenSSH reads a private key: refused when anyone but its owner may read it."""
from __future__ import annotations

import os
import stat
from pathlib import Path


def read_token_file(path: str | os.PathLike) -> str:
    """The one token in path. Refused when the file is not a regular file or group or others may read it."""
    where = f"--token-file {str(path)!r}"
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ValueError(f"{where}: cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{where}: not a regular file")
    if st.st_mode & 0o077:
        raise ValueError(f"{where}: mode {stat.S_IMODE(st.st_mode):04o} lets group or others read or change the "
                         f"token; make it private first (chmod 600 {str(path)!r})")
    try:
        token = Path(path).read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ValueError(f"{where}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{where}: not UTF-8 text") from None
    if not token or any(c.isspace() for c in token):
        raise ValueError(f"{where}: must hold one non-empty token without whitespace")
    return token

