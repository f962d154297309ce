"""The reproduction's part of ``DIR/report.md``, read from what the stages wrote: the preset and
revision with the stages' wall times (``reproduce.json``), the data sets and their digests, the
trained runs with their last validation metrics and minutes, as logged and as on a quiet
machine (``runs/*/metrics.csv``), and the
training curves (``report_figures/training_curves.png``). The evaluation's part is written by
:func:`exdof.eval.report.write_report`, which takes these lines as its preamble.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

__all__ = ["summary_lines", "train_log"]


#: The throughput quantile taken as a run's speed on a quiet machine: on a shared machine
#: (tests, evaluations or other training on the same cores) the logged samples/s fall for a
#: while and come back, so the upper part of their distribution is the run's own speed.
QUIET_QUANTILE = 0.9


def train_log(run: Path) -> dict:
    """From a run's ``metrics.csv``: the validation curves ``{metric: (steps, values)}``, the
    training minutes implied by the logged throughput (``minutes``), the minutes its steps take
    at the :data:`QUIET_QUANTILE` of that throughput (``quiet_minutes``: an estimate of the run
    on a machine nothing else uses; ``None`` without a logged throughput), and the batch."""
    from exdof.train.configs import run_config

    cfg = run_config(run).flat()  # either layout of config.json
    curves: dict[str, tuple[list, list]] = {}
    seconds, last, rates = 0.0, 0, []
    with open(run / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            step, value = int(row["step"]), float(row["value"])
            if row["split"] == "val":
                curves.setdefault(row["metric"], ([], []))
                curves[row["metric"]][0].append(step)
                curves[row["metric"]][1].append(value)
            elif row["metric"] == "samples_per_s" and value > 0:
                seconds += (step - last) * cfg["batch"] / value
                last = step
                rates.append(value)
    quiet = None
    if rates:
        rates.sort()
        quiet = cfg["steps"] * cfg["batch"] / rates[min(len(rates) - 1, int(QUIET_QUANTILE * len(rates)))] / 60
    return {
        "curves": curves,
        "minutes": seconds / 60,
        "quiet_minutes": quiet,
        "steps": cfg["steps"],
        "batch": cfg["batch"],
    }


def summary_lines(out: Path, stages: Sequence[str]) -> list[str]:
    """The reproduction's part of ``report.md`` (Markdown lines) for the reproduction in ``out``:
    preset and revision, the wall times of ``stages`` (in this order, those recorded), data sizes,
    the trained runs with their validation metrics and minutes, training curves (a figure under
    ``out/report_figures``), and the heading of the evaluation's part."""
    doc = json.loads((out / "reproduce.json").read_text())
    recorded = doc.get("stages", {})
    lines = _stage_lines(doc, stages)
    lines += _data_lines(recorded)
    lines += _training_lines(out)
    lines += ["", "# Evaluation"]
    return lines


def _stage_lines(doc: dict, stages: Sequence[str]) -> list[str]:
    """The title, the command and its provenance, and the table of the stages' wall times."""
    prov, recorded = doc.get("provenance", {}), doc.get("stages", {})
    lines = [
        f"# Reproduction report (preset `{doc['preset']}`)",
        "",
        f"Made by `exdof reproduce --preset {doc['preset']} --seed {doc.get('seed', 0)}` "
        f"(exdof {prov.get('exdof')}, git {prov.get('git')}, "
        f"torch {prov.get('torch')}, on {prov.get('host')}). Stage wall times: the last run of "
        "each, and all its runs together (a stage resumed after a stop, or run in pieces on several machines):",
        "",
        "| stage | minutes (last run) | minutes (all runs) | runs | last finished |",
        "|---|---|---|---|---|",
    ]
    for name in stages:
        if name in recorded:
            e = recorded[name]
            total = sum(h["seconds"] for h in e.get("history", [])) or e["seconds"]
            runs = len(e.get("history", [])) or e["runs"]
            lines.append(f"| {name} | {e['seconds'] / 60:.1f} | {total / 60:.1f} | {runs} | {e['finished']} |")
    return lines


def _data_lines(recorded: dict) -> list[str]:
    """The data sets' table (none without a data stage). Each run of the data stage (one per
    session of a reproduction made in pieces) recorded a digest per set: one digest means every
    model of the report trained on the same data."""
    data = recorded.get("data", {}).get("made", {})
    if not data:
        return []
    seen: dict[str, set] = {}
    for h in recorded["data"].get("history", []) or [recorded["data"]]:
        for name, d in (h.get("made") or {}).items():
            if d.get("digest"):
                seen.setdefault(name, set()).add(d["digest"])
    lines = [
        "",
        "## Data",
        "",
        "| set | worlds | frames | digest (SHA-256) | runs of the data stage that made other data |",
        "|---|---|---|---|---|",
    ]
    for name, d in data.items():
        other = len(seen.get(name, set()) - {d.get("digest")})
        lines.append(
            f"| {name} | {d['worlds']} | {d['frames']:,} | {(d.get('digest') or '-')[:12]} | {other or 'none'} |"
        )
    return lines


def _training_lines(out: Path) -> list[str]:
    """The trained runs' table and the training curves' figure (none without a trained run)."""
    from exdof.viz import training_curves_figure

    runs = sorted(p.parent for p in (out / "runs").glob("*/metrics.csv"))
    if not runs:
        return []
    lines = [
        "",
        "## Training",
        "",
        "Validation metrics at the last step (VUNet: J_v, the masked L1 of predicted views over the "
        "horizon; policies: J_i through the frozen VUNet and the correlation of predicted with true "
        "actions, mean of the 6 axes). Minutes: the training time implied by the logged throughput; "
        f"quiet: the run's steps at the {QUIET_QUANTILE:.0%} quantile of its logged throughput, an "
        "estimate for a machine that nothing else shares (tests, evaluations or other training "
        "slow the logged throughput for a while), and a low one: it leaves out validation, "
        "checkpoints and the spread of a quiet machine's own steps (on a quiet 2-core machine "
        "two runs took 1.19x and 1.23x of it; docs/benchmarks.md).",
        "",
        "| run | steps | batch | minutes | minutes, quiet | J_v | J_i | action corr. |",
        "|---|---|---|---|---|---|---|---|",
    ]
    logs = {r.name: train_log(r) for r in runs}
    for name, log in logs.items():
        lines.append(_run_row(name, log))
    quiet = [log["quiet_minutes"] for log in logs.values() if log["quiet_minutes"] is not None]
    total = sum(log["minutes"] for log in logs.values())
    lines.append(f"| all runs | | | {total:.0f} | {sum(quiet):.0f} | | | |")
    figure = out / "report_figures" / "training_curves.png"
    training_curves_figure({k: log["curves"] for k, log in logs.items()}, figure)
    return [*lines, "", "![training curves](report_figures/training_curves.png)"]


def _run_row(name: str, log: dict) -> str:
    """One run's row of the training table: its last validation metrics (blank where it has none)."""
    c = log["curves"]

    def last(key: str) -> str:
        return f"{c[key][1][-1]:.4f}" if key in c else ""

    corr = [c[k][1][-1] for k in c if k.startswith("corr_")]
    corr_s = f"{sum(corr) / len(corr):.3f}" if corr else ""
    quiet = "" if log["quiet_minutes"] is None else f"{log['quiet_minutes']:.0f}"
    return (
        f"| {name} | {log['steps']} | {log['batch']} | {log['minutes']:.0f} | {quiet} | "
        f"{last('J_v')} | {last('J_i')} | {corr_s} |"
    )
