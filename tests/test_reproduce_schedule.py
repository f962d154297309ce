"""The train stage's dependency graph over processes (:mod:`exdof.reproduce.schedule`), with
jobs that are threads standing in for processes: the order, the slots, the threads, failures and
a stop. The real processes run in the smoke reproduction (tests/test_reproduce.py)."""

from __future__ import annotations

import threading
import time

import pytest

from exdof.errors import TrainError
from exdof.reproduce.schedule import Job, run_graph, runnable, threads_for

# The reproduction's graph: gs+ chain first, then arm, then gs-.
GRAPH = [
    Job("vunet_gsplus"),
    Job("envnet_gsplus", ("vunet_gsplus",)),
    Job("objnet_gsplus", ("vunet_gsplus", "envnet_gsplus")),
    Job("objnet_gsplus_still", ("vunet_gsplus", "objnet_gsplus")),
    Job("il_gsplus"),
    Job("vunet_arm"),
    Job("envnet_arm", ("vunet_arm",)),
    Job("il_arm"),
]


class FakeProcess:
    """A job as a thread that sleeps ``seconds`` and exits with ``code``; it logs its start and end."""

    def __init__(self, name: str, seconds: float, code: int, log: list, lock: threading.Lock) -> None:
        self.name, self.exitcode, self.terminated = name, None, False
        self._code, self._log, self._lock = code, log, lock
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(seconds,), daemon=True)
        self._t.start()

    def _run(self, seconds: float) -> None:
        with self._lock:
            self._log.append(("start", self.name))
        stopped = self._stop.wait(seconds)
        with self._lock:
            self._log.append(("end", self.name))
        self.exitcode = -15 if stopped else self._code

    def is_alive(self) -> bool:
        return self._t.is_alive()

    def terminate(self) -> None:
        self.terminated = True
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        self._t.join(timeout)


def run_fakes(jobs, slots=2, cores=2, seconds=None, codes=None, **kw):
    log, lock, started, threads = [], threading.Lock(), {}, {}

    def start(job, n):
        threads[job.name] = n
        started[job.name] = FakeProcess(
            job.name, (seconds or {}).get(job.name, 0.05), (codes or {}).get(job.name, 0), log, lock
        )
        return started[job.name]

    run_graph(jobs, start, slots=slots, cores=cores, poll_s=0.01, **kw)
    return log, started, threads


def test_runnable_follows_the_graph_and_its_order():
    assert [j.name for j in runnable(GRAPH, set(), set())] == ["vunet_gsplus", "il_gsplus", "vunet_arm", "il_arm"]
    got = runnable(GRAPH, {"vunet_gsplus", "vunet_arm"}, {"il_gsplus"})
    assert [j.name for j in got] == ["envnet_gsplus", "envnet_arm", "il_arm"]
    # A job outside the graph counts as finished (a run trained before, restored from a bundle).
    assert [j.name for j in runnable([Job("b", ("a",))], set(), set())] == ["b"]


def test_a_job_gets_every_core_only_where_nothing_can_run_beside_it():
    chain = [Job("a"), Job("b", ("a",)), Job("c", ("b",))]
    assert threads_for(chain[0], chain, set(), set(), cores=4, slots=2) == 4  # b and c wait for it
    assert threads_for(GRAPH[0], GRAPH, set(), set(), cores=4, slots=2) == 2  # il_gsplus could run beside it
    assert threads_for(GRAPH[0], GRAPH, set(), set(), cores=2, slots=4) == 1
    assert threads_for(chain[1], chain, {"a"}, {"x"}, cores=4, slots=2) == 2  # another job still running


def test_the_graph_runs_in_order_within_its_slots():
    seconds = {"vunet_gsplus": 0.15, "envnet_gsplus": 0.15}
    done = []
    log, started, threads = run_fakes(GRAPH, slots=2, seconds=seconds, finished=lambda j: done.append(j.name))
    assert sorted(done) == sorted(j.name for j in GRAPH) and not any(p.terminated for p in started.values())
    running, order = set(), {}
    for k, (what, name) in enumerate(log):
        if what == "start":
            running.add(name)
            assert len(running) <= 2
            order[name] = k
        else:
            running.discard(name)
    ends = {name: k for k, (what, name) in enumerate(log) if what == "end"}
    for job in GRAPH:  # nothing starts before what it needs has ended
        assert all(ends[d] < order[job.name] for d in job.after)
    # The first free slot went to the graph's order: il_gsplus beside the first VUNet.
    assert [n for w, n in log if w == "start"][:2] == ["vunet_gsplus", "il_gsplus"]
    assert threads["vunet_gsplus"] == 1 and threads["objnet_gsplus_still"] in (1, 2)


def test_a_failed_job_starts_nothing_more_and_is_named():
    with pytest.raises(TrainError, match=r"vunet_gsplus \(exit code 3\)"):
        run_fakes(GRAPH, slots=2, codes={"vunet_gsplus": 3})
    # a fails while b runs: b is let finish, c (after a) and d (a free slot) never start.
    log, started, lock = [], {}, threading.Lock()

    def start(job, n):
        started[job.name] = FakeProcess(
            job.name, 0.2 if job.name == "b" else 0.01, 3 if job.name == "a" else 0, log, lock
        )
        return started[job.name]

    with pytest.raises(TrainError):
        run_graph([Job("a"), Job("b"), Job("c", ("a",)), Job("d")], start, slots=2, cores=2, poll_s=0.01)
    assert set(started) == {"a", "b"} and not started["b"].terminated and started["b"].exitcode == 0


