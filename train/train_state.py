"""Verified train states: both trainers' Orbax `CheckpointManager` steps carry a manifest (the sha256 and
size of every file of the step), written once the save has finished, and are checked before a restore.

    if manager.save(step, args=...):
        seal(manager, step)                        # waits for the save, then writes STEP/STATE_MANIFEST
    step, state = restore_verified(manager, lambda s: manager.restore(s, args=...), params_of=...)

A damaged step (a flipped byte, a deleted file, no manifest: the run stopped while saving) is never loaded:
the previous complete step is restored with a warning, and the damaged later steps are moved aside to
OUT/damaged-state/ (kept, not deleted) so the run can save those steps again; with no complete step left the
resume is a one-line error naming the step and the file.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sedino_jax.checkpoint import check_finite
from sedino_jax.checkpoint_manifest import sha256_all
from sedino_jax.errors import CheckpointError, SedinoError
from sedino_jax.log import get_logger

log = get_logger(__name__)
STATE_MANIFEST = "sedino-state-manifest.json"
DAMAGED_DIR = "damaged-state"  # beside the manager's folder: damaged steps moved aside, never deleted


def _files(step_dir: Path) -> dict[str, Path]:
    return {p.relative_to(step_dir).as_posix(): p for p in sorted(step_dir.rglob("*"))
            if p.is_file() and p.name != STATE_MANIFEST}


def seal(manager, step: int) -> Path:
    """Wait for `step`'s save to finish, then write its manifest: a step without one is incomplete."""
    manager.wait_until_finished()
    step_dir = Path(manager.directory) / str(step)
    files = _files(step_dir)
    digests = sha256_all(list(files.values()))
    manifest = {"step": int(step), "files": {name: {"sha256": d, "size": files[name].stat().st_size}
                                             for name, d in zip(files, digests, strict=True)}}
    (step_dir / STATE_MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return step_dir


def damage(step_dir: Path) -> str | None:
    """Why the train state in `step_dir` may not be loaded (naming the file), or None when it is complete."""
    try:
        manifest = json.loads((step_dir / STATE_MANIFEST).read_text())
        files = manifest["files"]
    except FileNotFoundError:
        return (f"{step_dir / STATE_MANIFEST} is missing (the run stopped while saving, or an older "
                "sedino-jax wrote it)")
    except (OSError, ValueError, KeyError, TypeError):
        return f"{step_dir / STATE_MANIFEST} is corrupt"
    present = _files(step_dir)
    for name in files:
        if name not in present:
            return f"{step_dir / name} is missing"
    extra = sorted(set(present) - set(files))
    if extra:
        return f"{step_dir / extra[0]} is not in its manifest"
    for name, digest in zip(files, sha256_all([present[n] for n in files]), strict=True):
        if present[name].stat().st_size != files[name].get("size") or digest != files[name].get("sha256"):
            return f"{step_dir / name} changed after it was saved (its sha256 differs from the manifest)"
    return None


def restore_verified(manager, restore: Callable[[int], Any], *, params_of: Callable[[Any], Any]
                     ) -> tuple[int, Any] | None:
    """(step, state) of the latest complete, finite step of `manager`; see the module docstring. None when
    no save ever finished (every step lacks its manifest): those are moved aside and the run starts anew."""
    root = Path(manager.directory)
    bad: list[tuple[int, str]] = []
    for step in sorted(manager.all_steps(), reverse=True):
        reason = damage(root / str(step))
        if reason is None:
            try:
                state = restore(step)
                check_finite(params_of(state), where=f"the train state at step {step}")
            except CheckpointError as error:
                reason = str(error)
            except Exception as error:  # TensorStore, Orbax: a file that cannot be read as saved
                reason = f"{root / str(step)} cannot be read ({type(error).__name__}: " \
                         f"{str(error).strip().splitlines()[0][:200] if str(error).strip() else ''})"
            else:
                if bad:
                    _move_aside(manager, root, [s for s, _ in bad])
                    log.warning(f"the train state at step {bad[0][0]} is damaged ({bad[0][1]}); resumed "
                                f"from step {step}, the previous complete one (the damaged steps are kept "
                                f"in {root.parent / DAMAGED_DIR})")
                return step, state
        bad.append((step, reason))
    if bad and all(STATE_MANIFEST in r and "is missing" in r for _, r in bad):  # saves never finished
        _move_aside(manager, root, [s for s, _ in bad])
        log.warning(f"no complete train state in {root} ({bad[0][1]}); starting the run from step 0 (the "
                    f"unfinished steps are kept in {root.parent / DAMAGED_DIR})")
        return None
    step, reason = bad[0]
    raise SedinoError(f"cannot resume: the train state at step {step} is damaged ({reason}) and no earlier "
                      "step is complete; start a new run in another --out")


def _move_aside(manager, root: Path, steps: list[int]) -> None:
    """Damaged steps out of the manager's folder (kept for a look, not deleted), so they can be saved anew."""
    aside = root.parent / DAMAGED_DIR
    aside.mkdir(exist_ok=True)
    for step in steps:
        os.replace(root / str(step), aside / f"{root.name}-{step}-{time.strftime('%Y%m%dT%H%M%S')}")
    manager.reload()
