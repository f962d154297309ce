"""``exdof reproduce --preset smoke`` end to end: real data collection, training of every cell,
both protocols with every method, the report; and a rerun that skips finished work."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from exdof.cli.main import main
from exdof.reproduce import REPRODUCE_PRESETS as PRESETS  # the tests read it as PRESETS
from exdof.reproduce import reproduce


def test_smoke_reproduction_end_to_end(tmp_path, capsys, monkeypatch):
    out = tmp_path / "rep"
    bundle = tmp_path / "bundle"
    # Two runs at once (the `cpu` preset's way; the smoke preset's own is one after the other).
    argv = ["reproduce", "--preset", "smoke", "--out", str(out), "--bundle", str(bundle), "--parallel", "2"]
    assert main(argv) == 0
    doc = json.loads((out / "reproduce.json").read_text())
    assert list(doc["stages"]) == ["data", "train", "eval", "report"]
    assert doc["provenance"]["git"] and doc["settings"]["size"] == 16
    # One GS set per camera mount, each with its own T_c; the Arm data from arm/0.
    from exdof.data import Dataset
    from exdof.sim.wheeled import camera_mount

    for k, mount in enumerate(PRESETS["smoke"].gs_mounts):
        assert Dataset(out / "data" / f"gs_{k}").meta["T_c"] == camera_mount(*mount).tolist()
    assert Dataset(out / "data" / "arm").meta["robot"] == "arm"
    # The carried-object sets: the object rides in their meta, the still share as the preset's.
    for c in PRESETS["smoke"].carried:
        meta = Dataset(out / "data" / c.name).meta
        assert meta["carry"]["still"] == c.still and meta["T_c"] == camera_mount(*c.mount).tolist()
        assert (meta["carry"]["tray"], meta["carry"]["pace"]) == (c.tray, c.pace)
    assert [c.name for c in PRESETS["smoke"].carried if c.tray] == ["carry_still_tray"]
    made = doc["stages"]["train"]["made"]
    assert set(made) == {f"{m}_{c}" for m in ("vunet", "envnet", "il") for c in ("gsminus", "gsplus", "arm")} | {
        "objnet_gsplus",
        "objnet_gsplus_still",
        "objnet_gsplus_carry",
    }
    assert all((Path(run) / "latest.json").exists() for run in made.values())
    _check_side_by_side(out, made, capsys.readouterr().out)
    # Each ObjNet stage starts from the one before and trains on its own data, steps, lr and decay.
    stages = PRESETS["smoke"].objnet_stages
    data = (["carry_still"], ["gs_0", "gs_1", "carry_still_tray", "carry_move"])
    for before, stage, names in zip(("objnet_gsplus", "objnet_gsplus_still"), stages, data, strict=True):
        cfg = json.loads((out / "runs" / stage.name / "config.json").read_text())["config"]
        assert Path(cfg["init"]).name == before and [Path(d).name for d in cfg["data"]] == names
        assert (cfg["optim"]["steps"], cfg["optim"]["lr"], cfg["optim"]["lr_decay"]) == (
            stage.steps, stage.lr, stage.lr_decay,
        )  # fmt: skip
        assert [Path(d).name for d in cfg["val_data"]] == [stage.val] and cfg["sample"]["vcr_curriculum"] == 0
    assert len({(st.steps, st.lr) for st in stages} | {(4, 1e-3)}) == 3  # none the base run's
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["envnet"]) == {"gs-", "gs+", "arm"} and set(manifest["full"]) == {"gs+"}
    assert Path(manifest["full"]["gs+"]["objnet"]).name == "objnet_gsplus_carry"
    ev = doc["stages"]["eval"]["made"]
    # pose: (envnet, il) x 3 cells + envnet+refine + envnet+single + oracle + still = 10 methods;
    # RO: 3; object: envnet, full, full+refine, oracle, still = 5; 2 worlds, 1 trial
    assert (ev["pose"]["rows"], ev["pose_ro"]["rows"], ev["object"]["rows"]) == (20, 6, 10)
    assert manifest["settings"]["envnet+refine"] == {"refine_iters": 40, "derotate": 0, "ensemble": 3}
    assert manifest["settings"]["envnet"] == {"derotate": 0, "ensemble": 3} and "vunet" in manifest["full"]["gs+"]
    assert manifest["settings"]["envnet+single"] == {"derotate": 0, "ensemble": 0}
    report = (out / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "GS⁻" in report and "Arm" in report
    # The reproduction's summary: data sizes, one training row per run with its validation
    # metric, and the curves.
    assert "| gs_1 | 1 | 40 | " in report and "| arm | 1 | 40 | " in report
    from exdof.data import Dataset

    digest = doc["stages"]["data"]["made"]["arm"]["digest"]
    assert digest == Dataset(out / "data" / "arm").digest() and f"| {digest[:12]} | none |" in report
    rows = [line for line in report.splitlines() if line.startswith(("| vunet_", "| envnet_", "| objnet_", "| il_"))]
    steps = {st.name: st.steps for st in PRESETS["smoke"].objnet_stages}
    assert len(rows) == 12 and all(f" | {steps.get(r.split(' | ')[0][2:], 4)} | " in r for r in rows)
    assert any(line.startswith("| all runs | ") for line in report.splitlines())  # the minutes' totals
    assert (out / "report_figures" / "training_curves.png").stat().st_size > 10_000
    # Rerun the last stages: everything finished is skipped.
    doc = reproduce("smoke", out, ("eval", "report"))
    assert all(v["ran"] == 0 for v in doc["stages"]["eval"]["made"].values())
    assert doc["stages"]["eval"]["runs"] == 2
    # One job alone: it is skipped as finished, and the record keeps the other jobs.
    doc = reproduce("smoke", out, ("eval",), jobs=("object",))
    assert doc["stages"]["eval"]["made"]["object"]["ran"] == 0 and set(doc["stages"]["eval"]["made"]) == {
        "pose",
        "pose_ro",
        "object",
    }
    _check_results_doc(out, report, tmp_path / "docs")
    _check_recipe_seeds(out, tmp_path / "seeds")
    _check_bundle(out, bundle, report, tmp_path / "elsewhere")
    # A recipe changed under a finished run's name is refused, not skipped with the old weights.
    from dataclasses import replace

    *before, last = PRESETS["smoke"].objnet_stages
    for change, said in ((dict(data=last.data[:-1]), "data"), (dict(lr=last.lr * 2), "lr")):
        with monkeypatch.context() as m:
            m.setitem(PRESETS, "smoke", replace(PRESETS["smoke"], objnet_stages=(*before, replace(last, **change))))
            with pytest.raises(
                ValueError, match=f"runs/{last.name} is trained, but not as the preset trains it: {said} "
            ):
                reproduce("smoke", out, ("train",), cells=("gs+",), models=("objnet",))
    # A stage whose data is missing (an --out made before the set was in the preset) is refused
    # before it trains, naming the data stage.
    import shutil

    shutil.rmtree(out / "data" / "carry_move")
    shutil.rmtree(out / "runs" / "objnet_gsplus_carry")
    with pytest.raises(ValueError, match=r"objnet_gsplus_carry trains on \['carry_move'\], which are not collected"):
        reproduce("smoke", out, ("train",), cells=("gs+",), models=("objnet",))


def _check_side_by_side(out: Path, made: dict, printed: str) -> None:
    """Each run trained in a process of its own (its log), after the runs it trains from had
    finished (its config, written as it starts, is newer than their last checkpoint), and two
    at a time at most."""
    spans = {}
    for name in made:
        log = (out / "logs" / f"train_{name}.log").read_text()
        assert f"{name} with 1 thread(s)" in log or f"{name} with 2 thread(s)" in log, log
        assert log.rstrip().endswith(f"exdof reproduce: {name} finished"), log
        run = out / "runs" / name
        spans[name] = ((run / "config.json").stat().st_mtime, (run / "latest.json").stat().st_mtime)
        cfg = json.loads((run / "config.json").read_text())["config"]
        for dep in (cfg.get("vunet"), cfg.get("init")):
            if dep:
                assert spans.get(Path(dep).name, (0, 0))[1] <= spans[name][0], (name, dep)
        assert f"exdof reproduce: {name} trained" in printed
    assert max(sum(a <= t < b for a, b in spans.values()) for t, _ in spans.values()) <= 2


def _check_results_doc(out: Path, report: str, docs: Path) -> None:
    """``scripts/results_doc.py`` makes docs/results.md of a report: the intro above it, every
    figure link pointing at a copied figure, no path of the machine left, the trials copied."""
    import re
    import subprocess
    import sys

    docs.mkdir()
    (docs / "results_intro.md").write_text("# Results\n\nWhat the numbers say.\n")
    script = Path(__file__).resolve().parents[1] / "scripts" / "results_doc.py"
    subprocess.run([sys.executable, str(script), str(out), str(docs / "results.md")], check=True)
    text = (docs / "results.md").read_text()
    assert text.startswith("# Results\n\nWhat the numbers say.\n\n# Reproduction report")
    links = re.findall(r"\]\(([^)]+\.png)\)", text)
    assert links and all((docs / link).is_file() for link in links)
    assert str(out.resolve()) not in text and "Table I" in text
    assert (docs / "runs" / "results" / "trials.parquet").stat().st_size > 0


def _check_recipe_seeds(out: Path, seeds: Path) -> None:
    """``scripts/recipe_seeds.py`` trains the reproduction's EnvNet again with another seed, to
    ``--stop-at``, with the run's own config but for its seed and folder, and tabulates and draws
    its validation curve beside the reproduction's; ``--check`` scores each run on the arm's
    recordings as :func:`~exdof.eval.offline.open_loop` does."""
    import csv
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "scripts" / "recipe_seeds.py"
    argv = [sys.executable, str(script), str(out), str(seeds), "--preset", "smoke", "--seeds", "7", "--stop-at", "2"]
    subprocess.run([*argv, "--figure", str(seeds / "curves.png")], check=True, capture_output=True)
    assert json.loads((seeds / "seed7" / "latest.json").read_text())["step"] == 2
    mine = json.loads((seeds / "seed7" / "config.json").read_text())["config"]
    theirs = json.loads((out / "runs" / "envnet_gsplus" / "config.json").read_text())["config"]
    assert (mine.pop("seed"), mine.pop("out"), theirs.pop("seed")) == (7, str(seeds / "seed7"), 0)
    assert mine == {k: v for k, v in theirs.items() if k != "out"}
    assert (seeds / "curves.png").stat().st_size > 10_000
    # All steps, training nothing; and each run scored on the arm's recordings (open loop).
    subprocess.run([*argv[:-2], "--report-only", "--check", str(out / "data" / "arm")], check=True, capture_output=True)
    assert json.loads((seeds / "seed7" / "latest.json").read_text())["step"] == 2
    from exdof.eval.offline import DOF, open_loop

    with open(seeds / "checks.csv", newline="") as f:
        scored = {(r["run"], r["metric"]): [float(r[a]) for a in DOF] for r in csv.DictReader(f)}
    labels = ("the reproduction's envnet_gsplus", "seed 7")
    assert list(scored) == [(label, m) for label in labels for m in ("corr", "slope")]
    ref = open_loop(seeds / "seed7", out / "data" / "arm", max_angle=0.8, max_distance=0.4).metrics
    assert scored["seed 7", "slope"] == pytest.approx([ref[a]["slope"] for a in DOF], nan_ok=True)
    assert scored["seed 7", "corr"] == pytest.approx([ref[a]["corr"] for a in DOF], nan_ok=True)
    with open(seeds / "curves.csv", newline="") as f:
        rows = [(r["run"], int(r["step"])) for r in csv.DictReader(f)]
    val_steps = sorted({s for s, m in _val_rows(out / "runs" / "envnet_gsplus")})
    assert rows == [*(("the reproduction's envnet_gsplus", s) for s in val_steps), ("seed 7", 2)]


def _val_rows(run: Path) -> set[tuple[int, str]]:
    """``(step, metric)`` of a run's validation correlations in its ``metrics.csv``."""
    lines = (run / "metrics.csv").read_text().splitlines()[1:]
    rows = [line.split(",") for line in lines]
    return {(int(r[0]), r[2]) for r in rows if r[1] == "val" and r[2].startswith("corr_")}


