"""The reproduction report's training minutes: as logged, and at the run's quiet throughput."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from exdof.reproduce.summary import QUIET_QUANTILE, summary_lines, train_log
from exdof.train.configs import resolve


def _run(folder: Path, rates: list[float], steps: int = 100, batch: int = 16) -> Path:
    """A run folder with a config and a metrics.csv that logs ``rates`` samples/s at equal
    step intervals (and one validation value)."""
    folder.mkdir(parents=True)
    cfg = resolve("il", "tiny", data=("d",), out=str(folder), steps=steps, batch=batch)
    (folder / "config.json").write_text(json.dumps({"config": cfg.to_dict()}))
    every = steps // len(rates)
    rows = ["step,split,metric,value"]
    rows += [f"{(i + 1) * every},train,samples_per_s,{r}" for i, r in enumerate(rates)]
    rows.append(f"{steps},val,corr_x,0.5")
    (folder / "metrics.csv").write_text("\n".join(rows) + "\n")
    return folder


def test_quiet_minutes_take_the_upper_throughput_and_logged_minutes_the_whole(tmp_path):
    # Ten intervals of 10 steps x 16 samples: nine at 80 samples/s, one slowed to 8 by a job
    # sharing the cores. Logged: 9 x 2 s + 20 s = 38 s. Quiet: 100 x 16 / 80 = 20 s.
    log = train_log(_run(tmp_path / "r", [80.0] * 4 + [8.0] + [80.0] * 5))
    assert log["minutes"] == pytest.approx(38 / 60)
    assert log["quiet_minutes"] == pytest.approx(20 / 60)
    assert log["curves"]["corr_x"] == ([100], [0.5])


def test_quiet_minutes_follow_the_quantile_of_a_spread_of_rates(tmp_path):
    rates = [float(r) for r in range(10, 110, 10)]  # 10 .. 100 samples/s
    log = train_log(_run(tmp_path / "r", rates))
    quantile = sorted(rates)[int(QUIET_QUANTILE * len(rates))]
    assert log["quiet_minutes"] == pytest.approx(100 * 16 / quantile / 60)
    assert log["quiet_minutes"] < log["minutes"]


def test_a_run_without_logged_throughput_has_no_quiet_minutes(tmp_path):
    log = train_log(_run(tmp_path / "r", [0.0]))  # a zero rate is not a throughput
    assert log["quiet_minutes"] is None and log["minutes"] == 0


def test_the_training_table_has_both_columns_and_their_totals(tmp_path):
    out = tmp_path / "repro"
    # 1,000 steps x 16 samples: il_a 380 s logged, 200 s quiet; il_b 400 s both.
    _run(out / "runs" / "il_a", [80.0] * 4 + [8.0] + [80.0] * 5, steps=1000)
    _run(out / "runs" / "il_b", [40.0] * 10, steps=1000)
    (out / "reproduce.json").write_text(json.dumps({"preset": "smoke", "stages": {}}))
    lines = summary_lines(out, ("train",))
    assert "| run | steps | batch | minutes | minutes, quiet | J_v | J_i | action corr. |" in lines
    cells = {c[1]: c[4:6] for c in ([x.strip() for x in line.split("|")] for line in lines) if len(c) > 6}
    assert cells["il_a"] == ["6", "3"] and cells["il_b"] == ["7", "7"]
    assert cells["all runs"] == ["13", "10"]  # 780 s, 600 s
