"""`sedino demo`: the whole system once, offline, learning and measured, with an HTML report.

1. Worlds: held-out MJX worlds of a suite are rendered (agent view, with the renderer's exact object labels);
   every task's instruction is split into tags.
2. Aligner: φ is trained briefly with InfoNCE on `sim` captions (object crops of other renders), and `sim`
   segmentation mIoU is measured on the held-out renders with the random φ it started from and with the
   trained φ, for the `sedino` and `dino-aligner` methods side by side.
3. Encoder: SeDINO (DINOv2 + φ + per-tag head selection) on one frame: per tag, the dense similarity
   cos(v_p, φ(t)) and the selected head's weights.
4. Policies: the scripted expert collects demonstrations, a small SeDINO policy is cloned from them, and the
   expert, the cloned policy and uniform random actions run the same held-out episodes of every task in
   parallel worlds (success with 95% Wilson intervals, a GIF).

Everything goes to DIR/report.html (self-contained) and DIR/summary.json (its JSON twin). Weights: the
`--dinov2/--clip/--aligner` flags, else converted checkpoints installed under $SEDINO_HOME
(`sedino convert ... --install`), else small random-weight towers built once under $SEDINO_HOME/random
(nothing can be downloaded offline), which every picture and the report's top say.

Modules: `inputs` (settings, options, checks, weights), `run` (the run, `run_demo`), one per stage
(`worlds`, `aligner`, `heatmaps`, `policies`), `figures` (the pictures) and `report` (the HTML page).
"""

from sedino_jax.demo.inputs import (
    FULL,
    HELD_OUT_EPISODE_SEED,
    HELD_OUT_RENDER_SEED,
    QUICK,
    DemoOptions,
    Settings,
    Weights,
    check_inputs,
    random_towers,
    resolve_weights,
)
from sedino_jax.demo.run import full_scale_commands, run_demo

__all__ = [
    "FULL",
    "HELD_OUT_EPISODE_SEED",
    "HELD_OUT_RENDER_SEED",
    "QUICK",
    "DemoOptions",
    "Settings",
    "Weights",
    "check_inputs",
    "full_scale_commands",
    "random_towers",
    "resolve_weights",
    "run_demo",
]