def _check_bundle(out: Path, bundle: Path, report: str, fresh: Path) -> None:
    """The bundle carries the finished work: a fresh folder restored from it trains nothing
    (and needs no data), runs no trial, and reports the same tables."""
    import torch

    from exdof.models.io import checkpoint_dir
    from exdof.models.io import load as load_model

    runs = sorted(p.name for p in (bundle / "runs").iterdir())
    assert runs == sorted(p.name for p in (out / "runs").iterdir())
    for name in runs:
        assert json.loads((bundle / "runs" / name / "bundle.json").read_text())["dtype"] == "float16"
    doc = reproduce("smoke", fresh, ("train", "eval", "report"), bundle=bundle)
    assert not (fresh / "data").exists()  # the train stage skipped every (restored) run
    assert all(v["ran"] == 0 and v["rows"] > 0 for v in doc["stages"]["eval"]["made"].values())
    # The stage history is carried: the eval stage's first run (the one bundled) and this one.
    assert len(doc["stages"]["eval"]["history"]) == 2 and len(doc["stages"]["data"]["history"]) == 1
    a, b = load_model(out / "runs" / "vunet_gsplus"), load_model(fresh / "runs" / "vunet_gsplus")
    assert checkpoint_dir(fresh / "runs" / "vunet_gsplus").name == checkpoint_dir(out / "runs" / "vunet_gsplus").name
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        if x.is_floating_point():
            torch.testing.assert_close(y, x.half().float(), rtol=0, atol=0, msg=k)  # float16 values exactly

    def evaluation_tables(text: str) -> list[str]:  # Tables I and II and the rest of the evaluation
        return [line for line in text.split("\n# Evaluation", 1)[1].splitlines() if line.startswith("|")]

    tables = evaluation_tables(report)
    assert len(tables) > 10 and evaluation_tables((fresh / "report.md").read_text()) == tables


