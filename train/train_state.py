"""Verified train states: both trainers' Orbax `CheckpointManager` steps carry a manifest (the sha256 and
size of every file of the step), written once the save has finished, and are checked before a restore.

    if manager.save(step, args=...):
        seal(manager, step)                        # waits for the save, then writes STEP/STATE_MANIFEST
    step, state = restore_verified(manager, lambda s: manager.restore(s, args=...), params_of=...)

A damaged step (a flipped byte, a deleted file, no manifest: the run stopped while saving) is never loaded:
the previous complete step is restored with a warning, and the damaged later steps are moved aside to
OUT/damaged-state/ (kept, not deleted) so the run can save those steps again; with no complete step left the
resume is a one-line error naming the step and the file.

    stop_if_diverged(params, step=..., hint=...)   # after every jitted chunk: NaN or inf weights stop the run
    check_unmarked_run(out, kind, "checkpoints")   # an --out holding train states but no owner marker
    adopt_run(out, kind)                           # what that refusal tells the user to run, to go on
"""

from __future__ import annotations

import functools
import json
import os
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sedino_jax.checkpoint import check_finite
from sedino_jax.checkpoint_manifest import sha256_all
from sedino_jax.errors import CheckpointError, OutputError, SedinoError
from sedino_jax.log import get_logger

log = get_logger(__name__)
STATE_MANIFEST = "sedino-state-manifest.json"
DAMAGED_DIR = "damaged-state"  # beside the manager's folder: damaged steps moved aside, never deleted
# the model checkpoints each trainer writes into its --out (and replaces when it runs again)
RUN_CHECKPOINTS = {"train-aligner": ("aligner", "aligner_best"), "train-policy": ("policy", "policy_best")}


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


@functools.cache
def _all_finite():
    """jitted [arrays] -> () bool: every value finite, reduced on the device (one bool comes back)."""
    import jax
    import jax.numpy as jnp

    return jax.jit(lambda leaves: jnp.all(jnp.stack([jnp.isfinite(x).all() for x in leaves])))


def stop_if_diverged(params: Any, *, step: int, hint: str) -> None:
    """Raise SedinoError when a weight of `params` is NaN or inf after `step` (a diverged run), naming the
    first such param, so that it reaches no validation, log line or checkpoint."""
    import jax
    import jax.numpy as jnp

    leaves = [x for x in jax.tree.leaves(params) if jnp.issubdtype(x.dtype, jnp.inexact)]
    if not leaves or bool(_all_finite()(leaves)):
        return
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        bad = int((~np.isfinite(np.asarray(leaf, np.float32))).sum())
        if bad:
            name = "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)
            raise SedinoError(f"the weights are not finite after step {step} ({bad} NaN or inf values in "
                              f"param {name}); stopped, nothing of those steps was saved ({hint})")


def check_unmarked_run(out: str | os.PathLike, kind: str, state_dir: str) -> None:
    """Refuse, saying how to go on, an --out that holds a trainer's train states (OUT/`state_dir`/STEP) but
    no owner marker: a run of a sedino-jax older than the markers, or one copied without its hidden files.
    Nothing in a folder that is not known to be the trainer's own is written; the message gives the exact
    command that marks it as `kind`'s (`adopt_run`; after which --resume continues it)."""
    from sedino_jax.io import OWNER_FILE, read_owner

    out = Path(os.path.abspath(os.fspath(out)))
    root = out / state_dir
    if read_owner(out) is not None or not root.is_dir() or root.is_symlink():
        return
    steps = sorted(int(p.name) for p in root.iterdir() if p.name.isdigit() and p.is_dir() and (  # Orbax's
        (p / "_CHECKPOINT_METADATA").is_file() or (p / STATE_MANIFEST).is_file()))
    if not steps:
        return
    # JSON strings are Python literals in double quotes: the shell's single quotes stay unescaped
    code = (f"from train.train_state import adopt_run; adopt_run({json.dumps(str(out), ensure_ascii=False)}, "
            f"{json.dumps(kind)})")
    command = f"{shlex.quote(sys.executable)} -c {shlex.quote(code)}"
    verified = any((root / str(step) / STATE_MANIFEST).is_file() for step in steps)
    then = "" if verified else (" (its train states carry no manifest, so --resume will then start again "
                                f"from step 0, keeping them in {out / DAMAGED_DIR})")
    raise OutputError(f"--out {out} holds train states (steps {', '.join(map(str, steps))} in {root}) but no "
                      f"{OWNER_FILE} marker (made by a sedino-jax older than the markers, or copied without "
                      "its hidden files), so nothing in it was written; if this is a run of this trainer, "
                      f"mark it with: {command} and pass --resume again{then}; or choose another --out")


def adopt_run(out: str | os.PathLike, kind: str) -> Path:
    """Mark a run folder that has no owner marker (an older sedino-jax's, or a copy) as an output of trainer
    `kind`, and the sedino-jax checkpoints that trainer writes in it (`RUN_CHECKPOINTS`) as checkpoints, so
    that --resume continues the run and may replace them. A folder carrying another marker is refused; a
    child that is not a sedino-jax checkpoint, or carries a marker, is left as it is."""
    from sedino_jax.checkpoint import CHECKPOINT_KIND, checkpoint_family
    from sedino_jax.io import read_owner, write_owner

    out = Path(os.path.abspath(os.fspath(out)))
    if kind not in RUN_CHECKPOINTS:
        raise SedinoError(f"unknown trainer {kind!r}; expected one of {', '.join(RUN_CHECKPOINTS)}")
    if not out.is_dir() or out.is_symlink():
        raise OutputError(f"{out} is not a run directory; nothing was marked")
    record = read_owner(out)
    if record is not None and record["kind"] != kind:
        raise OutputError(f"{out} is a {record['kind']!r} output (made by {record['command']!r}), not a "
                          f"{kind!r} run; nothing was marked")
    for name in RUN_CHECKPOINTS[kind]:
        child = out / name
        if child.is_dir() and not child.is_symlink() and read_owner(child) is None \
                and checkpoint_family(child) is not None:
            write_owner(child, CHECKPOINT_KIND)
    write_owner(out, kind)
    return out