def test_a_stop_terminates_the_running_jobs():
    started = {}
    lock, log = threading.Lock(), []

    def start(job, n):
        started[job.name] = FakeProcess(job.name, 5.0, 0, log, lock)
        return started[job.name]

    def status(running):
        raise KeyboardInterrupt

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_graph([Job("a"), Job("b")], start, slots=2, cores=2, poll_s=0.01, status=status, status_every_s=0.05)
    assert time.monotonic() - t0 < 3 and all(p.terminated and not p.is_alive() for p in started.values())


def test_bad_graphs_are_refused():
    with pytest.raises(TrainError, match="cycle"):
        run_graph([Job("a", ("b",)), Job("b", ("a",))], lambda j, n: None, slots=2, cores=2)
    with pytest.raises(TrainError, match="unique"):
        run_graph([Job("a"), Job("a")], lambda j, n: None, slots=2, cores=2)
    with pytest.raises(TrainError, match="slots"):
        run_graph([Job("a")], lambda j, n: None, slots=0, cores=2)


def test_a_training_process_ends_when_its_parent_is_killed():
    """A parent killed without the chance to terminate its children (SIGKILL, the OOM killer):
    the child's watchdog ends it, so no training outlives its reproduction."""
    import os
    import subprocess
    import sys

    child = (
        "import sys, time\n"
        "from exdof.reproduce.schedule import _end_with_parent\n"
        "_end_with_parent(int(sys.argv[1]), every_s=0.1)\n"  # the parent's pid, as train_in_process gets it
        "time.sleep(60)\n"
    )
    parent = (
        "import os, subprocess, sys, time\n"
        f"p = subprocess.Popen([sys.executable, '-c', {child!r}, str(os.getpid())])\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(1)\n"  # killed before or after the child watches: it ends either way
        "os.kill(os.getpid(), 9)\n"
    )
    res = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, timeout=60)
    pid = int(res.stdout.split()[0])
    deadline = time.monotonic() + 30  # the child's imports on a loaded machine
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(pid, 9)
    raise AssertionError("the child outlived its killed parent")


def test_a_run_side_by_side_trains_with_loader_workers(tmp_path):
    """The train stage's processes start their loader's worker processes (the `cpu` preset has
    two; a daemonic process could not), train the run to its end with the threads they were
    given, and write the log; the weights are those of the same run trained here."""
    import json

    import torch
    from safetensors.torch import load_file

    from exdof.reproduce.pipeline import _train_side_by_side
    from exdof.sim.collect import collect
    from exdof.train import resolve, train

    gs = tmp_path / "gs"
    collect("wheeled", ["wheeled/0"], 40, gs, size=16)

    def config(out):
        return resolve("vunet", "tiny", data=(str(gs),), out=str(out), steps=3, workers=1, seed=3)

    written = []
    _train_side_by_side([config(tmp_path / "runs" / "vunet_a")], tmp_path, None, 2, lambda: written.append(1))
    log = (tmp_path / "logs" / "train_vunet_a.log").read_text()
    assert "vunet_a with " in log and log.rstrip().endswith("vunet_a finished") and written == [1]
    here, before = tmp_path / "here", torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        train(config(here), progress=False)
    finally:
        torch.set_num_threads(before)

    def weights(run):
        return load_file(str(run / json.loads((run / "latest.json").read_text())["checkpoint"] / "model.safetensors"))

    a, b = weights(tmp_path / "runs" / "vunet_a"), weights(here)
    assert a.keys() == b.keys() and all(torch.allclose(a[k].float(), b[k].float(), atol=1e-5) for k in a)


def test_a_stopped_stage_stops_its_runs_and_they_say_so(tmp_path):
    """SIGTERM to a train stage with a run side by side: the stage exits 143, its run is
    stopped through SystemExit (its log says so; its loader's workers shut down with it), no
    training process is left, and the run has checkpoints to resume from."""
    import os
    import signal
    import subprocess
    import sys

    from exdof.sim.collect import collect

    gs = tmp_path / "gs"
    collect("wheeled", ["wheeled/0"], 40, gs, size=16)
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from exdof.reproduce.pipeline import _terminated_as_exit, _train_side_by_side\n"
        "from exdof.train import resolve\n"
        "cfg = resolve('vunet', 'tiny', data=(sys.argv[1],), out=sys.argv[2] + '/runs/vunet_a', steps=100000, "
        "workers=1, checkpoint_every=5)\n"
        "with _terminated_as_exit():\n"
        "    _train_side_by_side([cfg], Path(sys.argv[2]), None, 2, lambda: None)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(gs), str(tmp_path)], stdout=subprocess.PIPE, text=True)
    log, run = tmp_path / "logs" / "train_vunet_a.log", tmp_path / "runs" / "vunet_a"
    deadline = time.monotonic() + 120
    while not (run / "latest.json").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert (run / "latest.json").exists(), proc.communicate(timeout=5)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 143
    text = log.read_text()
    pid = int(text.split("pid ")[1].split()[0])
    assert "vunet_a stopped (exit code 143); it resumes from its last checkpoint" in text, text[-2000:]
    assert "Traceback" not in text, text[-2000:]
    try:
        os.kill(pid, 0)
        raise AssertionError(f"the training process {pid} outlived its stage")
    except ProcessLookupError:
        pass