def test_bundle_merges_rows_and_records(tmp_path):
    from exdof.reproduce.bundle import _merge_record, _merge_rows, finished_step

    row = {"method": "envnet", "data": "gs+", "key": "arm/0/0", "e_p": 0.1}
    src, dst = tmp_path / "a" / "trials.jsonl", tmp_path / "b" / "trials.jsonl"
    src.parent.mkdir()
    dst.parent.mkdir()
    src.write_text(json.dumps(row) + "\n" + json.dumps({**row, "key": "arm/0/1"}) + "\n")
    dst.write_text(json.dumps({**row, "e_p": 0.2}) + "\n" + '{"method": "env')  # a line cut off by a kill
    assert _merge_rows(src, dst) == 2
    got = [json.loads(line) for line in dst.read_text().splitlines()]
    assert [(r["key"], r["e_p"]) for r in got] == [("arm/0/0", 0.2), ("arm/0/1", 0.1)]  # dst's row kept
    one = {"finished": "2026-01-01T00:00:00", "seconds": 60.0, "made": {}, "runs": 1}
    two = {"finished": "2026-01-02T00:00:00", "seconds": 30.0, "made": {}, "runs": 1}
    (tmp_path / "r1.json").write_text(json.dumps({"preset": "cpu", "stages": {"train": one}}))
    (tmp_path / "r2.json").write_text(json.dumps({"preset": "cpu", "stages": {"train": two, "data": one}}))
    _merge_record(tmp_path / "r1.json", tmp_path / "r2.json")
    doc = json.loads((tmp_path / "r1.json").read_text())
    assert doc["stages"]["train"]["finished"] == two["finished"]
    assert [h["seconds"] for h in doc["stages"]["train"]["history"]] == [60.0, 30.0]
    assert set(doc["stages"]) == {"train", "data"}
    (tmp_path / "r3.json").write_text(json.dumps({"preset": "paper", "stages": {}}))
    with pytest.raises(ValueError, match="paper"):
        _merge_record(tmp_path / "r1.json", tmp_path / "r3.json")
    assert finished_step(tmp_path / "nothing") is None


