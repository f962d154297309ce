"""The train stage's runs side by side: a dependency graph run over a few processes.

On a machine of few cores one training run does not use them all well: on 2 cores a step
with 2 threads is 1.4-1.6x one with 1, so two runs with a thread each train 1.2-1.6x as many
samples a second as one run with both (docs/benchmarks.md, "The train stage's runs side by
side"). The reproduction's runs form a graph (a policy trains
through its cell's VUNet, ObjNet from EnvNet and each ObjNet stage from the one before), so
:func:`run_graph` starts each run as soon as the runs it needs have finished, up to ``slots``
at once, in the order given (the reproduction gives its longest chain first). A run that can
have nothing beside it (nothing else running, and every run still waiting needs it) gets all
the cores.

:func:`train_in_process` is what :func:`run_graph`'s processes run: one :func:`exdof.train.train`
with its thread count, its output to a log file, and an end of its own when its parent dies.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from exdof.errors import TrainError

__all__ = ["Job", "run_graph", "runnable", "threads_for", "train_in_process", "usable_cores"]


@dataclass(frozen=True)
class Job:
    """One run of the graph.

    Attributes:
        name: the run's name (unique in the graph).
        after: the names of the jobs that must finish before it starts (jobs outside the graph
            are taken as finished).
    """

    name: str
    after: tuple[str, ...] = ()


class Handle(Protocol):
    """What :func:`run_graph` needs of a started job (a :class:`multiprocessing.Process`)."""

    exitcode: int | None

    def is_alive(self) -> bool: ...

    def terminate(self) -> None: ...

    def join(self, timeout: float | None = None) -> None: ...


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _needs(jobs: Sequence[Job]) -> dict[str, set[str]]:
    """Every job's transitive dependencies inside the graph; refuses unknown names and cycles."""
    by = {j.name: j for j in jobs}
    if len(by) < len(jobs):
        raise TrainError(f"job names must be unique, got {[j.name for j in jobs]}")
    out: dict[str, set[str]] = {}

    def walk(name: str, path: tuple[str, ...]) -> set[str]:
        if name in path:
            raise TrainError(f"the jobs depend on each other in a cycle: {' -> '.join((*path, name))}")
        if name not in out:
            got: set[str] = set()
            for dep in by[name].after:
                if dep in by:
                    got |= {dep, *walk(dep, (*path, name))}
            out[name] = got
        return out[name]

    for j in jobs:
        walk(j.name, ())
    return out


def runnable(jobs: Sequence[Job], done: set[str], running: set[str]) -> list[Job]:
    """The jobs that can start now, in the graph's order: not started, every job they need
    (inside the graph) finished."""
    names = {j.name for j in jobs}
    return [
        j
        for j in jobs
        if j.name not in done and j.name not in running and all(d in done or d not in names for d in j.after)
    ]


def threads_for(job: Job, jobs: Sequence[Job], done: set[str], running: set[str], cores: int, slots: int) -> int:
    """The threads ``job`` starts with: all ``cores`` where nothing can run beside it (no other
    job running, every job still waiting needs it), else an equal share of them per slot."""
    needs = _needs(jobs)
    waiting = [j.name for j in jobs if j.name not in done and j.name not in running and j.name != job.name]
    alone = not (running - {job.name}) and all(job.name in needs[w] for w in waiting)
    return cores if alone else max(1, cores // slots)


def run_graph(
    jobs: Sequence[Job],
    start: Callable[[Job, int], Handle],
    *,
    slots: int,
    cores: int,
    finished: Callable[[Job], object] = lambda job: None,
    status: Callable[[list[str]], object] = lambda running: None,
    poll_s: float = 1.0,
    status_every_s: float = 60.0,
) -> None:
    """Run the graph, up to ``slots`` jobs at once: ``start(job, threads)`` starts one (a
    process), ``finished(job)`` is called as each ends well (the reproduction writes its bundle
    there), ``status(names)`` every ``status_every_s`` with the running jobs' names.

    A job that fails (a non-zero exit code) starts nothing more; the jobs running then are let
    finish, and :class:`~exdof.errors.TrainError` names the failed ones. On any exception in
    here (Ctrl-C, or SIGTERM raised as ``SystemExit``) the running jobs are terminated and
    joined before it propagates, so that no process outlives the stage (each run resumes from
    its last checkpoint)."""
    if slots < 1 or cores < 1:
        raise TrainError(f"slots and cores must be >= 1, got {slots} and {cores}")
    _needs(jobs)  # names and cycles, before anything starts
    done: set[str] = set()
    running: dict[str, Handle] = {}
    failed: list[str] = []
    last_status = time.monotonic()
    try:
        while True:
            if not failed:
                for job in runnable(jobs, done, set(running))[: slots - len(running)]:
                    running[job.name] = start(job, threads_for(job, jobs, done, set(running), cores, slots))
            if not running:
                break
            time.sleep(poll_s)
            for name, h in list(running.items()):
                if h.is_alive():
                    continue
                h.join()
                del running[name]
                if h.exitcode == 0:
                    done.add(name)
                    finished(next(j for j in jobs if j.name == name))
                else:
                    failed.append(f"{name} (exit code {h.exitcode})")
            if running and time.monotonic() - last_status >= status_every_s:
                status(sorted(running))
                last_status = time.monotonic()
    finally:
        for h in running.values():
            h.terminate()
        for h in running.values():
            h.join()
    if failed:
        raise TrainError(f"training failed: {', '.join(failed)}")
    left = [j.name for j in jobs if j.name not in done]
    if left:  # unreachable with a valid graph; a guard against a job the loop could not start
        raise TrainError(f"these runs were never started: {left}")


def _end_with_parent(parent: int, every_s: float = 2.0) -> None:
    """A daemon thread that ends this process when its parent is gone (killed without the
    chance to terminate its children), so that no training outlives its reproduction."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(143)

    threading.Thread(target=watch, name="exdof-end-with-parent", daemon=True).start()


def train_in_process(config: dict, device: str | None, threads: int, log: str, parent: int) -> None:
    """A :func:`run_graph` process: train the run of ``config`` (:meth:`TrainConfig.to_dict`)
    with ``threads`` torch threads, its output appended to ``log``. SIGTERM (:func:`run_graph`
    stopping it) ends it as ``SystemExit(143)``, so that its loader's workers are shut down with
    it rather than left to notice their parent is gone."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    _end_with_parent(parent)
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", buffering=1) as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        sys.stdout = sys.stderr = f
        import torch

        from exdof.train.configs import TrainConfig
        from exdof.train.run import train

        torch.set_num_threads(threads)
        cfg = TrainConfig.from_dict(config)
        print(f"exdof reproduce: {Path(cfg.out).name} with {threads} thread(s), pid {os.getpid()}", flush=True)
        try:
            train(cfg, device=device, progress=False)
        except SystemExit as stop:
            print(
                f"exdof reproduce: {Path(cfg.out).name} stopped (exit code {stop.code}); it resumes from its last "
                "checkpoint",
                flush=True,
            )
            raise
        print(f"exdof reproduce: {Path(cfg.out).name} finished", flush=True)
