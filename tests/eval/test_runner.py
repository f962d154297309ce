"""The trial runner end to end: the bounds (``still`` scores 0%, ``oracle`` >= 95%), resuming
after a real kill, identical rows from serial and parallel runs, the CLI and the report."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from exdof.cli.main import main
from exdof.eval.methods import MethodSpec, resolve
from exdof.eval.runner import COLUMNS, EvalConfig, read_rows, run_evaluation

#: Columns that are not results of the trial itself (wall time; where it was recorded).
_VOLATILE = ("time", "recording")


def _table(out) -> list[dict]:
    """The rows of ``trials.parquet`` without the volatile columns, NaN as None (comparable)."""
    rows = pq.read_table(out / "trials.parquet").to_pylist()
    nan = lambda v: None if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
    return [{k: nan(v) for k, v in r.items() if k not in _VOLATILE} for r in rows]


def test_still_scores_zero_and_the_oracle_nearly_all(tmp_path):
    """Through the real runner: from starts 5-40 cm away, a controller that never moves
    succeeds in no trial; one that is told the true relative pose (through the same planner
    and loop) in >= 95%. Object reaching: the same bounds, the target moved with the object."""
    methods = [MethodSpec("oracle"), MethodSpec("still")]
    cfg = EvalConfig(protocol={"name": "pose-reaching"}, methods=methods, worlds=["arm/0"], trials=20, steps=6)
    run_evaluation(cfg, tmp_path / "pose", workers=0, progress=False)
    rows = pq.read_table(tmp_path / "pose" / "trials.parquet").to_pylist()
    assert list(rows[0]) == COLUMNS and len(rows) == 40
    still = [r for r in rows if r["method"] == "still"]
    oracle = [r for r in rows if r["method"] == "oracle"]
    assert all(r["init_e_p"] >= 0.05 for r in still)
    assert sum(r["success"] for r in still) == 0
    assert all(r["e_p"] == pytest.approx(r["init_e_p"], abs=1e-3) for r in still)
    assert sum(r["success"] for r in oracle) >= 19
    cfg = EvalConfig(protocol={"name": "object-reaching"}, methods=methods, worlds=["arm/2"], trials=5, steps=4)
    run_evaluation(cfg, tmp_path / "obj", workers=0, progress=False)
    rows = read_rows(tmp_path / "obj")
    assert {r["object"] for r in rows} == {"box", "can", "cup", "bottle", "toy"}
    assert sum(r["success"] for r in rows if r["method"] == "still") == 0
    assert sum(r["success"] for r in rows if r["method"] == "oracle") == 5


def _cli(out, runs, trials=3, workers=0, extra=()):
    return [
        "eval",
        "pose-reaching",
        "--methods",
        "envnet",
        "ro",
        "oracle",
        "--runs",
        f"vunet={runs['vunet']}",
        f"envnet={runs['envnet']}",
        "--worlds",
        "arm/1",
        "--trials",
        str(trials),
        "--steps",
        "3",
        "--workers",
        str(workers),
        "--record",
        "1",
        "--set",
        "cem_samples=6",
        "cem_elites=3",
        "cem_iterations=2",
        "--no-progress",
        "--out",
        str(out),
        *extra,
    ]


def test_resume_after_a_kill_gives_the_table_of_a_straight_run(tmp_path, tiny_runs):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    assert main(_cli(straight, tiny_runs)) == 0
    proc = subprocess.Popen(
        [sys.executable, "-m", "exdof.cli.main", *_cli(killed, tiny_runs)],
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t0 = time.time()
    while len(read_rows(killed)) < 2 and time.time() - t0 < 300 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(read_rows(killed))
    assert 2 <= done < 9, "the kill came mid-run"
    assert main(_cli(killed, tiny_runs)) == 0
    assert len(read_rows(killed)) == 9
    assert _table(killed) == _table(straight)
    config = json.loads((killed / "config.json").read_text())
    assert config["resumed"] and config["provenance"]["git"]
    # A finished run skips everything.
    assert main(_cli(killed, tiny_runs)) == 0 and len(read_rows(killed)) == 9
    # The report reads it.
    assert main(["eval", "report", str(killed)]) == 0
    assert "Table I" in (killed / "report.md").read_text()


def test_parallel_and_serial_runs_give_identical_rows(tmp_path, tiny_runs):
    assert main(_cli(tmp_path / "serial", tiny_runs, trials=2, workers=0)) == 0
    assert main(_cli(tmp_path / "parallel", tiny_runs, trials=2, workers=2)) == 0
    a, b = _table(tmp_path / "serial"), _table(tmp_path / "parallel")
    assert len(a) == 6 and a == b
    rec = [r for r in read_rows(tmp_path / "parallel") if r["recording"]]
    assert rec and all((tmp_path / "parallel" / r["recording"] / "strip.png").is_file() for r in rec)
    # The recorded trials as a LeRobot dataset: one episode each, a frame per step.
    assert main(["eval", "export", "lerobot", str(tmp_path / "parallel"), "--out", str(tmp_path / "lr")]) == 0
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    docs = [json.loads((tmp_path / "parallel" / r["recording"] / "episode.json").read_text()) for r in rec]
    steps = sum(len(d["records"]) for d in docs)
    assert info["total_episodes"] == len(rec) and info["total_frames"] == steps
    assert info["features"]["observation.errors"]["shape"] == [2]
    ours = json.loads((tmp_path / "lr/meta/exdof.json").read_text())
    assert sorted(e["key"] + e["method"] for e in ours["episodes"]) == sorted(r["key"] + r["method"] for r in rec)
    data = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet").to_pydict()
    assert len(data["observation.state"]) == steps and info["fps"] == 2
    # ... and back as Arm data, the camera poses and joints as recorded.
    from exdof.data import Dataset
    from exdof.data.lerobot import import_lerobot

    import_lerobot(tmp_path / "lr", tmp_path / "back")
    back = Dataset(tmp_path / "back")
    assert back.meta["robot"] == "arm" and len(back) == len(rec)
    poses = np.concatenate([np.asarray(back.episode(i)["camera_pose"][:]) for i in range(len(back))])
    recorded = np.concatenate([[r["camera_pose"] for r in d["records"]] for d in docs])
    assert sorted(np.round(poses[:, :3, 3].sum(1), 6)) == sorted(np.round(recorded[:, :3, 3].sum(1), 6))


def test_a_resumed_run_must_keep_the_seed(tmp_path):
    """Also: trials run in this process leave its torch settings (threads, global RNG) as they
    were."""
    import torch

    cfg = EvalConfig(methods=[MethodSpec("still")], worlds=["arm/0"], trials=1, steps=1, threads=1)
    torch.set_num_threads(2)
    state = torch.random.get_rng_state()
    run_evaluation(cfg, tmp_path, workers=0, progress=False)
    assert torch.get_num_threads() == 2 and torch.equal(torch.random.get_rng_state(), state)
    cfg.seed = 1
    with pytest.raises(ValueError, match="seed"):
        run_evaluation(cfg, tmp_path, workers=0, progress=False)


def test_a_resumed_run_refuses_a_method_whose_weights_changed(tmp_path, tiny_runs):
    """Rows are keyed by method and trial: resumed with other weights under the same method
    (another run folder, or another checkpoint of the run), the evaluation refuses rather than
    keeping the old weights' rows; the same run folders copied elsewhere resume."""
    import shutil

    other = tmp_path / "runs"
    shutil.copytree(tiny_runs["envnet"], other / "envnet_b")
    shutil.copytree(tiny_runs["envnet"], other / "envnet")  # the same name, other place

    def cfg(envnet) -> EvalConfig:
        spec = MethodSpec("envnet", "gs+", {"envnet": str(envnet), "vunet": tiny_runs["vunet"]})
        return EvalConfig(methods=[spec], worlds=["arm/0"], trials=1, steps=1, threads=1)

    out = tmp_path / "ev"
    assert run_evaluation(cfg(tiny_runs["envnet"]), out, workers=0, progress=False)["ran"] == 1
    doc = json.loads((out / "config.json").read_text())
    assert doc["weights_by_method"] == {"envnet:gs+": {"envnet": "envnet", "vunet": "vunet"}}  # no config.json
    with pytest.raises(ValueError, match=r"rows of \['envnet:gs\+'\] made with other weights"):
        run_evaluation(cfg(other / "envnet_b"), out, workers=0, progress=False)
    # The same run elsewhere, now with its training config: its id gains the settings'
    # fingerprint, and the rows recorded without one stand.
    path = other / "envnet" / "config.json"
    train = {"config": {"data": ["/a/b/data/gs_0"], "seed": 0, "out": "/a/b/runs/envnet", "workers": 2}}
    path.write_text(json.dumps({**train, "resolved": {"step_bound": [0.07, 0.14]}}))
    assert run_evaluation(cfg(other / "envnet"), out, workers=0, progress=False)["ran"] == 0
    ids = json.loads((out / "config.json").read_text())["weights_by_method"]["envnet:gs+"]
    assert ids["envnet"].split("@")[0] == "envnet" and len(ids["envnet"].split("@")[1]) == 12
    # Its paths elsewhere, and bookkeeping changed: the same weights.
    train["config"].update(data=["/elsewhere/data/gs_0"], out="/elsewhere/runs/envnet", workers=8)
    path.write_text(json.dumps({**train, "resolved": {"step_bound": [0.07, 0.14]}}))
    assert run_evaluation(cfg(other / "envnet"), out, workers=0, progress=False)["ran"] == 0
    # Trained again under the same name to the same step with other settings (another data set,
    # another seed): refused, though name and checkpoint are the same.
    for change in ({"data": ["/elsewhere/data/gs_1"]}, {"seed": 1}):
        path.write_text(json.dumps({"config": {**train["config"], **change}, "resolved": {"step_bound": [0.07, 0.14]}}))
        with pytest.raises(ValueError, match=r"made with other weights"):
            run_evaluation(cfg(other / "envnet"), out, workers=0, progress=False)
    from exdof.eval.runner import _same_weights

    assert _same_weights(None, {"envnet": "e/step_1"}) and not _same_weights({"envnet": "e"}, {"objnet": "e"})
    assert not _same_weights({"envnet": "e/step_1"}, {"envnet": "e/step_2"})
    assert _same_weights({"envnet": None}, {"envnet": "e/step_2"})
    # Rows recorded before fingerprints: the same folder and checkpoint are enough.
    assert _same_weights({"envnet": "e/step_1"}, {"envnet": "e/step_1@0123456789ab"})
    assert not _same_weights({"envnet": "e/step_1@0123456789ab"}, {"envnet": "e/step_1@ba9876543210"})