def test_bad_input_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown preset"):
        reproduce("huge", tmp_path)
    with pytest.raises(ValueError, match="unknown stages"):
        reproduce("smoke", tmp_path, ("collect",))
    reproduce("smoke", tmp_path, ())
    with pytest.raises(ValueError, match="cells"):
        reproduce("smoke", tmp_path, ("train",), cells=("gs",))
    with pytest.raises(ValueError, match="models"):
        reproduce("smoke", tmp_path, ("train",), models=("gan",))
    with pytest.raises(ValueError, match="vunet_gsplus, which is not trained"):
        reproduce("smoke", tmp_path, ("train",), cells=("gs+",), models=("envnet",))
    with pytest.raises(ValueError, match="jobs"):
        reproduce("smoke", tmp_path, ("eval",), jobs=("table",))
    needs = "'object' needs envnet_gsplus, objnet_gsplus_carry, vunet_gsplus, which are not"
    with pytest.raises(ValueError, match=needs):
        reproduce("smoke", tmp_path, ("eval",), jobs=("object",))
    with pytest.raises(ValueError, match="smoke"):
        reproduce("cpu", tmp_path, ())
    assert PRESETS["cpu"].gs_worlds[0].startswith("wheeled/") and len(PRESETS["cpu"].gs_worlds) >= 50
    assert not set(PRESETS["cpu"].gs_worlds) & set(PRESETS["cpu"].val_worlds)
    from dataclasses import replace

    from exdof.errors import ConfigError

    with pytest.raises(ConfigError, match="gs_mounts: one to 2 mounts"):
        replace(PRESETS["smoke"], gs_mounts=((0.9, 0.0),) * 3)
    stage = replace(PRESETS["smoke"].objnet_stages[0], data=("carry_moon",))
    with pytest.raises(ConfigError, match=r"objnet_gsplus_still.*\['carry_moon'\]"):
        replace(PRESETS["smoke"], objnet_stages=(stage,))
    assert replace(PRESETS["smoke"], objnet_stages=()).objnet == "objnet_gsplus"
    for bad in (("arm",), ("gs_moon",)):  # the stages train in gs+ mode: wheeled sets only
        with pytest.raises(ConfigError, match="wheeled"):
            replace(PRESETS["smoke"], objnet_stages=(replace(stage, data=bad),))
    assert replace(PRESETS["smoke"], objnet_stages=(replace(stage, data=("gs_1",)),))
    with pytest.raises(ConfigError, match="run names of their own"):
        replace(PRESETS["smoke"], objnet_stages=(replace(stage, data=("gs",), name="objnet_gsplus"),))
    with pytest.raises(ConfigError, match="names of their own"):
        replace(PRESETS["smoke"], carried=(replace(PRESETS["smoke"].carried[0], name="gs_val"),))
    from exdof.reproduce import CarriedSet, ObjnetStage

    with pytest.raises(ConfigError, match="lr_decay"):
        ObjnetStage("s", ("gs",), "gs_val", steps=10, lr=1e-3, lr_decay=20)
    with pytest.raises(ConfigError, match="wheeled worlds only"):
        CarriedSet("c", ("arm/0",), 60, (0.9, 0.0), seed=1)
    with pytest.raises(ConfigError, match="reach the camera"):  # CarryConfig's own checks, up front
        CarriedSet("c", ("wheeled/0",), 60, (0.9, 0.0), seed=1, radius=0.5)


