"""Markdown tables in the shape of the paper's Tables 1, 2 and 6, and the results files."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from fsfnet.evaluate.methods import display_name
from fsfnet.evaluate.runner import Results
from fsfnet.labels import FRAME_INTERVAL_S
from fsfnet.metrics import SEMANTIC_NAMES

# The paper's tables show 16 class columns: "others" is left out there (it still counts in
# the mIoU and is in results.json).
TABLE_CLASSES: tuple[str, ...] = SEMANTIC_NAMES[1:]
SHORT_NAMES: dict[str, str] = {
    "construction_vehicle": "const. veh.",
    "driveable_surface": "drive. suf.",
    "other_flat": "other flat",
    "traffic_cone": "traffic cone",
}
PROTOCOL_NOTES: dict[str, str] = {
    "occworld": "OccWorld protocol: all voxels; mIoU over classes 0-16, absent classes count 100",
    "occ3d": "Occ3D protocol: voxels inside mask_camera; classes with an empty union skipped",
}

CSV_FIELDS: tuple[str, ...] = (
    "protocol",
    "history",
    "future",
    "method",
    "kind",
    "horizon",
    "seconds",
    "metric",
    "value",
)


def _fmt(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.2f}"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def header(results: Results) -> str:
    """One line naming the protocol, sample count and frame counts of the numbers."""
    return (
        f"Protocol: **{results.protocol}** ({PROTOCOL_NOTES[results.protocol]}); "
        f"{results.samples} samples, {results.history} history -> {results.future} future frames."
    )


def occupancy_table(results: Results, bev: bool = False) -> str:
    """Table 1 (3D) or Table 2 (BEV): rows method x Next-k; IoU, mIoU, the class columns."""
    names = [SHORT_NAMES.get(c, c) for c in TABLE_CLASSES]
    first = ["BEV IoU", "BEV mIoU"] if bev else ["IoU", "mIoU"]
    lines = [_row(["Method", "Frame", *first, *names]), _row(["---"] * (4 + len(names)))]
    for h in range(results.future):
        for name, report in results.methods.items():
            m = report.horizons[h]
            per_class = m.bev_per_class if bev else m.per_class
            scores = [m.bev_iou, m.bev_miou] if bev else [m.iou, m.miou]
            cells = [display_name(name), f"Next-{h + 1}", *map(_fmt, scores)]
            lines.append(_row(cells + [_fmt(per_class[c]) for c in TABLE_CLASSES]))
    return "\n".join(lines)


def summary_table(results: Results) -> str:
    """IoU / mIoU at 1 s / 2 s / 3 s and their mean (OccWorld's summary); '' if too short."""
    keys = [
        k
        for k in ("1s", "2s", "3s", "avg")
        if any(k in r.summary for r in results.methods.values())
    ]
    if not keys:
        return ""
    lines = [
        _row(["Method", *[f"mIoU {k}" for k in keys], *[f"IoU {k}" for k in keys]]),
        _row(["---"] * (1 + 2 * len(keys))),
    ]
    for name, report in results.methods.items():
        mious = [_fmt(report.summary[k]["miou"]) for k in keys]
        ious = [_fmt(report.summary[k]["iou"]) for k in keys]
        lines.append(_row([display_name(name), *mious, *ious]))
    return "\n".join(lines)


def planning_table(results: Results) -> str:
    """Table 6: L2 (m) and collision rate (%) at 1 s / 2 s / 3 s and avg; '' if none."""
    if not results.planning:
        return ""
    first = next(iter(results.planning.values()))
    times = [k for k in ("1s", "2s", "3s") if k in first.l2] + ["avg"]
    lines = [
        _row(["Method", *[f"L2 {t}" for t in times], *[f"Col. {t}" for t in times]]),
        _row(["---"] * (1 + 2 * len(times))),
    ]
    for name, report in results.planning.items():
        l2 = [_fmt(report.l2[t]) for t in times]
        col = [f"{report.collision[t]:.3f}" for t in times]
        lines.append(_row([display_name(name), *l2, *col]))
    return "\n".join(lines)


def markdown(results: Results) -> str:
    """Every table with its title, as printed by ``fsfnet eval``."""
    parts = [
        header(results),
        "### 4D occupancy forecasting (Table 1)",
        occupancy_table(results),
        "### BEV occupancy forecasting (Table 2)",
        occupancy_table(results, bev=True),
    ]
    summary = summary_table(results)
    if summary:
        parts += ["### Summary at 1 s / 2 s / 3 s", summary]
    planning = planning_table(results)
    if planning:
        parts += [
            f"### Planning (Table 6): L2 (m) and collision rate (%), mean over the steps up to "
            f"t; {results.planning_box} ego box; steps where the ground truth collides "
            "are not counted",
            planning,
        ]
    return "\n\n".join(parts) + "\n"


def csv_rows(results: Results) -> list[dict[str, Any]]:
    """Long-format rows of every number.

    Columns :data:`CSV_FIELDS`: the protocol and the history / future frame counts of the run,
    then ``method, kind, horizon, seconds, metric, value``.
    """
    rows: list[dict[str, Any]] = []
    for name, report in results.methods.items():
        for m in report.horizons:
            values: dict[str, float | None] = {
                "iou": m.iou,
                "miou": m.miou,
                "bev_iou": m.bev_iou,
                "bev_miou": m.bev_miou,
            }
            values.update({f"iou_{c}": v for c, v in m.per_class.items()})
            values.update({f"bev_iou_{c}": v for c, v in m.bev_per_class.items()})
            for metric, value in values.items():
                rows.append(
                    {
                        "method": name,
                        "kind": "occupancy",
                        "horizon": m.horizon,
                        "seconds": m.seconds,
                        "metric": metric,
                        "value": "" if value is None else value,
                    }
                )
    for name, plan in results.planning.items():
        for metric in ("l2", "l2_at", "collision", "collision_at"):
            for key, value in getattr(plan, metric).items():
                seconds = "" if key == "avg" else float(key[:-1])
                horizon = "avg" if key == "avg" else round(float(key[:-1]) / FRAME_INTERVAL_S)
                rows.append(
                    {
                        "method": name,
                        "kind": "planning",
                        "horizon": horizon,
                        "seconds": seconds,
                        "metric": metric,
                        "value": value,
                    }
                )
    setting = {"protocol": results.protocol, "history": results.history, "future": results.future}
    return [{**row, **setting} for row in rows]


def write_results(
    results: Results, out_dir: str | Path, source: dict[str, Any] | None = None
) -> tuple[Path, Path]:
    """Write ``results.json`` and ``results.csv`` into ``out_dir``; return their paths.

    ``source`` (what was evaluated: data folder, split, info pickle, checkpoint) is stored in
    ``results.json`` under ``"source"`` so that a result file says what it measured.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "results.json"
    document = results.to_dict()
    if source is not None:
        document["source"] = {k: None if v is None else str(v) for k, v in source.items()}
    json_path.write_text(json.dumps(_jsonable(document), indent=2) + "\n")
    csv_path = out / "results.csv"
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(CSV_FIELDS))
        writer.writeheader()
        writer.writerows(csv_rows(results))
    return json_path, csv_path


def _jsonable(value: Any) -> Any:
    """NaN becomes null (JSON has no NaN)."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value
