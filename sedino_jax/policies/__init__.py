"""Policies that act in the simulator from CLIP, DINOv2 or SeDINO features.

- `features`: frozen towers -> pooled patch tokens of rendered frames (on-device preprocessing);
- `model`: the Flax head with action chunking, `PolicyModel` (module + params + config + towers) and its
  `sim.policy.Policy` for the jitted rollout;
- `data`: demonstrations on disk (sharded numpy, one record per step grouped by episode) and their reader;
- `collect`: expert demonstrations in parallel worlds (`sedino collect`);
- `metrics`: Wilson intervals, jerk and path length, per-task / per-suite summaries.
Training lives in train/policy.py (`sedino train policy`), evaluation in eval/policy.py
(`sedino eval policy`).
"""