def test_periodic_bundle_write_while_a_job_runs(tmp_path):
    """The eval stage bundles its rows every PACK_EVERY_S: ``_every`` calls on a timer, goes on
    past a failing call, and stops with its block; a pack taken mid-write of a row restores the
    finished rows only."""
    import threading
    import time

    from exdof.reproduce.bundle import pack, restore
    from exdof.reproduce.pipeline import _every

    calls, done = [], threading.Event()

    def tick() -> None:
        calls.append(time.monotonic())
        if len(calls) == 1:
            raise OSError("disk full")
        if len(calls) >= 3:
            done.set()

    with pytest.warns(UserWarning, match="disk full"), _every(0.01, tick):
        assert done.wait(10.0)
    n = len(calls)
    time.sleep(0.05)
    assert len(calls) == n  # stopped with the block
    with _every(None, tick):
        time.sleep(0.05)
    assert len(calls) == n

    row = {"method": "envnet", "data": "gs+", "key": "arm/0/0", "e_p": 0.1}
    job = tmp_path / "out" / "eval" / "pose"
    job.mkdir(parents=True)
    (job / "trials.jsonl").write_text(json.dumps(row) + "\n" + json.dumps({**row, "key": "arm/0/1"})[:20])
    assert pack(tmp_path / "out", tmp_path / "bundle")["eval"] == {"pose": 1}
    assert restore(tmp_path / "bundle", tmp_path / "again")["eval"] == {"pose": 1}
    got = (tmp_path / "again" / "eval" / "pose" / "trials.jsonl").read_text()
    assert [json.loads(line)["key"] for line in got.splitlines()] == ["arm/0/0"]