def test_methods_from_a_manifest(tmp_path, tiny_runs):
    (tmp_path / "m.json").write_text(
        json.dumps(
            {
                "envnet": {"gs+": {"envnet": tiny_runs["envnet"], "vunet": tiny_runs["vunet"]}},
                "full": {"gs+": {"envnet": tiny_runs["envnet"], "objnet": tiny_runs["objnet"]}},
                "settings": {"full": {"eta_p": 0.1}},
            }
        )
    )
    from exdof.eval.methods import load_manifest

    specs = resolve(["envnet:gs+", "full:gs+", "still"], load_manifest(tmp_path / "m.json"))
    assert [s.label for s in specs] == ["envnet:gs+", "full:gs+", "still"]
    assert specs[1].settings == {"eta_p": 0.1} and set(specs[1].runs) == {"envnet", "objnet"}
    with pytest.raises(Exception, match="no run for 'ro:arm'"):
        resolve(["ro:arm"], load_manifest(tmp_path / "m.json"))
    with pytest.raises(Exception, match="unknown method"):
        resolve(["mpc"], None)


def test_a_method_variant_runs_the_same_controller_with_its_own_settings(tmp_path, tiny_runs):
    """``envnet+refine:gs+``: EnvNet's runs, the variant's settings over the controller's, its
    rows under their own method name (beside the plain method's), and a report that lists it."""
    runs = {"envnet": tiny_runs["envnet"], "vunet": tiny_runs["vunet"]}
    settings = {"envnet": {"gain": [0.5, 1.0]}, "envnet+refine": {"refine_iters": 3}}
    (tmp_path / "m.json").write_text(json.dumps({"envnet": {"gs+": runs}, "settings": settings}))
    from exdof.eval.methods import load_manifest

    manifest = load_manifest(tmp_path / "m.json")
    plain, refined = resolve(["envnet:gs+", "envnet+refine:gs+"], manifest)
    assert (refined.name, refined.variant, refined.method, refined.label) == (
        "envnet",
        "refine",
        "envnet+refine",
        "envnet+refine:gs+",
    )
    assert refined.settings == {"gain": [0.5, 1.0], "refine_iters": 3} and refined.runs == plain.runs
    assert refined.build().config.refine_iters == 3 and plain.build().config.refine_iters == 0
    with pytest.raises(Exception, match="no 'envnet\\+fast'"):
        resolve(["envnet+fast:gs+"], manifest)
    with pytest.raises(Exception, match="no data label or variant"):
        resolve(["still+refine"], manifest)

    cfg = EvalConfig(
        protocol={"name": "pose-reaching"},
        methods=[plain, refined],
        worlds=["arm/0"],
        trials=1,
        steps=2,
        seed=0,
    )
    run_evaluation(cfg, tmp_path / "ev", workers=0, progress=False)
    rows = read_rows(tmp_path / "ev")
    assert sorted(r["method"] for r in rows) == ["envnet", "envnet+refine"]
    assert main(["eval", "report", str(tmp_path / "ev"), "-o", str(tmp_path / "r.md")]) == 0
    assert "envnet+refine" in (tmp_path / "r.md").read_text()


