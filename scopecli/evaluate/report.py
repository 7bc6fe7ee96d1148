"""What `scope eval` prints and saves: Markdown tables, CSV, JSON and plots."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from scopecli.core.files import write_atomic
from scopecli.evaluate.runs import CONTAINMENT_THRESHOLDS


def json_safe(value: object) -> object:
    """`value` with every NaN or infinite number as None (null): JSON has no such numbers, and
    a metric over nothing (MOTA of a sequence without objects: -inf) is undefined, not a value."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def markdown(rows: list[dict[str, object]], columns: list[tuple[str, str, str]]) -> str:
    """A Markdown table; columns are (key, header, format); a dict cell lists its items."""
    def cell(value: object, f: str) -> str:
        if isinstance(value, dict):
            return ", ".join(f"{k} {format(v, f)}" for k, v in value.items()) or "-"
        return format(value, f) if f else str(value)

    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(cell(r[k], f) for k, _, f in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


FALLBACK = ("fallback", "in its place", "")  # the fixed schedule that ran instead of a learned policy
PIPELINE_COLUMNS = [("policy", "policy", ""), FALLBACK, ("AP50", "AP@0.5", ".3f"), ("AP50_per_class", "AP@0.5 per class", ".3f"),
                    ("AP", "AP@[.5:.95]", ".3f"),
                    ("MOTA", "MOTA", ".3f"), ("IDF1", "IDF1", ".3f"), ("HOTA", "HOTA", ".3f"), ("DetA", "DetA", ".3f"),
                    ("AssA", "AssA", ".3f"), ("keyframe_ratio", "key-frames", ".2f"),
                    ("detector_calls_per_frame", "detector calls / frame", ".2f"),
                    ("megapixels_per_frame", "MP / frame", ".3f"), ("fps", "fps", ".1f"),
                    ("ms_decode", "decode ms", ".1f"), ("ms_policy", "policy ms", ".1f"),
                    ("ms_detect", "detect ms", ".1f"), ("ms_track", "track ms", ".1f"), ("ms_write", "write ms", ".1f")]


def recall_columns(thresholds=CONTAINMENT_THRESHOLDS) -> list[tuple[str, str, str]]:
    return [("policy", "policy", ""), ("keyframe_ratio", "key-frames", ".3f")] + \
           [(f"recall@{c:.1f}", f"recall @{c:.1f}", ".3f") for c in thresholds]


BUDGET_COLUMNS = [("sequence", "sequence", ""), ("budget", "budget", "g"), ("policy", "policy", ""), FALLBACK,
                  ("detector_calls_per_frame", "calls / frame", ".3f"), ("AP50", "AP@0.5", ".3f"),
                  ("AP50_lead", "AP@0.5 - round-robin's", "+.3f"), ("MOTA", "MOTA", ".3f"),
                  ("HOTA", "HOTA", ".3f"), ("latency_median", "discovery median", ".0f"),
                  ("latency_p90", "discovery p90", ".0f"), ("ideal_tracked", "ideal-detector recall", ".3f"),
                  ("oracle_tracked", "oracle's", ".3f"), ("gap_closed", "gap closed", ".2f")]

RESULT_COLUMNS = [c for c in PIPELINE_COLUMNS
                  if c[0] in ("policy", "AP50", "AP50_per_class", "AP", "MOTA", "IDF1", "HOTA", "DetA", "AssA")]


def sequence_table(rows: list[dict]) -> str:
    """Per sequence, each policy's AP@0.5 and detector calls a frame; last, each one's weakest."""
    policies = [k for k in rows[0] if k not in ("sequence", "frames")]

    def cell(value: dict) -> str:
        calls = f" ({value['calls']:.2f})" if value["calls"] is not None else ""
        return f"{value['AP50']:.3f}{calls}" + (f" {value['of']}" if "of" in value else "")

    head = "| sequence | frames | " + " | ".join(policies) + " |"
    rule = "|" + "---|" * (len(policies) + 2)
    body = [f"| {r['sequence']} | {r['frames'] if r['frames'] is not None else ''} | "
            + " | ".join(cell(r[p]) for p in policies) + " |" for r in rows]
    return "\n".join([head, rule, *body])


def text(rows: list[dict], recall: list[dict], thresholds: list[float], notes: list[str], setting: str,
         title: str = "Pipeline", columns: list[tuple[str, str, str]] = PIPELINE_COLUMNS,
         sequences: list[dict] | None = None) -> str:
    """The tables `scope eval` prints: the pipeline's (or the result files'), per sequence where
    there are several, then the ideal recall's, then notes."""
    lines = [f"{title} ({setting}):", "", markdown(rows, columns)]
    if sequences:
        known = any(c["calls"] is not None for r in sequences for c in r.values() if isinstance(c, dict))
        calls = ", detector calls a frame in brackets" if known else ""  # result files do not say
        lines += ["", f"Per sequence (AP@0.5{calls}; last, each policy's weakest sequence):", "",
                  sequence_table(sequences)]
    if recall:
        lines += ["", "Policy alone, ideal detector and ideal tracker (recall of object-frames):", "",
                  markdown(recall, recall_columns(thresholds))]
    lines += [f"\nNote: {n}" for n in notes]
    return "\n".join(lines)


def csv_text(table: list[dict]) -> str:
    buffer = io.StringIO()
    keys = list(dict.fromkeys(k for row in table for k in row if k != "pr"))
    writer = csv.DictWriter(buffer, keys, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(table)
    return buffer.getvalue()


def budget_text(rows: list[dict], setting: str) -> str:
    """The table of `scope eval --budgets`."""
    return "\n".join([f"Budgets ({setting}; discovery in frames from a vehicle's first labelled frame to its first "
                      "tracked one; recall of object-frames with the ideal detector and the real tracker):", "",
                      markdown(rows, BUDGET_COLUMNS)])


def save_budgets(output: Path, rows: list[dict]) -> None:
    """budgets.csv and eval.json's `budgets`."""
    write_atomic(output / "budgets.csv", csv_text(rows))
    write_atomic(output / "eval.json", json.dumps(json_safe({"budgets": rows}), indent=2, allow_nan=False) + "\n")


def save(output: Path, rows: list[dict], recall: list[dict], thresholds: list[float], notes: list[str],
         sequences: list[dict] | None = None) -> None:
    """pipeline.csv, per_sequence.csv (several sequences), ideal_recall.csv and its plot,
    eval.json, and a precision-recall plot per policy."""
    plain = [{k: v for k, v in r.items() if k != "pr"} for r in rows]
    flat = [{**{k: v for k, v in r.items() if k != "AP50_per_class"},
             **{f"AP50_{c}": v for c, v in r.get("AP50_per_class", {}).items()}} for r in plain]
    write_atomic(output / "pipeline.csv", csv_text(flat))
    if sequences:
        write_atomic(output / "per_sequence.csv", csv_text(
            [{"sequence": r["sequence"], "frames": r["frames"],
              **{f"{p} {k}": v for p, cell in r.items() if isinstance(cell, dict) for k, v in cell.items()}}
             for r in sequences]))
    if recall:
        write_atomic(output / "ideal_recall.csv", csv_text(recall))
        plot_recall(recall, thresholds, output / "ideal_recall.png")
    report = json_safe({"pipeline": plain, **({"per_sequence": sequences} if sequences else {}),
                        "ideal_recall": recall, "notes": notes})
    write_atomic(output / "eval.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    for r in rows:
        plot_pr(r, output / f"pr_{r['policy'].replace(':', '_').replace('+', '_')}.png")


def plot_pr(row: dict[str, object], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.plot(row["pr"]["recall"], row["pr"]["precision"], lw=2)
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title=f"{row['policy']}: AP@0.5 = {row['AP50']:.3f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_recall(rows: list[dict[str, object]], thresholds, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for r in rows:
        ax.plot(thresholds, [r[f"recall@{c:.1f}"] for c in thresholds], marker="o",
                label=f"{r['policy']} ({r['keyframe_ratio']:.0%} key-frames)")
    ax.set(xlabel="containment threshold", ylabel="recall (ideal detector and tracker)", ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