def test_a_run_stopped_mid_way_goes_on_from_the_bundle(tmp_path):
    """A session that ends mid-run leaves its last checkpoint in the bundle; another machine
    restored from it resumes the run to the same weights as one that never stopped, and the
    finished run replaces the partial one in the bundle."""
    import shutil

    import torch
    from safetensors.torch import load_file

    from exdof.reproduce.bundle import pack, restore
    from exdof.sim.collect import collect
    from exdof.train import resolve, train

    gs = tmp_path / "gs"
    collect("wheeled", ["wheeled/0"], 40, gs, size=16)

    def config(out: Path):
        return resolve("vunet", "tiny", data=(str(gs),), out=str(out), steps=6, checkpoint_every=2)

    def weights(run: Path) -> dict:
        return load_file(str(run / json.loads((run / "latest.json").read_text())["checkpoint"] / "model.safetensors"))

    straight = tmp_path / "straight" / "runs" / "vunet_gsplus"
    train(config(straight), progress=False)
    # The session ended after the checkpoint of step 4: what a kill there leaves.
    out = tmp_path / "session1"
    stopped = out / "runs" / "vunet_gsplus"
    shutil.copytree(straight, stopped)
    shutil.rmtree(stopped / "checkpoints" / "step_0000006")
    (stopped / "latest.json").write_text(json.dumps({"checkpoint": "checkpoints/step_0000004", "step": 4}))
    bundle = tmp_path / "bundle"
    assert pack(out, bundle) == {"runs": [], "partial": ["vunet_gsplus"], "eval": {}}
    assert pack(out, bundle)["partial"] == []  # the same step: not rewritten
    carried = bundle / "partial" / "vunet_gsplus"
    assert sorted(p.name for p in (carried / "checkpoints").iterdir()) == ["step_0000004"]
    assert (carried / "checkpoints" / "step_0000004" / "optimizer.safetensors").is_file()

    fresh = tmp_path / "session2"
    assert restore(bundle, fresh)["partial"] == ["vunet_gsplus"]
    assert restore(bundle, fresh)["partial"] == []  # fresh is not behind it now
    run = fresh / "runs" / "vunet_gsplus"
    train(config(run), progress=False)
    assert [r["step"] for r in json.loads((run / "config.json").read_text())["resumed"]] == [4]  # not retrained
    a, b = weights(straight), weights(run)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert pack(fresh, bundle)["runs"] == ["vunet_gsplus"]
    assert not carried.exists() and (bundle / "runs" / "vunet_gsplus" / "bundle.json").is_file()
    # A finished run in the bundle wins over a partial one left under its name.
    shutil.copytree(stopped, carried, ignore=shutil.ignore_patterns("step_0000002"))
    assert restore(bundle, tmp_path / "session3")["partial"] == []