@pytest.mark.slow
def test_ray_runs_give_the_rows_of_a_serial_run(tmp_path, tiny_runs):
    """The same trials as Ray tasks on a local Ray cluster (started by the runner): the same
    rows as in this process."""
    pytest.importorskip("ray", reason="Ray is the optional 'cluster' extra: pip install 'exdof[cluster]'")
    import ray

    assert main(_cli(tmp_path / "serial", tiny_runs, trials=2, workers=0)) == 0
    try:
        assert main(_cli(tmp_path / "ray", tiny_runs, trials=2, extra=("--ray", "local"))) == 0
    finally:
        ray.shutdown()
    assert _table(tmp_path / "ray") == _table(tmp_path / "serial")


def test_object_reaching_cli_and_report(tmp_path, capsys):
    out = tmp_path / "obj"
    args = ["eval", "object-reaching", "--methods", "still", "oracle", "--worlds", "arm/0", "--trials", "2"]
    args += ["--steps", "2", "--range", "0.1", "0.05", "--workers", "0", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    rows = read_rows(out)
    assert len(rows) == 4 and all(abs(r["dx"]) <= 0.05 + 1e-12 and abs(r["dy"]) <= 0.025 + 1e-12 for r in rows)
    assert json.loads((out / "config.json").read_text())["config"]["protocol"]["range_x"] == 0.1
    assert main(["eval", "report", str(out), "-o", str(tmp_path / "r.md")]) == 0
    text = (tmp_path / "r.md").read_text()
    assert "Table II" in text and "Table I:" not in text
    # Bad input: a clear error, no traceback.
    assert main(["eval", "pose-reaching", "--methods", "envnet:gs+", "--out", str(tmp_path / "x")]) == 2
    assert "manifest" in capsys.readouterr().err


def test_worker_processes_start_from_a_script_on_standard_input(tmp_path):
    """``python - <<EOF`` scripts have no main file for spawned workers to re-import, and a
    script without an ``if __name__ == "__main__"`` guard would run again in every worker."""
    script = (
        "import exdof.sim\n"
        "from exdof.eval.methods import MethodSpec\n"
        "from exdof.eval.runner import EvalConfig, run_evaluation\n"
        "cfg = EvalConfig(methods=[MethodSpec('still')], worlds=['arm/0'], trials=2, steps=1)\n"
        f"print(run_evaluation(cfg, {str(tmp_path)!r}, workers=2, progress=False)['ran'])\n"
    )
    out = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "2" and len(read_rows(tmp_path)) == 2
    (tmp_path / "unguarded.py").write_text(script.replace(repr(str(tmp_path)), repr(str(tmp_path / "b"))))
    out = subprocess.run([sys.executable, str(tmp_path / "unguarded.py")], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "2" and len(read_rows(tmp_path / "b")) == 2


def test_threads_left_to_the_runner(tmp_path):
    """``threads=None``: the runner's plan (one thread per trial, a process per core), recorded
    in config.json; a resumed evaluation keeps the plan or the explicit thread count it was
    started with; the default backend runs each thread group on the processes its threads leave
    cores for, with the rows of a serial run."""
    from exdof.eval.runner import _grouped, _pending_jobs, _serial, method_threads, plan_trials

    for spec in (MethodSpec("ro", "gs+", {"vunet": "v"}), MethodSpec("envnet", "gs+", {"envnet": "e"})):
        assert method_threads(spec, cores=4) == 1
    methods = [MethodSpec("still"), MethodSpec("oracle")]
    cfg = EvalConfig(methods=methods, worlds=["arm/0"], trials=2, steps=2)
    assert cfg.threads is None
    run_evaluation(cfg, tmp_path / "a", progress=False)  # the default backend
    doc = json.loads((tmp_path / "a" / "config.json").read_text())
    assert doc["threads_by_method"] == {"still": 1, "oracle": 1} and doc["config"]["threads"] is None
    # A plan recorded elsewhere (another machine, another revision) wins over this machine's.
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "config.json").write_text(
        json.dumps({"config": cfg.to_dict(), "threads_by_method": {"still": 2}, "started": "", "provenance": {}})
    )
    jobs = _pending_jobs(cfg, plan_trials(cfg), tmp_path / "b")
    assert {(j["method"]["name"], j["threads"]) for j in jobs} == {("still", 2), ("oracle", 1)}
    grouped = sorted((r["method"], r["key"], r["e_p"]) for r in _grouped(jobs, cores=2))
    serial = sorted((r["method"], r["key"], r["e_p"]) for r in _serial(jobs))
    assert grouped == serial and len(grouped) == 4
    rows_a = sorted((r["method"], r["key"], r["e_p"]) for r in read_rows(tmp_path / "a"))
    assert [r for r in rows_a if r[0] == "oracle"] == [r for r in serial if r[0] == "oracle"]
    # An evaluation started with an explicit thread count resumes with it when left unset.
    explicit = EvalConfig(methods=methods[:1], worlds=["arm/0"], trials=1, steps=1, threads=2)
    run_evaluation(explicit, tmp_path / "c", workers=0, progress=False)
    resumed = EvalConfig(methods=methods[:1], worlds=["arm/0"], trials=2, steps=1)
    run_evaluation(resumed, tmp_path / "c", workers=0, progress=False)
    assert resumed.threads == 2 and len(read_rows(tmp_path / "c")) == 2


def test_why_columns_count_each_steps_planning_attempts():
    from exdof.eval.runner import why_columns

    records = [
        {"step": 0},  # the start: no decision
        {"attempts": [[1, "unreachable"], [2, "ok"]], "index": 2, "stuck": False},
        {"attempts": [[1, "ok"]], "index": 1, "stuck": False},
        {"attempts": [[i, "unreachable"] for i in range(1, 7)] + [[7, "collision"], [8, "joint limits"]],
         "index": None, "stuck": True},
    ]  # fmt: skip
    w = why_columns(records)
    assert w["chosen"] == [2, 1, 0]
    counts = [w[f"attempts_{k}"] for k in ("unreachable", "collision", "limits", "other")]
    assert counts == [7, 1, 1, 0]
    assert w["stuck_reason"] == "unreachable x6, collision x1, joint limits x1"
    assert w["step_attempts"].split(";")[0] == "unreachable,ok" and len(w["step_attempts"].split(";")) == 3
    assert why_columns(records[:3])["stuck_reason"] == ""
    assert why_columns([{"attempts": [[1, "planner timeout"]], "index": None, "stuck": True}])["attempts_other"] == 1


def test_a_trials_row_says_why_it_ended_and_the_report_tables_it(tmp_path, tiny_runs):
    """The planning columns of each row agree with its recorded episode, and the report has the
    table of them."""
    import json

    from exdof.eval.report import failure_summary, load_trials
    from exdof.eval.runner import why_columns

    out = tmp_path / "why"
    assert main(_cli(out, tiny_runs, trials=3)) == 0
    rows = [r for r in read_rows(out) if r["method"] == "envnet"]
    assert len(rows) == 3
    for r in rows:
        assert len(r["chosen"]) == r["steps"]  # one decision per control step, the stuck one included
        assert all(0 <= c <= 4 for c in r["chosen"]) and (r["stuck"] == (r["chosen"][-1] == 0))
        assert len(r["step_attempts"].split(";")) == len(r["chosen"])
    rec = next(r for r in rows if r["recording"])
    episode = json.loads((out / rec["recording"] / "episode.json").read_text())
    want = why_columns(episode["records"])
    assert {k: rec[k] for k in want} == want
    cols = load_trials(out)
    idx = np.flatnonzero(cols["method"] == "envnet")
    f = failure_summary(cols, idx)
    failed = sum(r[f"attempts_{k}"] for r in rows for k in ("unreachable", "collision", "limits", "other"))
    assert f["failed_per_trial"] == pytest.approx(failed / 3)
    assert main(["eval", "report", str(out), "-o", str(out / "report.md")]) == 0
    text = (out / "report.md").read_text()
    assert "## Why trials stopped" in text and "ran a(2..N) %" in text


def test_compare_cli_prints_the_paired_effects(tmp_path, capsys):
    out = tmp_path / "cmp"
    methods = [MethodSpec("still"), MethodSpec("oracle")]
    cfg = EvalConfig(protocol={"name": "pose-reaching"}, methods=methods, worlds=["arm/0"], trials=6, steps=4)
    run_evaluation(cfg, out, workers=0, progress=False)
    capsys.readouterr()
    assert main(["eval", "compare", str(out), "--chain", "still", "oracle"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("| family | method | vs |") and len(lines) == 3
    cells = [c.strip() for c in lines[2].split("|")[1:-1]]
    assert cells[:4] == ["sim", "oracle:", "still:", "6"] and cells[5] == "0.0"
    assert float(cells[6].split()[0]) == pytest.approx(float(cells[4]))  # still never succeeds: diff = oracle's SR
    assert main(["eval", "compare", str(out), "--chain", "still", "envnet:gs+"]) == 2
    assert "no trials of ['envnet:gs+']" in capsys.readouterr().err


def test_trials_of_several_folders_combine_with_list_columns_of_other_widths(tmp_path):
    from exdof.eval.report import load_trials, load_trials_of

    for name, steps in (("a", 2), ("b", 4)):
        cfg = EvalConfig(
            protocol={"name": "pose-reaching"}, methods=[MethodSpec("oracle")], worlds=["arm/0"], trials=2, steps=steps
        )
        run_evaluation(cfg, tmp_path / name, workers=0, progress=False)
    a, b = load_trials(tmp_path / "a"), load_trials(tmp_path / "b")
    both = load_trials_of([tmp_path / "a", tmp_path / "b"])
    assert a["chosen"].shape == (2, 2) and b["chosen"].shape == (2, 4) and both["chosen"].shape == (4, 4)
    assert np.isnan(both["chosen"][:2, 2:]).all() and np.array_equal(both["chosen"][2:], b["chosen"])
    assert list(both["steps"]) == [*a["steps"], *b["steps"]]
