"""Output files written safely: checked before any work, written atomically, named within the limits.

    check_writable(args.json, "--json")            # before a long run: a clear OutputError, not a late crash
    atomic_write_text(args.json, json.dumps(report))  # readers never see half a file
    name = safe_filename(tag, suffix=".npy")          # any text as a file name of at most 120 bytes
    out = claim_output_dir(args.out, "train-aligner", overwrite=args.overwrite)  # ours, or refused

Ownership: every directory a command creates holds an owner marker (`OWNER_FILE`, a small JSON with the
kind of output, the command, the version, the time and the writer's process id), written before anything
else. A command replaces or deletes only directories whose marker names its own kind (and empty ones); a
folder without the marker is the user's and is never touched.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

from sedino_jax._version import __version__
from sedino_jax.errors import OutputError

MAX_NAME_BYTES = 120  # well under the 255 bytes of common file systems, leaving room for temp suffixes
OWNER_FILE = ".sedino-owner.json"  # the marker of a directory a sedino-jax command made
_command = "python"  # what writes markers: the CLI sets "sedino <command>" (set_command)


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


# ------------------------------------------------------------------------------------------ ownership
def set_command(command: str) -> None:
    """Name the command that writes owner markers from now on (the CLI: "sedino train aligner")."""
    global _command
    _command = command


def owner_record(kind: str) -> dict:
    return {"kind": kind, "command": _command or " ".join(sys.argv[:2]), "version": __version__,
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "pid": os.getpid()}


def write_owner(directory: str | os.PathLike, kind: str) -> Path:
    """Mark `directory` (which must exist) as an output of kind `kind` made by this process."""
    return atomic_write_text(Path(directory) / OWNER_FILE, json.dumps(owner_record(kind), indent=1) + "\n",
                             what="owner marker")


def read_owner(directory: str | os.PathLike) -> dict | None:
    """The owner marker of `directory`, or None where it has none (or an unreadable one): not ours."""
    path = Path(directory)
    if path.is_symlink() or not path.is_dir():
        return None
    try:
        record = json.loads((path / OWNER_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("kind"), str):
        return None
    return record


def owned(directory: str | os.PathLike, kind: str) -> bool:
    """True when `directory` carries the owner marker of `kind`."""
    record = read_owner(directory)
    return record is not None and record["kind"] == kind


def _is_empty_dir(path: Path) -> bool:
    try:
        return path.is_dir() and not path.is_symlink() and not any(path.iterdir())
    except OSError:
        return False


def check_replaceable(path: str | os.PathLike, kind: str, *, what: str) -> None:
    """Raise OutputError unless `path` is absent, an empty folder, or a folder of kind `kind` (its marker):
    what a command may delete or replace. Deletes nothing."""
    path = Path(os.path.abspath(os.fspath(path)))
    if not os.path.lexists(path) or _is_empty_dir(path) or owned(path, kind):
        return
    if path.is_symlink() or not path.is_dir():
        raise OutputError(f"{what} {path} is not a directory this command made; nothing was deleted")
    record = read_owner(path)
    made = f"it was made by {record['command']!r} (a {record['kind']!r} output)" if record else (
        f"it has no {OWNER_FILE} marker, so it is not a folder sedino-jax made")
    raise OutputError(f"{what} {path} cannot be replaced: {made}; nothing was deleted. Pass a new directory, "
                      "or remove it yourself")


def claim_output_dir(path: str | os.PathLike, kind: str, *, overwrite: bool = False, resume: bool = False,
                     outputs: tuple[str, ...] = (), what: str = "--out") -> Path:
    """Make `path` an output directory of kind `kind` and return its absolute path.

    Absent or empty: created and marked. Marked with `kind`: with `resume` kept as it is; with `overwrite`
    the entries named in `outputs` (what the command writes there) are deleted and anything else a user put
    inside is left; without either, refused. Anything else (a user's folder, another command's output, a
    file) is refused, naming it, and nothing is deleted. The marker is written before any other file."""
    path = check_writable(path, what, directory=True)
    if path.exists() and not _is_empty_dir(path):
        check_replaceable(path, kind, what=what)
        if not (overwrite or resume):
            again = " or --resume to continue it" if kind.startswith("train") else ""
            raise OutputError(f"{what} {path} already holds the output of an earlier run; pass --overwrite "
                              f"to replace it{again}, or a new directory")
        if overwrite and not resume:
            for name in outputs:
                child = path / name
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                elif os.path.lexists(child):
                    child.unlink()
    path.mkdir(parents=True, exist_ok=True)
    write_owner(path, kind)
    return path
