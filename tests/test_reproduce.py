"""``exdof reproduce --preset smoke`` end to end: real data collection, training of every cell,
both protocols with every method, the report; and a rerun that skips finished work."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from exdof.cli.main import main
from exdof.reproduce import PRESETS, reproduce


def test_smoke_reproduction_end_to_end(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["reproduce", "--preset", "smoke", "--out", str(out)]) == 0
    doc = json.loads((out / "reproduce.json").read_text())
    assert list(doc["stages"]) == ["data", "train", "eval", "report"]
    assert doc["provenance"]["git"] and doc["settings"]["size"] == 16
    # One GS set per camera mount, each with its own T_c; the Arm data from arm/0.
    from exdof.data import Dataset
    from exdof.sim.wheeled import camera_mount

    for k, mount in enumerate(PRESETS["smoke"].gs_mounts):
        assert Dataset(out / "data" / f"gs_{k}").meta["T_c"] == camera_mount(*mount).tolist()
    assert Dataset(out / "data" / "arm").meta["robot"] == "arm"
    made = doc["stages"]["train"]["made"]
    assert set(made) == {f"{m}_{c}" for m in ("vunet", "envnet", "il") for c in ("gsminus", "gsplus", "arm")} | {
        "objnet_gsplus"
    }
    assert all((Path(run) / "latest.json").exists() for run in made.values())
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["envnet"]) == {"gs-", "gs+", "arm"} and set(manifest["full"]) == {"gs+"}
    ev = doc["stages"]["eval"]["made"]
    # pose: (envnet, il) x 3 cells + envnet+refine + oracle + still = 9 methods; RO: 3; object:
    # envnet, full, full+refine, oracle, still = 5; 2 worlds, 1 trial
    assert (ev["pose"]["rows"], ev["pose_ro"]["rows"], ev["object"]["rows"]) == (18, 6, 10)
    assert manifest["settings"]["envnet+refine"] == {"refine_iters": 40} and "vunet" in manifest["full"]["gs+"]
    report = (out / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "GS⁻" in report and "Arm" in report
    # The reproduction's summary: data sizes, one training row per run with its validation
    # metric, and the curves.
    assert "| gs_1 | 1 | 40 |" in report and "| arm | 1 | 40 |" in report
    rows = [line for line in report.splitlines() if line.startswith(("| vunet_", "| envnet_", "| objnet_", "| il_"))]
    assert len(rows) == 10 and all(" | 4 | " in r for r in rows)
    assert (out / "report_figures" / "training_curves.png").stat().st_size > 10_000
    # Rerun the last stages: everything finished is skipped.
    doc = reproduce("smoke", out, ("eval", "report"))
    assert all(v["ran"] == 0 for v in doc["stages"]["eval"]["made"].values())
    assert doc["stages"]["eval"]["runs"] == 2


def test_bad_input_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown preset"):
        reproduce("huge", tmp_path)
    with pytest.raises(ValueError, match="unknown stages"):
        reproduce("smoke", tmp_path, ("collect",))
    reproduce("smoke", tmp_path, ())
    with pytest.raises(ValueError, match="smoke"):
        reproduce("cpu", tmp_path, ())
    assert PRESETS["cpu"].gs_worlds[0].startswith("wheeled/") and len(PRESETS["cpu"].gs_worlds) >= 50
    assert not set(PRESETS["cpu"].gs_worlds) & set(PRESETS["cpu"].val_worlds)
