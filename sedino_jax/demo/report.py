"""The demo's self-contained HTML report: pictures embedded as base64, tables, timings, the environment and
the commands that run each part at full scale. `write_report(path, summary, figures)` renders
`summary.json`'s dict; every number on the page comes from it."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CSS = """
body { font-family: system-ui, -apple-system, Segoe UI, Roboto, sans-serif; max-width: 1180px;
       margin: 2em auto;
       padding: 0 1em; color: #1d1d1f; line-height: 1.45; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.5em 0; }
figure { margin: 1em 0; } figcaption { font-size: 0.9em; color: #555; }
pre { background: #f6f8fa; padding: 0.7em; font-size: 0.85em; border-radius: 4px; white-space: pre-wrap;
      overflow-wrap: anywhere; }
.banner { padding: 0.8em 1em; border-radius: 6px; margin: 1em 0; font-weight: 600; }
.random { background: #fde8ec; color: #8a0019; border: 1px solid #f3a5b4; }
.converted { background: #e7f6ec; color: #135b2c; border: 1px solid #9fd9b0; }
.muted { color: #666; font-size: 0.9em; }
"""


def _esc(value: Any) -> str:
    return html.escape(str(value))


def _fmt(value: Any, spec: str = ".2f") -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return format(value, spec)
    return str(value)


def table(
    headers: Sequence[str], rows: Sequence[Sequence[Any]], numeric: Sequence[bool] | None = None
) -> str:
    numeric = numeric or [False] * len(headers)
    head = "".join(f"<th>{_esc(h)}</th>" for h in headers)
    body = "".join(
        "<tr>"
        + "".join(
            f'<td class="num">{_esc(c)}</td>' if numeric[i] else f"<td>{_esc(c)}</td>"
            for i, c in enumerate(row)
        )
        + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def image(data: bytes | None, caption: str, mime: str = "image/png", alt: str = "") -> str:
    if not data:
        return ""
    encoded = base64.b64encode(data).decode("ascii")
    return (
        f'<figure><img alt="{_esc(alt or caption)}" src="data:{mime};base64,{encoded}">'
        f"<figcaption>{_esc(caption)}</figcaption></figure>"
    )


def commands(lines: Sequence[str]) -> str:
    return '<p class="muted">At full scale:</p><pre>' + _esc("\n".join(lines)) + "</pre>"


# the demo's policies; "state" reads the simulator's object poses (privileged), the others what a robot sees
POLICY_ROWS = ("expert", "cloned", "state", "random")
LABELS = {"expert": "expert (privileged)", "state": "state (privileged)"}


def _policy_rows(policy: dict) -> list[list[str]]:
    rows = []
    for name in POLICY_ROWS:
        b = policy[name]
        lo, hi = b["ci95"]
        rows.append(
            [
                LABELS.get(name, name),
                f"{b['success_rate']:.3f}",
                f"[{lo:.3f}, {hi:.3f}]",
                f"{b['successes']}/{b['episodes']}",
                f"{b['mean_length']:.1f}",
                _fmt(b.get("path_length"), ".3f"),
            ]
        )
    return rows


def _per_task_rows(policy: dict) -> list[list[str]]:
    tasks = policy["expert"]["per_task"]
    rows = []
    for t, row in tasks.items():
        cells = [t, row["instruction"]]
        for name in POLICY_ROWS:
            b = policy[name]["per_task"].get(t)
            cells.append(f"{b['successes']}/{b['episodes']}" if b else "n/a")
        rows.append(cells)
    return rows


def render(summary: dict, figures: dict[str, bytes]) -> str:
    """The report's HTML."""
    parts = [
        *_header(summary),
        *_summary_section(summary),
        *_worlds_section(summary, figures),
        *_segmentation_section(summary, figures),
        *_heatmaps_section(summary, figures),
        *_policies_section(summary, figures),
        *_appendix(summary),
    ]
    return "\n".join(p for p in parts if p)


def _header(summary: dict) -> list[str]:
    """The page head, the run's line and the weights banner (random weights in red)."""
    parts = [
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>sedino demo report</title>'
        f"<style>{CSS}</style></head><body>",
        "<h1>sedino demo</h1>",
        f'<p class="muted">suite <b>{_esc(summary["suite"])}</b>, seed {summary["seed"]}, '
        f"{'--quick' if summary['quick'] else 'full'} settings, {summary['seconds']} s in all "
        f"on {_esc(', '.join(summary['environment']['devices']))}</p>",
    ]
    if summary["weights"] == "random":
        parts.append(f'<div class="banner random">{_esc(summary["weights_note"])}.</div>')
    else:
        parts.append(
            f'<div class="banner converted">Converted weights: {_esc(summary["weights_note"])}.</div>'
        )
    return parts


def _summary_section(summary: dict) -> list[str]:
    """The headline numbers: sedino mIoU per φ and vocabulary, and each policy's success."""
    seg, policy = summary["segmentation"], summary["policy"]
    head_rows = []
    for phi in ("random_aligner", "trained_aligner"):
        for vocab, title in (("class_names", "class names"), ("captions", "training captions")):
            value = seg[phi]["vocabularies"][vocab]["sedino"]["mIoU"]
            head_rows.append(
                [f"segmentation mIoU (%), sedino, {phi.replace('_aligner', ' φ')}, {title}", _fmt(value)]
            )
    for name in POLICY_ROWS:
        b = policy[name]
        head_rows.append(
            [
                f"policy success, {LABELS.get(name, name)}",
                f"{b['success_rate']:.3f} [{b['ci95'][0]:.3f}, {b['ci95'][1]:.3f}]",
            ]
        )
    return ["<h2>Summary</h2>", table(["what", "value"], head_rows, [False, True])]


def _worlds_section(summary: dict, figures: dict[str, bytes]) -> list[str]:
    """1. The held-out renders, every task's instruction and tags."""
    worlds = summary["worlds"]
    return [
        "<h2>1. Worlds, instructions and tags</h2>",
        f"<p>{worlds['renders']} held-out worlds of the <b>{_esc(summary['suite'])}</b> suite rendered at "
        f"{worlds['size']}×{worlds['size']} (seeds from {worlds['first_seed']}); render i runs task i mod "
        "10. Each instruction is split into the object tags the encoder attends to.</p>",
        table(
            ["task", "instruction", "tags"],
            [[t["task"], t["instruction"], " | ".join(t["tags"])] for t in worlds["tasks"]],
        ),
        image(figures.get("worlds"), "Held-out renders and their ground-truth object labels."),
        commands(summary["commands"]["worlds"]),
    ]


VOCABULARY_TITLES = {"class_names": "class names (standard)", "captions": "training captions"}


def _segmentation_tables(seg: dict) -> list[str]:
    """The vocabularies, every (vocabulary, method, φ) row of metrics, and the per-class IoU."""
    titles = VOCABULARY_TITLES
    methods = list(seg["random_aligner"]["methods"])
    phis = [k for k in seg if k.endswith("_aligner")]
    vocabs = list(seg["random_aligner"]["vocabularies"])
    seg_rows = []
    for vocab in vocabs:
        for m in methods:
            for phi in phis:
                r = seg[phi]["vocabularies"][vocab][m]
                seg_rows.append(
                    [
                        titles.get(vocab, vocab),
                        m,
                        phi.replace("_aligner", " φ"),
                        _fmt(r["mIoU"]),
                        _fmt(r["aAcc"]),
                        _fmt(r["mAcc"]),
                        r["images"],
                    ]
                )
    columns = [(v, p) for v in vocabs for p in phis]
    class_rows = [
        [c] + [_fmt(seg[p]["vocabularies"][v]["sedino"]["per_class"][c]["IoU"]) for v, p in columns]
        for c in seg["classes"]
    ]
    vocab_rows = [
        [
            titles.get(v, v),
            " | ".join("; ".join(names) for names in seg["vocabularies"][v]["classes"]),
            ", ".join(seg["vocabularies"][v]["templates"])
            if isinstance(seg["vocabularies"][v]["templates"], list)
            else seg["vocabularies"][v]["templates"],
        ]
        for v in vocabs
    ]
    return [
        table(["vocabulary", "classes (label order; synonyms by ;)", "templates"], vocab_rows),
        table(
            ["vocabulary", "method", "aligner", "mIoU (%)", "aAcc (%)", "mAcc (%)", "images"],
            seg_rows,
            [False, False, False, True, True, True, True],
        ),
        '<p class="muted">Per-class IoU (%), sedino method:</p>',
        table(
            ["class"] + [f"{p.replace('_aligner', ' φ')}, {titles.get(v, v)}" for v, p in columns],
            class_rows,
            [False] + [True] * len(columns),
        ),
    ]


def _segmentation_section(summary: dict, figures: dict[str, bytes]) -> list[str]:
    """2. φ's training and the segmentation of the held-out renders with each φ."""
    seg = summary["segmentation"]
    tr = summary["aligner_training"]
    cfg = tr["config"]
    return [
        "<h2>2. Aligner φ: training and segmentation</h2>",
        f"<p>φ ({_esc(cfg['act'])} MLP) trained for {tr['steps']} steps of symmetric InfoNCE (batch "
        f"{cfg['batch_size']}, lr {cfg['lr']}) on <code>{_esc(cfg['data'])}</code> captions (each crop's "
        "benchmark class name written with one of Talk2DINO's 7 templates, the text the headline "
        "segmentation embeds its classes with): object crops "
        f"of {cfg['sim_worlds']} renders at {cfg['sim_image_size']} px, resized to {cfg['image_size']} px. "
        f"Final training loss {_fmt(tr['final_loss'], '.4f')}, validation loss "
        f"{_fmt(tr['val_loss'], '.4f')}, validation recall@1 image→text "
        f"{_fmt(tr['recall@1']['image_to_text'], '.3f')}, text→image "
        f"{_fmt(tr['recall@1']['text_to_image'], '.3f')} (captions repeat across renders, so a caption equal "
        "to the right one counts as a hit).</p>",
        image(figures.get("aligner_curves"), "Aligner training: loss and validation retrieval."),
        f"<p>Segmentation of the {seg['images']} held-out renders (the <code>sim</code> dataset, background "
        f"constant {_esc(seg['protocol']['background'])} in {_esc(seg['protocol']['activation'])} space, "
        f"{seg['protocol']['size']} px windows) with the φ the trainer started from (random) and the trained "
        "φ. <code>sedino</code> weights each class's cosine map by the head its text selects; "
        "<code>dino-aligner</code> is the plain cos(v_p, φ(t)) of Talk2DINO. Two vocabularies: the "
        "benchmark's class names with Talk2DINO's templates (the standard protocol, the headline number), "
        "and per class the captions φ was trained on. φ is trained on the first one's own text, so it can "
        "show what φ learned even when the text tower is random and carries nothing to new words.</p>",
        *_segmentation_tables(seg),
        image(figures.get("miou"), "mIoU per vocabulary, method and aligner."),
        image(figures.get("segmentation"), "Held-out renders: ground truth and the sedino method's labels."),
        commands(summary["commands"]["aligner"]),
    ]


def _heatmaps_section(summary: dict, figures: dict[str, bytes]) -> list[str]:
    """3. The encoder on one frame: per tag the selected head and the dense similarity."""
    hm = summary["heatmaps"]
    return [
        "<h2>3. SeDINO encoder: per-tag head selection</h2>",
        f"<p>Render {_esc(hm['render'])}, instruction “{_esc(hm['instruction'])}”, the trained φ. For each "
        "tag t: the dense similarity cos(v_p, φ(t)) over the patches, and the attention weights of the head "
        "whose embedding is closest to φ(t). Output features: "
        f"{_esc(tuple(hm['features_shape']))}.</p>",
        table(
            ["tag", "selected head", "margin", "head similarities", "cos range"],
            [
                [
                    t["tag"],
                    t["head"],
                    f"{t['margin']:.4f}",
                    " ".join(f"{s:+.3f}" for s in t["similarities"]),
                    f"[{t['dense_similarity_range'][0]:+.3f}, {t['dense_similarity_range'][1]:+.3f}]",
                ]
                for t in hm["tags"]
            ],
        ),
        image(figures.get("heatmaps"), "Per tag: frame, dense similarity, selected head's weights."),
        commands(summary["commands"]["encoder"]),
    ]


def _policies_section(summary: dict, figures: dict[str, bytes]) -> list[str]:
    """4. Demonstrations, behaviour cloning and the three policies on the same held-out episodes."""
    policy = summary["policy"]
    demos, training = policy["demonstrations"], policy["training"]
    return [
        "<h2>4. Demonstrations, behaviour cloning and closed-loop evaluation</h2>",
        f"<p>The scripted expert ran {demos['collected']} episodes ({demos['per_task']} per task) and kept "
        f"{demos['kept']} successful ones ({demos['steps']} steps, agentview {policy['image_size']} px). A "
        f"SeDINO policy (frozen towers, trained φ, 2×2 pooled tokens, a small attention head predicting "
        f"4-step action chunks) was cloned for {training['steps']} steps (loss "
        f"{_fmt(training['first_loss'], '.4f')} → {_fmt(training['final_loss'], '.4f')}). A state policy "
        "(PRIVILEGED: it reads every object's position and yaw and the drawer from the simulator, as a "
        "robot cannot) was cloned from the same demonstrations "
        f"({policy.get('state_training', {}).get('steps', 'n/a')} steps): it shows whether the "
        "demonstrations and the trainer can teach the tasks at all, apart from what the towers can see. "
        "The expert, both cloned policies and uniform random actions then ran the same "
        f"{policy['expert']['episodes']} "
        f"held-out episodes ({policy['episodes_per_task']} per task, seeds from {policy['held_out_seed']}, "
        f"{policy['episode_steps']}-step budget) in rounds of {policy['worlds_per_round']} parallel worlds "
        "through one compiled rollout program.</p>",
        table(
            ["policy", "success", "95% Wilson CI", "successes", "mean length", "path length (m)"],
            _policy_rows(policy),
            [False, True, False, True, True, True],
        ),
        table(["task", "instruction", *(LABELS.get(n, n) for n in POLICY_ROWS)], _per_task_rows(policy)),
        image(figures.get("success"), "Success per policy with 95% Wilson intervals."),
        image(figures.get("bc_loss"), "Behaviour-cloning loss."),
        image(
            figures.get("rollout_gif"),
            "Held-out episodes of the three policies (also rollout.gif).",
            mime="image/gif",
        ),
        commands(summary["commands"]["policies"]),
    ]


def _appendix(summary: dict) -> list[str]:
    """Timings, the environment and the weights, then the page's end."""
    env = summary["environment"]
    return [
        "<h2>Timings</h2>",
        table(
            ["part", "seconds"],
            [[k, v] for k, v in summary["timings"].items()] + [["total", summary["seconds"]]],
            [False, True],
        ),
        "<h2>Environment</h2>",
        table(
            ["", ""],
            [
                ["python", env["python"]],
                ["platform", env["platform"]],
                ["JAX backend", env["backend"]],
                ["devices", ", ".join(env["devices"])],
                ["CPU cores", env["cpu_count"]],
            ]
            + [[k, v or "not installed"] for k, v in env["versions"].items()],
        ),
        "<h2>Weights</h2>",
        table(
            ["tower", "checkpoint"],
            [
                ["DINOv2", summary["towers"]["dinov2"]],
                ["CLIP", summary["towers"]["clip"]],
                ["installed aligner", summary["towers"]["aligner"] or "none"],
            ],
        ),
        commands(summary["commands"]["weights"]),
        '<p class="muted">Every number on this page is in summary.json beside it.</p>',
        "</body></html>",
    ]


def write_report(path: str | Path, summary: dict, figures: dict[str, bytes]) -> Path:
    path = Path(path)
    path.write_text(render(summary, figures), encoding="utf-8")
    return path.absolute()
