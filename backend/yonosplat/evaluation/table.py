"""Markdown tables laid out like the paper's: one row per model and setting, column groups
by the number of context views (novel-view metrics, then pose AUC)."""

from __future__ import annotations

_VIEW_METRICS = (("psnr", "PSNR↑", 2), ("ssim", "SSIM↑", 3), ("lpips", "LPIPS↓", 3))
_POSE_METRICS = (("auc@5", "AUC@5↑", 1), ("auc@10", "AUC@10↑", 1), ("auc@20", "AUC@20↑", 1))


def _cell(value, digits: int, percent: bool = False) -> str:
    if value is None:
        return "–"
    return f"{value * 100:.{digits}f}" if percent else f"{value:.{digits}f}"


def _table(documents: list[dict], metrics, percent: bool) -> list[str]:
    view_counts = sorted({int(v) for d in documents for v in d.get("by_views", {})})
    header = ["Model", "Setting"] + [f"{views} views {label}" for views in view_counts for _, label, _ in metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for doc in documents:
        row = [str(doc.get("model", "?")), doc.get("settings", {}).get("description", "")]
        for views in view_counts:
            block = doc.get("by_views", {}).get(str(views), {})
            row += [_cell(block.get(name), digits, percent) for name, _, digits in metrics]
        lines.append("| " + " | ".join(row) + " |")
    return lines


def metrics_table(documents: list[dict]) -> str:
    """Both tables for one or more metrics.json documents."""
    lines = ["# Novel view synthesis", "", *_table(documents, _VIEW_METRICS, percent=False), ""]
    notes = {d["mean"].get("lpips_unavailable") for d in documents if d.get("mean", {}).get("lpips_unavailable")}
    lines += [f"LPIPS not reported: {note}" for note in sorted(notes)]
    protocols = sorted({d.get("settings", {}).get("pose_protocol", "noposplat") for d in documents})
    lines += ["", f"# Pose accuracy (AUC in %, {', '.join(protocols)} protocol)", "",
              *_table(documents, _POSE_METRICS, percent=True), ""]
    scenes = sum(d.get("mean", {}).get("scenes", 0) for d in documents)
    lines.append(f"{scenes} scene evaluation(s); means over scenes, each scene averaged over its target views.")
    return "\n".join(lines) + "\n"
