"""A sweep's files: results.csv, results.json, summary.md (mean and median per system and config)
and sweep.png (an ATE box plot per system and config), all written atomically."""

from __future__ import annotations

import csv
import io
import json
import statistics
from pathlib import Path

from flockmap.io.atomic import atomic_write_figure, atomic_write_json, atomic_write_text
from flockmap.sweep.tasks import COLUMNS, NOT_APPLICABLE

METRICS = (("ate_rmse_m", "ATE RMSE [m]", ".4f"), ("rpe_trans_rmse_m", "RPE trans [m]", ".4f"),
           ("rpe_rot_rmse_deg", "RPE rot [deg]", ".3f"), ("fps", "fps", ".1f"))


def results_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in COLUMNS})
    return buf.getvalue()


def groups(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    """Rows by (system, config), in the sweep's order."""
    out: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        out.setdefault((row["system"], row["config"]), []).append(row)
    return out


def summary_markdown(outcome, sweep) -> str:
    rows = outcome.rows
    lines = [f"# Sweep `{sweep.source}`", "",
             f"{len(rows)} tasks: {outcome.ran} run now on {outcome.executor}, {outcome.reused} finished earlier, "
             f"{outcome.failed} failed; {outcome.wall_s:.1f} s.", "",
             "Mean and median over the datasets that finished (n); ATE after SE(3) alignment, as evo.", "",
             "| system | config | n | failed | " + " | ".join(f"{label} mean | median" for _, label, _ in METRICS) + " |",
             "|---|---|---|---|" + "---|---|" * len(METRICS)]
    for (system, config), members in groups(rows).items():
        ok = [r for r in members if r["status"] == "ok"]
        cells = []
        for key, _, spec in METRICS:
            vals = [r[key] for r in ok if r[key] is not None]
            cells += [format(statistics.fmean(vals), spec), format(statistics.median(vals), spec)] if vals else ["n/a"] * 2
        lines.append(f"| {system} | {config} | {len(ok)} | {len(members) - len(ok)} | " + " | ".join(cells) + " |")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["", "## Failed tasks", ""]
        lines += [f"- {r['dataset']} {r['system']}{'' if r['config'] == NOT_APPLICABLE else ' ' + r['config']}: "
                  f"{r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def plot_sweep(path: Path, rows: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, labels = [], []
    for (system, config), members in groups(rows).items():
        data.append([r["ate_rmse_m"] for r in members if r["status"] == "ok" and r["ate_rmse_m"] is not None])
        labels.append(system if config == NOT_APPLICABLE else f"{system}\n{config}")
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(labels) + 1.5), 4.5), dpi=110)
    for k, vals in enumerate(data, 1):
        if vals:
            ax.boxplot([vals], positions=[k], widths=0.5)
            ax.plot([k] * len(vals), vals, "k.", alpha=0.6)
        else:
            ax.text(k, 0.5, "no ATE", ha="center", va="center", transform=ax.get_xaxis_transform())
    ax.set_xticks(range(1, len(labels) + 1), labels)
    ax.set_xlim(0.4, len(labels) + 0.6)
    values = [v for vals in data for v in vals if v > 0]
    if values and max(values) > 20 * min(values):  # systems an order of magnitude apart: both readable
        ax.set_yscale("log")
    ax.set_ylabel("ATE RMSE [m]")
    ax.set_title(f"flockmap sweep: ATE per system and config ({sum(map(len, data))} runs)")
    ax.grid(alpha=0.3, axis="y")
    atomic_write_figure(fig, path)
    return path


def write_outputs(out: Path, outcome, sweep) -> None:
    unchanged = outcome.ran == 0 and (out / "sweep.png").is_file() and _previous_rows(out) == outcome.rows
    atomic_write_text(out / "results.csv", results_csv(outcome.rows))
    atomic_write_json(out / "results.json", {
        "sweep": sweep.source, "executor": outcome.executor, "tasks": len(outcome.rows), "ran": outcome.ran,
        "reused": outcome.reused, "failed": outcome.failed, "wall_s": outcome.wall_s, "columns": list(COLUMNS),
        "rows": outcome.rows})
    atomic_write_text(out / "summary.md", summary_markdown(outcome, sweep))
    if not unchanged:  # a rerun that ran nothing and changed no row keeps its plot
        plot_sweep(out / "sweep.png", outcome.rows)


def _previous_rows(out: Path) -> list | None:
    try:
        return json.loads((out / "results.json").read_text())["rows"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
