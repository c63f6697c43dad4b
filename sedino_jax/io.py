"""Output files written safely: checked before any work, written atomically, named within the limits.

    check_writable(args.json, "--json")            # before a long run: a clear OutputError, not a late crash
    atomic_write_text(args.json, json.dumps(report))  # readers never see half a file
    name = safe_filename(tag, suffix=".npy")          # any text as a file name of at most 120 bytes
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

from sedino_jax.errors import OutputError

MAX_NAME_BYTES = 120  # well under the 255 bytes of common file systems, leaving room for temp suffixes


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _probe_directory(directory: Path) -> str | None:
    """Why nothing can be created in `directory` (None if it can): a real try, since permission bits say
    nothing about read-only mounts, special file systems or a root user."""
    try:
        with tempfile.TemporaryFile(dir=directory, prefix=".sedino-probe-"):
            pass
    except OSError as error:
        return error.strerror or str(error)
    return None


def check_writable(path: str | os.PathLike, what: str, *, directory: bool = False) -> Path:
    """Raise OutputError unless `path` can be written: for a file (`directory=False`) not a directory,
    writable if it exists, else creatable; for a directory, a writable directory or creatable. `what`
    names it in the message ("--json", "OUT"). Tries to create (and removes) a temporary file in the folder,
    so read-only mounts are caught whatever the permission bits say. Returns the absolute path."""
    path = Path(os.path.abspath(os.fspath(path)))
    if not path.name and not directory:
        raise OutputError(f"{what} {path} is not a file name; expected a path such as out/result.json")
    if len(os.fsencode(path.name)) > 255:
        raise OutputError(f"{what}: the file name is {len(os.fsencode(path.name))} bytes long; expected at "
                          "most 255 (a limit of the file system)")
    if path.exists():
        if directory and not path.is_dir():
            raise OutputError(f"{what} {path} is a file; expected a directory (or a path to create one)")
        if not directory and path.is_dir():
            raise OutputError(f"{what} {path} is a directory; expected a file path such as {path}/out.json")
        if not os.access(path, os.W_OK) or (directory and not os.access(path, os.X_OK)):
            raise OutputError(f"{what} {path} is not writable (permission denied or a read-only file system)")
        reason = None
        if directory:
            reason = _probe_directory(path)
        elif path.is_file():  # written in place or replaced through a sibling: both must work
            try:
                with open(path, "ab"):
                    pass
            except OSError as error:
                reason = error.strerror or str(error)
            reason = reason or _probe_directory(path.parent)
        if reason:
            raise OutputError(f"{what} {path} is not writable ({reason})")
        return path
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise OutputError(f"{what} {path}: {base} is a file, not a directory; expected a directory there")
    reason = None if os.access(base, os.W_OK | os.X_OK) else "permission denied"
    reason = reason or _probe_directory(base)
    if reason:
        raise OutputError(f"{what} {path}: cannot create it in {base} ({reason}); expected a writable "
                          "directory")
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, what: str = "output") -> Path:
    """Write `data` to `path` through a temporary sibling renamed into place: `path` holds either its old
    content or the new one, never a partial file (a full disk leaves the old file). Makes parent folders.
    A device or pipe (/dev/null) is written directly."""
    path = Path(os.path.abspath(os.fspath(path)))
    tmp = None
    try:
        if path.exists() and not path.is_file() and not path.is_dir():
            # a device or pipe (/dev/null, /dev/stdout): write into it; renaming over it would replace it
            with open(path, "wb") as file:
                file.write(data)
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:80]}.tmp-{os.getpid()}-", dir=path.parent)
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a normal file follows the umask
        os.replace(tmp, path)
    except OSError as error:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        raise OutputError(f"cannot write {what} {path}: {error.strerror or error}") from None
    return path


def atomic_write_text(path: str | os.PathLike, text: str, *, what: str = "output") -> Path:
    """`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"), what=what)


def safe_filename(name: str, *, suffix: str = "", max_bytes: int = MAX_NAME_BYTES) -> str:
    """`name` as one file-name component: path separators, control characters and leading dots replaced,
    and, if longer than `max_bytes` (UTF-8, with `suffix`), truncated with an 8-hex-digit hash of the full
    name appended, so different long names stay different."""
    clean = re.sub(r"[/\\\x00-\x1f\x7f]", "_", name).strip() or "_"
    clean = "_" + clean[1:] if clean.startswith(".") else clean
    if len(os.fsencode(clean + suffix)) <= max_bytes:
        return clean + suffix
    digest = "-" + hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    budget = max_bytes - len((digest + suffix).encode())
    encoded = clean.encode("utf-8")[:budget].decode("utf-8", "ignore")  # never split a character
    return encoded + digest + suffix
