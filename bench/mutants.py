"""Mutation practice: plant one-line bugs on a copy of the repository, one at a time, and report which the
tests catch ("killed") and which they do not ("SURVIVED").

    python bench/mutants.py                  # every mutant, each against its own test files
    python bench/mutants.py --only pamr      # mutants whose name contains "pamr"
    python bench/mutants.py --json out.json  # also write the results as JSON
    python bench/mutants.py --list           # the mutants, without running anything

Each mutant is (name, file, old, new, description, test files). `old` must occur exactly once in `file`
(otherwise the mutant is reported "stale": the code moved on and the list needs updating). The copy holds
the working tree without .git, .venv and caches; the tests run with this interpreter, `PYTHONPATH` = the
copy (checked: `import sedino_jax` must resolve there), `JAX_PLATFORMS=cpu`, `pytest -x -q` on the
mutant's test files only. Mutants run one after another (the suite is CPU-heavy).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IGNORE = shutil.ignore_patterns(".git", ".venv", "__pycache__", ".pytest_cache", ".ruff_cache", "*.egg-info",
                                "demo_out", "logs", "*.npz", "*.gif")


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    file: str
    old: str
    new: str
    description: str
    tests: tuple[str, ...]


SEG = ("tests/test_segment.py", "tests/test_segment_reference.py")
ALIGNER_DIVERGES = "tests/test_reliability.py::test_train_aligner_stops_on_divergence_and_writes_no_nan"
POLICY_DIVERGES = "tests/test_reliability.py::test_train_policy_stops_on_divergence_and_writes_no_nan"
ADOPT = ("tests/test_reliability.py::"
         "test_a_run_without_an_owner_marker_is_refused_with_the_command_that_adopts_it")
SUCCESS = ("tests/test_success_boundaries.py",)
LIBERO_ENV = "tests/test_libero_env.py"
MUTANTS = [
    # ------------------------------------------------------------------ the LIBERO expert
    Mutant("libero-expert-region-world-frame", "sedino_jax/sim/libero_expert.py",
           "    world = data.xpos[body] + data.xmat[body] @ centre  # (3,)",
           "    world = data.xpos[0] + data.xmat[0] @ centre  # (3,)",
           "the LIBERO expert places at the region's centre in the world frame, not its target's body frame",
           (f"{LIBERO_ENV}::test_the_expert_opens_turns_pushes_and_places_on_libero_goal",)),
    Mutant("libero-plan-no-drawer-open", "sedino_jax/sim/libero_tables.py",
           '                    plan.append(dict(r, kind=goals.OPEN, joint=r["opens"]))',
           "                    pass",
           "the expert's plan places into a closed drawer without opening it first",
           (f"{LIBERO_ENV}::test_expert_plans_hand_read",)),
    Mutant("libero-expert-drawer-pushed-not-pulled", "sedino_jax/sim/libero_expert.py",
           "handle + pull * 0.05, sc.tcp,", "handle - pull * 0.05, sc.tcp,",
           "the expert pushes a drawer's handle in where it should pull it out",
           (f"{LIBERO_ENV}::test_the_expert_opens_turns_pushes_and_places_on_libero_goal",)),
    Mutant("libero-expert-knob-twisted-back", "sedino_jax/sim/libero_expert.py",
           "[straddle] * 3 + [straddle + sign * TWIST]", "[straddle] * 3 + [straddle - sign * TWIST]",
           "the expert twists the stove knob the wrong way",
           (f"{LIBERO_ENV}::test_the_expert_opens_turns_pushes_and_places_on_libero_goal",)),
    Mutant("libero-expert-push-away", "sedino_jax/sim/libero_expert.py",
           "    u = to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-6)  # (2,) push direction",
           "    u = -to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-6)  # (2,) push direction",
           "the expert pushes the plate away from its target",
           (f"{LIBERO_ENV}::test_the_expert_opens_turns_pushes_and_places_on_libero_goal",)),
    Mutant("libero-plate-on-its-box", "sedino_jax/sim/libero_categories.py",
           "    return min(cat.half[0], cat.half[1]) > 4 * cat.half[2]",
           "    return False",
           "the plate stands on the table on its collision box (it sinks when pushed at a tilt)",
           (f"{LIBERO_ENV}::test_a_sunk_tilted_plate_rises_flat_onto_the_table",)),
    Mutant("libero-expert-fingers-onto-the-neighbour", "sedino_jax/sim/libero_grasp.py",
           "    return jnp.where(square & better, second, first)",
           "    return first",
           "the grasp of a round object ignores the plate beside it (a finger lands on the plate)",
           (f"{LIBERO_ENV}::test_the_grasp_of_a_round_object_turns_its_fingers_clear_of_a_plate_beside_it",)),
    Mutant("libero-expert-door-pushed-open", "sedino_jax/sim/libero_expert.py",
           "    lead_along = jnp.cos(DOOR_LEAD) * along + jnp.sin(DOOR_LEAD) * normal",
           "    lead_along = jnp.cos(DOOR_LEAD) * along - jnp.sin(DOOR_LEAD) * normal",
           "the expert's push point on the microwave door leads it open, not shut",
           (f"{LIBERO_ENV}::test_the_expert_closes_the_drawer_and_the_microwave_on_libero_10",)),
    Mutant("libero-expert-drawer-not-pushed-in", "sedino_jax/sim/libero_expert.py",
           "            shut + pull * 0.005,", "            front,",
           "the expert holds its fingers in front of the open drawer's handle instead of pushing it shut",
           (f"{LIBERO_ENV}::test_the_expert_closes_the_drawer_and_the_microwave_on_libero_10",)),
    # ------------------------------------------------------------------ LIBERO's suites in the commands
    Mutant("expert-covers-every-libero-suite", "sedino_jax/policies/collect.py",
           "EXPERT_SUITES = (*tasks.SUITES, *LIBERO_EXPERT_SUITES)",
           "EXPERT_SUITES = (*tasks.SUITES, *libero.LIBERO_SUITES)",
           "collect, eval policy --policy expert and the demo run the expert on suites it does not cover",
           ("tests/test_libero_cli.py::test_the_experts_commands_refuse_a_suite_it_does_not_cover",)),
    Mutant("eval-expert-unchecked", "eval/policy.py",
           '    if kind == "expert":  # the scripted expert runs',
           '    if False:  # the scripted expert runs',
           "eval policy --policy expert runs on a LIBERO suite the expert does not cover",
           ("tests/test_libero_cli.py::test_the_experts_commands_refuse_a_suite_it_does_not_cover",)),
    Mutant("coverage-any-goal-kind", "sedino_jax/policies/collect.py",
           "        scripted = all(k in SCRIPTED_GOAL_KINDS for k in kinds) and not door",
           "        scripted = any(k in SCRIPTED_GOAL_KINDS for k in kinds) and not door",
           "a task counts as scripted when one of its goal kinds is",
           ("tests/test_libero_cli.py::test_coverage_counts_the_tasks_whose_goals_the_expert_scripts",)),
    Mutant("libero-class-names-keep-underscores", "sedino_jax/sim/libero_labels.py",
           '    return category.replace("_", " ")', "    return category",
           "LIBERO classes and captions are the raw BDDL category names (akita_black_bowl)",
           ("tests/test_libero_cli.py::test_each_libero_instance_is_labelled_by_its_bddl_category",)),
    Mutant("libero-instances-share-one-class", "sedino_jax/sim/libero_labels.py",
           "        lut.append(classes.index([name]))", "        lut.append(len(classes) - 1)",
           "an instance of a category seen before takes the last class added",
           ("tests/test_libero_cli.py::test_each_libero_instance_is_labelled_by_its_bddl_category",)),
    Mutant("state-tokens-always-ten", "sedino_jax/policies/encoders.py",
           "    return len(getattr(config, \"state_mean\", ()) or ()) // STATE_FIELDS or STATE_TOKENS",
           "    return STATE_TOKENS",
           "a state policy reads the hand-written suites' 10 tokens whatever its demonstrations hold",
           ("tests/test_libero_cli.py::test_a_state_policy_trains_on_a_libero_scenes_token_count",)),
    Mutant("policy-plots-hand-written-only", "eval/policy.py",
           '    return [s for s in SUITE_CHOICES[:-1] if any(s in r["suites"] for r in results.values())]',
           '    return [s for s in SUITE_CHOICES[:4] if any(s in r["suites"] for r in results.values())]',
           "eval policy --plots draws only the hand-written suites (a LIBERO evaluation's paths plot fails)",
           ("tests/test_libero_cli.py::test_policy_plots_draw_the_libero_suites",)),
    Mutant("demo-libero-capped-at-90-steps", "sedino_jax/demo/inputs.py",
           '        changes["max_steps"] = None', "        pass",
           "the demo caps a LIBERO suite's expert at the hand-written tasks' 90 steps (it solves none)",
           ("tests/test_libero_cli.py::test_the_demo_gives_a_libero_suites_expert_its_tasks_step_budgets",)),
    # ------------------------------------------------------------------ the BDDL goal predicates
    Mutant("goal-on-no-contact", "sedino_jax/sim/goals.py",
           "    return above & inside_xy & touching & (speed < REST_SPEED)",
           "    return above & inside_xy & (speed < REST_SPEED)",
           "On without the contact test (hovering over the target counts)", ("tests/test_goals.py",)),
    Mutant("goal-on-world-axes", "sedino_jax/sim/goals.py",
           "    return frame_mat.T @ (point - frame_pos) - centre", "    return (point - frame_pos) - centre",
           "regions judged in world axes, not the fixture's rotated frame", ("tests/test_goals.py",)),
    Mutant("goal-in-no-floor-slack", "sedino_jax/sim/goals.py",
           "IN_FLOOR_SLACK = 0.01  # m, as LIBERO's in_box", "IN_FLOOR_SLACK = 0.0  # m, as LIBERO's in_box",
           "In without LIBERO's 1 cm floor slack", ("tests/test_goals.py",)),
    Mutant("goal-drawer-open-10cm", "sedino_jax/sim/goals.py",
           "DRAWER_OPEN, DRAWER_CLOSED = 0.14, 0.005  # m", "DRAWER_OPEN, DRAWER_CLOSED = 0.10, 0.005  # m",
           "drawer open threshold 0.14 -> 0.10 m", ("tests/test_goals.py",)),
    Mutant("goal-knob-strict", "sedino_jax/sim/goals.py",
           "q >= KNOB_ON, q < KNOB_OFF", "q > KNOB_ON, q < KNOB_OFF",
           "TurnOn at > 0.5 rad instead of LIBERO's >= 0.5", ("tests/test_goals.py",)),
    # ------------------------------------------------------------------ the BDDL reader
    Mutant("bddl-scene-prefix-kept", "sedino_jax/sim/bddl.py",
           'match = re.match(r"^[A-Z][A-Z_]*SCENE\\d+_", stem)',
           'match = re.match(r"^[A-Z][A-Z_]*SCENE\\d_", stem)',
           "the instruction keeps a SCENE10_ prefix (one digit only)", ("tests/test_bddl.py",)),
    Mutant("bddl-arity-unchecked", "sedino_jax/sim/bddl.py",
           "    if len(args) != PREDICATES[name]:", "    if len(args) > PREDICATES[name]:",
           "a predicate with too few arguments passes", ("tests/test_bddl.py",)),
    Mutant("bddl-line-of-list-end", "sedino_jax/sim/bddl.py",
           "node = _List(tuple(items), start)", "node = _List(tuple(items), line_no)",
           "a list's line is where it closes, not where it opens", ("tests/test_bddl.py",)),
    # ------------------------------------------------------------------ ownership and verified checkpoints
    Mutant("stale-sibling-without-marker-removed", "sedino_jax/checkpoint.py",
           "if pid_text.isdigit() and not _pid_alive(int(pid_text)) and _removable(sibling):",
           "if pid_text.isdigit() and not _pid_alive(int(pid_text)):",
           "a user's look-alike .OUT.old-<pid>-x folder beside a checkpoint is deleted",
           ("tests/test_reliability.py",)),
    Mutant("overwrite-ignores-owner-marker", "sedino_jax/checkpoint.py",
           "            if not owned(out, CHECKPOINT_KIND):", "            if False:",
           "--overwrite replaces a checkpoint folder that carries no owner marker",
           ("tests/test_reliability.py",)),
    Mutant("manifest-digest-unchecked", "sedino_jax/checkpoint_manifest.py",
           'if manifest["format"] >= 2 and manifest.get("digest") != _manifest_digest(manifest):',
           'if manifest["format"] > 2 and manifest.get("digest") != _manifest_digest(manifest):',
           "a config edited in both config.json and manifest.json loads silently",
           ("tests/test_reliability.py",)),
    Mutant("claim-deletes-unlisted", "sedino_jax/io.py",
           "            for name in outputs:", "            for name in os.listdir(path):",
           "--overwrite deletes the user's files inside a run folder", ("tests/test_reliability.py",)),
    Mutant("demo-deletes-unmarked-parts", "sedino_jax/demo/inputs.py",
           '            check_replaceable(out / name, kind, what=f"--out\'s {name!r}")', "            pass",
           "a re-run of the demo deletes a sub-folder the user put in its place",
           ("tests/test_reliability.py::test_demo_never_deletes_folders_it_did_not_make",)),
    Mutant("collect-deletes-unmarked-shards", "sedino_jax/policies/data.py",
           "    return claim_output_dir(path, COLLECT_KIND, overwrite=overwrite, outputs=(INDEX, *shards))",
           "    return [p.unlink() for p in path.glob(\"episodes-*.npz\")] and None or claim_output_dir("
           "path, COLLECT_KIND, overwrite=overwrite, outputs=(INDEX,))",
           "collect deletes the episodes-*.npz of a folder without index.json or marker",
           ("tests/test_reliability.py::test_collect_never_deletes_shards_of_an_unmarked_folder",)),
    Mutant("train-aligner-out-unchecked", "train/run.py",
           '    return claim_output_dir(out, ALIGNER_RUN_KIND, resume=True, what="--out"), mesh',
           "    return out, mesh",
           "train aligner replaces a metrics.jsonl and report.json it did not write",
           ("tests/test_reliability.py::test_trainers_never_replace_metrics_they_did_not_write",)),
    Mutant("train-policy-out-unchecked", "train/policy.py",
           '    check_replaceable(out, POLICY_RUN_KIND, what="--out")', "    pass",
           "train policy replaces a metrics.jsonl it did not write",
           ("tests/test_reliability.py::test_trainers_never_replace_metrics_they_did_not_write",)),
    Mutant("train-state-digest-unchecked", "train/train_state.py",
           ' or digest != files[name].get("sha256"):', ":",
           "a train state with a flipped byte (same size) is resumed",
           ("tests/test_reliability.py::test_a_damaged_train_state_falls_back_to_the_previous_step",)),
    Mutant("aligner-nan-loss-unchecked", "train/run.py",
           "if not np.isfinite(losses).all():", "if False:",
           "train aligner goes on past a NaN loss (stopped later, if at all, by another check)",
           (ALIGNER_DIVERGES,)),
    Mutant("aligner-diverged-weights-unchecked", "train/run.py",
           "stop_if_diverged(model.state.params,", "(lambda *_, **__: None)(model.state.params,",
           "train aligner validates, logs and saves NaN weights whose loss was still finite",
           (ALIGNER_DIVERGES,)),
    Mutant("aligner-nan-val-unchecked", "train/run.py",
           'if not np.isfinite(run.last_val["val_loss"]):', "if False:",
           "train aligner saves a best φ of NaN validation loss and crashes writing the metrics line",
           (ALIGNER_DIVERGES,)),
    Mutant("policy-nan-loss-unchecked", "train/policy_loop.py",
           "if not np.isfinite(loss):", "if False:",
           "train policy logs a NaN loss and goes on training on NaN weights", (POLICY_DIVERGES,)),
    Mutant("policy-nan-weights-saved", "train/policy_loop.py",
           '                check_finite(params, where=f"train policy at step {done}")  # no NaN checkpoint',
           "                pass",
           "train policy saves a train state of NaN weights", (POLICY_DIVERGES,)),
    Mutant("policy-nan-val-unchecked", "train/policy_loop.py",
           "if not np.isfinite(val_loss):", "if False:",
           "train policy writes a bare NaN validation loss to metrics.jsonl and saves that step",
           (POLICY_DIVERGES,)),
    Mutant("train-state-damage-unchecked", "train/train_state.py",
           "        reason = damage(root / str(step))", "        reason = None",
           "--resume reads a train state missing a file (only the read's failure tells, not the manifest)",
           ("tests/test_reliability.py::test_train_policy_resume_with_a_deleted_train_state_file",)),
    Mutant("unmarked-run-unexplained", "train/train_state.py",
           "    if read_owner(out) is not None or not root.is_dir() or root.is_symlink():", "    if True:",
           "a run folder without a marker is refused as a user's folder, without the command that adopts it",
           (ADOPT,)),
    Mutant("unmarked-run-any-numbered-folder", "train/train_state.py",
           "p.is_dir() and (  # Orbax's", "p.is_dir() or (  # Orbax's",
           "a user's folder with a numbered sub-folder where train states go is taken for a run to adopt",
           (ADOPT,)),
    Mutant("adopt-run-leaves-checkpoints-unmarked", "train/train_state.py",
           "            write_owner(child, CHECKPOINT_KIND)", "            pass",
           "an adopted run's policy/ is not marked: the resumed run fails at its very end, writing it",
           (ADOPT,)),
    Mutant("aligner-lr-inf-accepted", "train/config.py",
           "(math.isfinite(config.lr) and config.lr > 0,", "(config.lr > 0,",
           "train aligner --lr inf runs",
           ("tests/test_reliability.py::test_bad_flags_and_unwritable_outputs_fail_before_any_work",)),
    Mutant("policy-horizon-0-accepted", "train/policy.py",
           "if config.warmup < 0 or config.horizon < 1:", "if config.warmup < 0 or config.horizon < 0:",
           "train policy --horizon 0 starts work",
           ("tests/test_reliability.py::test_bad_flags_and_unwritable_outputs_fail_before_any_work",)),
    Mutant("demos-truncated-shard-unnamed", "sedino_jax/policies/data.py",
           "            except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:",
           "            except zlib.error as error:",
           "a truncated demonstrations shard escapes as a bare exception",
           ("tests/test_reliability.py::test_corrupt_demonstrations_name_the_file",)),
    Mutant("decode-at-full-scale", "sedino_jax/encoder/segmentation.py",
           "    factor = min(image.size) // (2 * need) if need else 0", "    factor = 0",
           "images decoded at full size whatever --size asks (a giant PNG takes GBs)",
           ("tests/test_reliability.py::test_decoding_at_a_reduced_scale_matches_the_full_decode",)),
    Mutant("max-pixels-unchecked", "sedino_jax/encoder/segmentation.py",
           "            if max_pixels and pixels > max_pixels:", "            if False:",
           "--max-pixels is not enforced (and Pillow's own limit is off)",
           ("tests/test_reliability.py::test_decoding_at_a_reduced_scale_matches_the_full_decode",)),
    Mutant("cli-strict-ignored", "sedino_jax/checkpoint.py",
           "        if strict or _strict:", "        if strict:",
           "sedino --strict loads a checkpoint without a manifest",
           ("tests/test_reliability.py::test_strict_refuses_a_checkpoint_without_a_manifest",)),
    Mutant("export-overwrite-keeps-stale-files", "sedino_jax/policies/lerobot.py",
           "overwrite=overwrite, outputs=EXPORT_OUTPUTS,", "overwrite=overwrite, outputs=(),",
           "export lerobot --overwrite leaves the previous export's files in its folders",
           ("tests/test_lerobot_export.py",)),
    Mutant("eval-seg-predictions-unclaimed", "sedino_jax/cli/eval.py",
           '            claim_output_dir(path, "eval-seg", resume=True, what=flag)',
           "            check_writable(path, flag, directory=True).mkdir(parents=True, exist_ok=True)",
           "eval seg writes its prediction PNGs into a user's folder", ("tests/test_reliability.py",)),
    # ------------------------------------------------------------------ the examples
    Mutant("pamr-dilation-16", "sedino_jax/encoder/pamr.py",
           "PAMR_DILATIONS = (1, 2, 4, 8, 12, 24)", "PAMR_DILATIONS = (1, 2, 4, 8, 12, 16)",
           "PAMR's largest dilation 24 -> 16", SEG),
    Mutant("synonym-mean", "sedino_jax/encoder/scoring.py",
           "return jnp.where(synonym_mask[:, :, None, None], cos, -jnp.inf).max(axis=1)",
           "return (cos * synonym_mask[:, :, None, None]).sum(1) / synonym_mask.sum(1)[:, None, None]",
           "the max over synonyms -> their mean", SEG),
    Mutant("slide-undivided", "sedino_jax/encoder/windows.py",
           "out[:n0] = (back[:, s : s + valid] / covered[s : s + valid]) @ up[:valid]",
           "out[:n0] = back[:, s : s + valid] @ up[:valid]",
           "slide windows summed, not averaged", SEG),
    Mutant("rest-height-4cm", "sedino_jax/sim/tasks.py",
           "REST_TOLERANCE = 0.012", "REST_TOLERANCE = 0.04", "rest height tolerance 1.2 -> 4 cm", SUCCESS),
    Mutant("rest-speed-5m", "sedino_jax/sim/tasks.py",
           "REST_SPEED = 0.05", "REST_SPEED = 5.0", "rest speed 5 cm/s -> 5 m/s", SUCCESS),
    Mutant("drawer-open-14cm", "sedino_jax/sim/tasks.py",
           "DRAWER_OPEN, DRAWER_CLOSED = 0.12, 0.015", "DRAWER_OPEN, DRAWER_CLOSED = 0.14, 0.015",
           "drawer open 12 -> 14 cm", SUCCESS),
    Mutant("layernorm-no-upcast", "sedino_jax/towers/dinov2_block.py",
           "    x = x.astype(jnp.float32)\n    mean = x.mean(-1, keepdims=True)",
           "    mean = x.mean(-1, keepdims=True)",
           "DINOv2 LayerNorm without its float32 upcast", ("tests/test_bf16.py",)),
    Mutant("bf16-softmax", "sedino_jax/towers/dinov2_block.py",
           'logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)',
           'logits = jnp.einsum("bqhd,bkhd->bhqk", q, k)',
           "the last block's logits and softmax in the compute dtype (bf16)", ("tests/test_bf16.py",)),
    # ------------------------------------------------------------------ more of the same kind
    Mutant("drawer-closed-3cm", "sedino_jax/sim/tasks.py",
           "DRAWER_OPEN, DRAWER_CLOSED = 0.12, 0.015", "DRAWER_OPEN, DRAWER_CLOSED = 0.12, 0.03",
           "drawer closed 1.5 -> 3 cm", SUCCESS),
    Mutant("inside-any-axis", "sedino_jax/sim/tasks.py",
           "inside = jnp.all(jnp.abs(pos[:, :2] - centres) <= half, axis=-1)",
           "inside = jnp.any(jnp.abs(pos[:, :2] - centres) <= half, axis=-1)",
           "inside the rectangle along either axis instead of both", SUCCESS),
    Mutant("basket-margin-sign",
           "sedino_jax/sim/bddl_files/sedino/goal/03_put_the_black_bowl_in_the_basket.bddl",
           "(-0.075 -0.105 0.075 0.105)", "(-0.105 -0.105 0.105 0.105)",
           "one task's basket rectangle 1.5 cm too deep along x (its BDDL file)", SUCCESS),
    # ------------------------------------------------------------------ the hand-written suites' BDDL files
    Mutant("suite-region-xy-swapped", "sedino_jax/sim/tasks.py",
           "            layout[name] = centre\n", "            layout[name] = centre[::-1]\n",
           "a table region off the grid (the basket's) read as (y, x)", ("tests/test_suite_files.py",)),
    Mutant("suite-shuffle-dropped", "sedino_jax/sim/tasks.py",
           "        shuffle=bool(ext.shuffle),", "        shuffle=False,",
           "the files' (:shuffle ...) ignored: no suite shuffles", ("tests/test_suite_files.py",)),
    Mutant("bddl-sedino-place-swapped", "sedino_jax/sim/bddl.py",
           'fields["place"][obj] = _numbers(args[1], 2, source, "(DX DY)")',
           'fields["place"][obj] = _numbers(args[1], 2, source, "(DX DY)")[::-1]',
           "(:place OBJ (DX DY)) read as (DY DX)", ("tests/test_suite_files.py",)),
    Mutant("done-never", "sedino_jax/sim/env.py",
           "            done=success.astype(jnp.float32),", "            done=jnp.zeros(()),",
           "env.step never reports done", SUCCESS),
    Mutant("ur5e-d5", "sedino_jax/sim/scene.py",
           "0.1625, 0.425, 0.3922, 0.1333, 0.0997, 0.0996", "0.1625, 0.425, 0.3922, 0.1333, 0.0897, 0.0996",
           "the UR5e's d5 1 cm short", ("tests/test_external_references.py",)),
    Mutant("fb-offset-zero", "sedino_jax/towers/dinov2_config.py",
           '"facebookresearch": (False, 0.1),', '"facebookresearch": (False, 0.0),',
           "facebookresearch's +0.1 interpolation offset dropped", ("tests/test_external_references.py",)),
    Mutant("bg-clean-minmax", "sedino_jax/encoder/scoring.py",
           "attn = (attn - lo) / jnp.maximum(hi, hi - lo)", "attn = (attn - lo) / (hi - lo)",
           "background cleaning's min-max scaling by hi - lo instead of max(hi, hi - lo)", SEG),
    Mutant("pamr-std-biased", "sedino_jax/encoder/pamr.py",
           "std = jnp.std(windows, axis=0, ddof=1)", "std = jnp.std(windows, axis=0)",
           "PAMR's local std biased (ddof 0)", SEG),
    Mutant("softmax-temperature", "sedino_jax/encoder/segmentation.py",
           "temperature: float = 0.01  # softmax(cos / temperature)",
           "temperature: float = 0.02  # softmax(cos / temperature)",
           "segmentation softmax temperature 0.01 -> 0.02", SEG),
    Mutant("pamr-padding-not-clamped", "sedino_jax/encoder/segmentation.py",
           "valid=v)", "valid=None)",
           "PAMR of a padded canvas replicates the padding's edges, not the image's",
           ("tests/test_segment_reference.py", "tests/test_eval_seg.py")),
    Mutant("segment-cli-stride-dropped", "sedino_jax/cli/encode.py",
           "segmenter = Segmenter(encoder, size=args.size, slide=args.slide, stride=args.stride,",
           "segmenter = Segmenter(encoder, size=args.size, slide=args.slide, stride=None,",
           "sedino segment ignores --stride (its labels leave sedino eval seg's)",
           ("tests/test_eval_seg.py",)),
    Mutant("heads-weights-no-P", "sedino_jax/encoder/heads.py",
           "weights = jnp.where(confident, num_patches * attention, jnp.ones_like(attention))",
           "weights = jnp.where(confident, attention, jnp.ones_like(attention))",
           "selected-head weights without the mean-one factor P",
           ("tests/test_heads.py", "tests/test_encoder.py")),
    Mutant("heads-margin", "sedino_jax/encoder/heads.py",
           "margin = top2[0] - top2[1]", "margin = top2[0] - top2[1] * 0.5",
           "head margin against half the runner-up", ("tests/test_heads.py", "tests/test_encoder.py")),
    Mutant("heads-softmax-axis", "sedino_jax/encoder/heads.py",
           "attention = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)  # (H, P)",
           "attention = jax.nn.softmax(logits.astype(jnp.float32), axis=0)  # (H, P)",
           "head attention normalised over heads instead of patches",
           ("tests/test_heads.py", "tests/test_readme_claims.py")),
    Mutant("aligner-gelu-tanh-approx", "sedino_jax/encoder/aligner.py",
           '"gelu": lambda x: jax.nn.gelu(x, approximate=False),',
           '"gelu": lambda x: jax.nn.gelu(x, approximate=True),',
           "the aligner's GELU approximated by tanh", ("tests/test_aligner.py",)),
    Mutant("aligner-no-activation", "sedino_jax/encoder/aligner.py",
           'x = nn.Dense(self.vision_dim, name=f"dense_{i + 1}")(activation(x))',
           'x = nn.Dense(self.vision_dim, name=f"dense_{i + 1}")(x)',
           "the aligner's hidden activation dropped", ("tests/test_aligner.py",)),
    Mutant("tags-subject-pronoun-clause", "sedino_jax/encoder/tags.py",
           "if cls in (CONJ, PUNCT, AUX) or (cls == PRON and word in SUBJECT_PRONOUNS):",
           "if cls in (CONJ, PUNCT) or (cls == PRON and word in SUBJECT_PRONOUNS):",
           "no new clause after an auxiliary ('can you pick ...')", ("tests/test_tags.py",)),
    Mutant("metrics-mean-not-nanmean", "eval/metrics.py",
           'nanmean = lambda x: float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")',
           'nanmean = lambda x: float(np.mean(np.nan_to_num(x))) if np.isfinite(x).any() else float("nan")',
           "mIoU counts absent classes as 0 instead of skipping them", ("tests/test_eval_seg.py",)),
    Mutant("collect-drops-last-step", "sedino_jax/policies/collect.py",
           '"action": res["action"][:length, i].astype(np.float32),',
           '"action": res["action"][: length - 1, i].astype(np.float32),',
           "collected episodes lose their last action", ("tests/test_collect.py",)),
    Mutant("collect-seed-off-by-one", "sedino_jax/policies/collect.py",
           "seed=int(seed + ep[i]),", "seed=int(seed + ep[i] + 1),",
           "collected episodes record the next episode's seed", ("tests/test_collect.py",)),
    Mutant("state-yaw-cos-sin-swapped", "sedino_jax/sim/privileged.py",
           "return jnp.concatenate([p, jnp.stack([jnp.sin(y), jnp.cos(y), extra])])",
           "return jnp.concatenate([p, jnp.stack([jnp.cos(y), jnp.sin(y), extra])])",
           "the state encoder's object yaw written as (cos, sin)", ("tests/test_policy_learning.py",)),
    Mutant("ema-no-warmup", "train/policy_loop.py",
           "return jnp.minimum(ema, (1.0 + t) / (10.0 + t))", "return jnp.minimum(ema, 1.0 + 0.0 * t)",
           "the EMA without its warm-up (decay at its maximum from step 0)",
           ("tests/test_policy_learning.py",)),
    Mutant("action-norm-not-undone", "sedino_jax/policies/head.py",
           'return chunks * norm["action_std"] + norm["action_mean"]',
           'return chunks + norm["action_mean"]',
           "the policy's standardised actions are not scaled back", ("tests/test_policy_learning.py",)),
    Mutant("val-split-overlaps-train", "train/policy_data.py",
           "if int(e[\"episode\"]) not in val_set], np.int64)", "], np.int64)",
           "validation episodes are also trained on", ("tests/test_policy_learning.py",)),
    Mutant("crop-offset-floor", "sedino_jax/towers/image.py",
           "return round((resized - size) / 2)", "return (resized - size) // 2",
           "the trainer's center crop (host and device) floors its offsets instead of rounding half to even",
           ("tests/test_train_aligner.py",)),
    # ------------------------------------------------------------------ the commands and their logging
    Mutant("cli-quiet-shows-info", "sedino_jax/cli/__init__.py",
           "level = logging.WARNING if args.quiet else", "level = logging.INFO if args.quiet else",
           "-q lets the info lines through", ("tests/test_logging.py",)),
    Mutant("cli-subcommand-undoes-top-flags", "sedino_jax/cli/__init__.py",
           "default = False if top else argparse.SUPPRESS", "default = False",
           "a subcommand's own -q/-v default undoes `sedino -q CMD`", ("tests/test_logging.py",)),
    Mutant("log-debug-by-default", "sedino_jax/log.py",
           "    _root.setLevel(logging.INFO)", "    _root.setLevel(logging.DEBUG)",
           "used from Python, debug lines reach stdout", ("tests/test_logging.py",)),
    Mutant("compute-module-parses-arguments", "weights_conversion/aligner.py",
           "import os\nimport re\n", "import argparse\nimport os\nimport re\n",
           "a conversion module imports argparse again",
           ("tests/test_imports.py::test_only_the_commands_package_parses_arguments",)),
    Mutant("cli-help-imports-jax", "sedino_jax/cli/env.py",
           'SUITE_CHOICES = (*ENV_SUITES, "all")',
           "from sedino_jax.policies.collect import SUITE_CHOICES",
           "building the parser (sedino --help) imports jax again",
           ("tests/test_imports.py::test_the_command_parser_is_built_without_jax",)),
    # ------------------------------------------------------------------ the wheel
    Mutant("wheel-without-classnames", "pyproject.toml",
           'eval = ["classnames/*.txt"]', "eval = []",
           "the wheel leaves out the benchmarks' class-name files", ("tests/test_wheel.py",)),
    # ------------------------------------------------------------------ the VLA ecosystem: LeRobot, openpi
    Mutant("msgpack-shape-reversed", "sedino_jax/policies/wire.py",
           'b"shape": obj.shape}', 'b"shape": obj.shape[::-1]}',
           "msgpack-numpy arrays sent with their shape reversed (not openpi-client's bytes)",
           ("tests/test_serving.py::test_msgpack_numpy_bytes_are_openpi_clients",)),
    Mutant("msgpack-dtype-name", "sedino_jax/policies/wire.py",
           'b"dtype": obj.dtype.str, b"shape"', 'b"dtype": obj.dtype.name, b"shape"',
           "msgpack-numpy dtypes by name, not numpy's byte-order string",
           ("tests/test_serving.py::test_msgpack_numpy_bytes_are_openpi_clients",)),
    Mutant("libero-keeps-droll", "sedino_jax/policies/remote.py",
           "LIBERO_KEEP = (0, 1, 2, 5, 6)", "LIBERO_KEEP = (0, 1, 2, 3, 6)",
           "LIBERO's 7-D action mapped with droll where dyaw belongs",
           ("tests/test_serving.py::test_libero_actions_drop_roll_and_pitch_with_a_warning",)),
    Mutant("ensemble-newest-weighted-most", "sedino_jax/policies/remote.py",
           "order = (count[:, None] - 1) - ages[None]", "order = np.broadcast_to(ages[None], valid.shape)",
           "the remote temporal ensemble weights the newest chunk most (ACT weights the oldest)",
           ("tests/test_serving.py::test_chunk_executor_is_the_rollouts_ensemble_and_openpis_replanning",)),
    Mutant("export-frames-interleaved", "sedino_jax/policies/lerobot.py",
           'order = np.lexsort((arrays["step"], arrays["episode"]))',
           'order = np.lexsort((arrays["episode"], arrays["step"]))',
           "the LeRobot export orders frames by step before episode",
           ("tests/test_lerobot_export.py::test_png_export_reads_back_frame_for_frame_in_lerobots_reader",)),
    Mutant("export-quantile-target", "sedino_jax/policies/lerobot_stats.py",
           "values.append(_quantile(hist.astype(np.float64), edges, q * m))",
           "values.append(_quantile(hist.astype(np.float64), edges, q * (m - 1)))",
           "the export's histogram quantiles aim at q (M - 1) samples, not LeRobot's q M",
           ("tests/test_lerobot_export.py::test_stats_are_lerobots",)),
    Mutant("export-video-offset", "sedino_jax/policies/lerobot.py",
           'row[f"videos/{key}/from_timestamp"] = float(lo) / fps',
           'row[f"videos/{key}/from_timestamp"] = float(lo + 1) / fps',
           "an episode's video starts one frame late in the LeRobot episodes table",
           ("tests/test_lerobot_export.py::test_video_export_decodes_within_the_codecs_error",)),
    # ------------------------------------------------------------------ trainable visual encoders
    Mutant("cnn-keypoints-yx", "sedino_jax/policies/cnn.py",
           "grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], -1)",
           "grid = jnp.stack([ys.reshape(-1), xs.reshape(-1)], -1)",
           "spatial-softmax keypoints as (y, x) instead of (x, y)",
           ("tests/test_cnn.py::test_spatial_softmax_of_one_hot_maps_gives_the_hot_pixels_coordinates",)),
    Mutant("cnn-groupnorm-groups", "sedino_jax/policies/cnn.py",
           "return max(1, channels // group_size)", "return max(1, channels // (2 * group_size))",
           "GroupNorm over groups of 32 channels instead of 16",
           ("tests/test_cnn.py::test_groupnorm_of_a_block_normalises_groups_of_sixteen_channels",)),
    Mutant("shift-zero-pad", "sedino_jax/policies/cnn.py",
           'padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")',
           'padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)))',
           "the random shift pads with zeros instead of replicating the edge",
           ("tests/test_cnn.py::test_random_shift_is_an_edge_padded_crop_per_image",)),
    Mutant("shift-one-offset-per-batch", "sedino_jax/policies/cnn.py",
           "offsets = jax.random.randint(rng, (images.shape[0], 2), 0, 2 * pad + 1)",
           "offsets = jnp.repeat(jax.random.randint(rng, (1, 2), 0, 2 * pad + 1), images.shape[0], 0)",
           "one random shift for the whole batch instead of one per image",
           ("tests/test_cnn.py::test_random_shift_is_an_edge_padded_crop_per_image",)),
    Mutant("stream-shard-border", "sedino_jax/policies/stream.py",
           'shards = np.searchsorted(self.bounds, rows, side="right") - 1',
           'shards = np.searchsorted(self.bounds, rows, side="left") - 1',
           "a shard's first row is read from the shard before it",
           ("tests/test_cnn.py::test_streamed_batches_are_the_npz_frames_in_the_order_of_the_step_rows",)),
    Mutant("stream-ignores-step", "sedino_jax/policies/stream.py",
           "if self._it is None or step != self._next:", "if self._it is None:",
           "the streaming source serves the next batch in line, whatever step is asked (a resume's rows)",
           ("tests/test_cnn.py::test_streamed_batches_are_the_npz_frames_in_the_order_of_the_step_rows",)),
    Mutant("finetune-blocks-reordered", "sedino_jax/policies/finetune.py",
           "lambda f, t: jnp.concatenate([f.astype(t.dtype), t])",
           "lambda f, t: jnp.concatenate([t, f.astype(t.dtype)])",
           "the fine-tuned blocks run first instead of last",
           ("tests/test_cnn.py::test_finetuning_updates_only_the_last_blocks_and_phi_at_their_own_rate",)),
    Mutant("finetune-phi-no-gradient", "sedino_jax/policies/finetune.py",
           "total = hard + (soft - jax.lax.stop_gradient(soft))", "total = hard",
           "SeDINO's hard head selection without the straight-through gradient: φ never trains",
           ("tests/test_cnn.py::test_finetuning_updates_only_the_last_blocks_and_phi_at_their_own_rate",)),
]


def copy_tree(destination: Path) -> Path:
    target = destination / "repo"
    shutil.copytree(ROOT, target, ignore=IGNORE, symlinks=True)
    return target


def environment(copy: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(copy), JAX_PLATFORMS="cpu", PYTHONDONTWRITEBYTECODE="1")
    return env


def check_isolation(copy: Path) -> None:
    """The copy's package must be the one imported (not the editable install of the original)."""
    out = subprocess.run([sys.executable, "-c", "import sedino_jax, weights_conversion; "
                          "print(sedino_jax.__file__); print(weights_conversion.__file__)"],
                         cwd=copy, env=environment(copy), capture_output=True, text=True, check=True)
    for line in out.stdout.split():
        if not Path(line).resolve().is_relative_to(copy.resolve()):
            raise SystemExit(f"mutants: the copy is not what gets imported ({line}); fix PYTHONPATH")