def test_sigterm_ends_a_reproduction_through_its_cleanup():
    """A session or scheduler ends the job with SIGTERM: inside ``_terminated_as_exit`` it raises
    SystemExit(143), so ``reproduce``'s ``finally`` writes the bundle; the handler is put back."""
    import signal
    import subprocess
    import sys

    from exdof.reproduce.pipeline import _terminated_as_exit

    code = (
        "import os, signal, time\n"
        "from exdof.reproduce.pipeline import _terminated_as_exit\n"
        "with _terminated_as_exit():\n"
        "    try:\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(30)\n"
        "    finally:\n"
        "        print('bundle written', flush=True)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 143 and res.stdout.strip() == "bundle written", res.stderr[-2000:]
    before = signal.getsignal(signal.SIGTERM)
    with _terminated_as_exit():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before


def test_the_recipe_config_is_what_the_shipped_runs_were_trained_with(tmp_path):
    """``recipe_config`` gives every shipped run (results/cpu_v2, recorded by the train stage
    that trained it, at earlier revisions) its config field for field, in the folder it was
    trained in; a seed, a run folder and a changed lever go on top; bad names are refused."""
    import dataclasses

    from exdof.errors import ConfigError
    from exdof.reproduce.pipeline import recipe_config

    shipped = Path(__file__).resolve().parents[1] / "results" / "cpu_v2" / "runs"
    cells = {"gsplus": "gs+", "gsminus": "gs-", "arm": "arm"}

    def fields(recorded: dict, made: dict, path: str = "") -> list[str]:  # recorded's fields that differ
        if not isinstance(recorded, dict):
            return [] if recorded == made else [f"{path}: {recorded} vs {made}"]
        return [d for k, v in recorded.items() for d in fields(v, made.get(k), f"{path}.{k}")]

    runs = sorted(shipped.iterdir())
    assert len(runs) == 12
    for run in runs:
        recorded = json.loads((run / "config.json").read_text())["config"]
        model, cell, *stage = run.name.split("_")
        cfg = recipe_config("cpu", Path(recorded["out"]).parents[1], model, cells[cell],
                            stage=run.name if stage else None, seed=recorded["seed"])  # fmt: skip
        made = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
        assert fields(recorded, made) == [], run.name
    cfg = recipe_config("cpu", tmp_path, "envnet", run=tmp_path / "s3", seed=3, grad_clip=1.5)
    assert (cfg.out, cfg.seed, cfg.optim.grad_clip, cfg.optim.steps) == (str(tmp_path / "s3"), 3, 1.5, 14000)
    assert cfg.vunet == str(tmp_path / "runs" / "vunet_gsplus")
    assert [Path(d).name for d in cfg.data] == ["gs_0", "gs_1", "gs_2", "gs_3"]
    first = recipe_config("cpu", tmp_path, "objnet", stage=PRESETS["cpu"].objnet_stages[0].name)
    assert Path(first.init).name == "objnet_gsplus" and Path(first.out).name == PRESETS["cpu"].objnet_stages[0].name
    for bad, said in (
        (dict(model="envnet", cell="gs"), "cell must be one of"),
        (dict(model="objnet", cell="arm"), "gs\\+ cell only"),
        (dict(model="envnet", stage="objnet_gsplus_still"), "stage must be one of"),
        (dict(model="objnet", stage="objnet_gsplus_other"), "stage must be one of"),
        (dict(model="policy"), "model must be one of"),
    ):
        with pytest.raises(ConfigError, match=said):
            recipe_config("cpu", tmp_path, **bad)