def run_mutant(mutant: Mutant, copy: Path, timeout: int) -> dict:
    path = copy / mutant.file
    original = path.read_text()
    if original.count(mutant.old) != 1:
        return {"status": "stale", "seconds": 0.0, "detail": f"'old' occurs {original.count(mutant.old)}x"}
    path.write_text(original.replace(mutant.old, mutant.new))
    start = time.time()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                               *mutant.tests], cwd=copy, env=environment(copy), capture_output=True,
                              text=True, timeout=timeout)
        tail = [line for line in proc.stdout.splitlines() if line.startswith(("FAILED", "ERROR"))]
        status = "SURVIVED" if proc.returncode == 0 else "killed"
        # exit 2 is also how parallel workers stop at -x's first failure; without a FAILED line it is a
        # collection error or crash: still a detected change, but said so
        if proc.returncode not in (0, 1) and not any(line.startswith("FAILED") for line in tail):
            status = "killed (error)"
        detail = (tail[0] if tail else proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "")
    except subprocess.TimeoutExpired:
        status, detail = "timeout", f"over {timeout} s"
    finally:
        path.write_text(original)
    return {"status": status, "seconds": round(time.time() - start, 1), "detail": detail[:300]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", default="", help="run the mutants whose name contains this")
    parser.add_argument("--json", help="write the results here as JSON")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=int, default=1200, help="seconds per mutant")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTANTS if args.only in m.name]
    if args.list:
        for m in chosen:
            print(f"{m.name:30s} {m.file:40s} {m.description}")
        return 0
    from tqdm import tqdm

    results = {}
    with tempfile.TemporaryDirectory(prefix="sedino-mutants-") as tmp:
        copy = copy_tree(Path(tmp))
        check_isolation(copy)
        for mutant in (bar := tqdm(chosen, unit="mutant")):
            bar.set_description(mutant.name)
            results[mutant.name] = {**run_mutant(mutant, copy, args.timeout), "file": mutant.file,
                                    "description": mutant.description, "tests": list(mutant.tests)}
            r = results[mutant.name]
            tqdm.write(f"{r['status']:15s} {mutant.name:30s} {r['seconds']:7.1f} s  {r['detail']}")
    survivors = [n for n, r in results.items() if r["status"] not in ("killed", "killed (error)")]
    print(json.dumps({"mutants": len(results), "not killed": survivors}))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
