"""The trial runner: every (method, trial) pair of an evaluation, in parallel, resumable, one row
per trial.

``run_evaluation(config, out)`` plans the trials of the protocol in each world
(:mod:`exdof.eval.protocols`), skips the ones already in ``out``, and runs the rest:

- in this process (``workers=0``), in local worker processes (``workers=N``; by default a
  process per core, each trial with the threads of :func:`method_threads`), or as Ray tasks
  on a cluster (``ray="auto"`` or an address; ``ray="local"`` starts a local Ray). Every backend runs the same function,
  :func:`run_job`, and a trial's result depends on the trial alone (its seed drives the
  controller, the planner reseeds per problem, the arm's reset clears the solver state), so
  serial, parallel and Ray runs give the same rows (all but the wall ``time``);
- each finished row is appended to ``out/trials.jsonl`` at once (flushed and fsynced): a killed
  run loses only the trials in flight, and rerunning the same command skips the finished ones.
  ``out/trials.parquet`` is rewritten from it every few rows and at the end (atomically);
- the first ``record`` trials of each (method, world) also write their episode (JSON, CSV, MP4,
  Rerun) and a strip figure under ``out/recordings/``.

Layout of ``out``::

    config.json      the resolved evaluation config, seed, git revision, start times
    plan.json        every trial (start and goal joints, target pose, object and displacement)
    trials.jsonl     one JSON row per finished trial (the source of truth while running)
    trials.parquet   the same rows as a table (see TRIAL_FIELDS)
    recordings/<method>/<world>/<index>/   episode.json, steps.csv, episode.mp4, episode.rrd, strip.png
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
from exdof.control.episode import CONTROL_PERIOD, EPISODE_STEPS, pose_errors
from exdof.errors import ConfigError, EvalError, WorldError
from exdof.eval.methods import MethodSpec, slug
from exdof.eval.metrics import SUCCESS_E_P, trial_success
from exdof.eval.protocols import SIM_WORLDS, TRIALS, Trial, protocol_from_dict, shared_world
from exdof.models.nets import LENS_SIZE

__all__ = [
    "COLUMNS",
    "EvalConfig",
    "RowAppender",
    "SUCCESS_E_P",
    "TRIAL_FIELDS",
    "combine",
    "method_threads",
    "read_rows",
    "row_id",
    "run_evaluation",
    "run_job",
    "why_columns",
    "write_parquet",
]

#: Config fields that fix the trials' results; a resumed run must match them.
_FIXED = ("protocol", "seed", "steps", "period", "threads")


#: The columns of ``trials.parquet`` in order, with their types (units: m, rad, s): the one
#: definition of a trial row (:func:`run_job`'s keys). ``floats``: a list of float64; ``ints``:
#: a list of int64. Why a trial ended where it did is in its row (:func:`why_columns`): the
#: step of the sequence planned at each control step (``chosen``, 0: none planned, stuck), the
#: failed planning attempts by reason, the reasons of the last step's attempts when it was
#: stuck (``stuck_reason``, e.g. ``"unreachable x8"``), and every step's attempts in order
#: (``step_attempts``: steps joined by ``;``, a step's attempts by ``,``).
TRIAL_FIELDS: tuple[tuple[str, str], ...] = (
    ("key", "str"),
    ("protocol", "str"),
    ("method", "str"),
    ("data", "str"),
    ("world", "str"),
    ("family", "str"),
    ("trial", "int"),
    ("seed", "int"),
    ("start_joints", "floats"),
    ("goal_joints", "floats"),
    ("start_pose", "floats"),
    ("target_pose", "floats"),
    ("init_e_p", "float"),
    ("init_e_r", "float"),
    ("e_p", "float"),
    ("e_r", "float"),
    ("best_step", "int"),
    ("final_e_p", "float"),
    ("final_e_r", "float"),
    ("success", "bool"),
    ("steps", "int"),
    ("stuck", "bool"),
    ("time", "float"),
    ("sim_time", "float"),
    ("object", "str"),
    ("dx", "float"),
    ("dy", "float"),
    ("recording", "str"),
    ("chosen", "ints"),
    ("attempts_unreachable", "int"),
    ("attempts_collision", "int"),
    ("attempts_limits", "int"),
    ("attempts_other", "int"),
    ("stuck_reason", "str"),
    ("step_attempts", "str"),
)
#: The planner's failure reasons counted in their own ``attempts_*`` column (any other reason,
#: e.g. ``planner timeout``, counts in ``attempts_other``).
ATTEMPT_REASONS = {
    "unreachable": "attempts_unreachable",
    "collision": "attempts_collision",
    "joint limits": "attempts_limits",
}
#: The columns of ``trials.parquet``, in order.
COLUMNS = [name for name, _ in TRIAL_FIELDS]


def _schema():
    """The Arrow schema of :data:`TRIAL_FIELDS`."""
    import pyarrow as pa

    types = {"str": pa.string(), "int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}
    types["floats"] = pa.list_(pa.float64())
    types["ints"] = pa.list_(pa.int64())
    return pa.schema([(name, types[kind]) for name, kind in TRIAL_FIELDS])


@dataclass
class EvalConfig:
    """An evaluation: a protocol (name and options), methods, worlds and trials per world.

    Attributes:
        protocol: ``{"name": "pose-reaching" | "object-reaching", **options}``.
        methods: the methods compared (:class:`~exdof.eval.methods.MethodSpec`).
        worlds: the worlds; ``arm/*`` form the "sim" family, ``heldout/*`` the "heldout" one.
        trials: trials per world (indices ``0 .. trials - 1``).
        seed: the evaluation seed (the trials' seeds derive from it).
        steps: control steps per trial (30 = 15 s at 2 Hz).
        period: the control period, s of simulated time.
        threads: torch threads per trial (the same in every backend: results depend on it);
            ``None``: each method's :func:`method_threads` on this machine, recorded in
            ``config.json`` when the evaluation starts and kept when it resumes elsewhere.
        record: the first ``record`` trials of each (method, world) are recorded.
    """

    protocol: dict = field(default_factory=lambda: {"name": "pose-reaching"})
    methods: list[MethodSpec] = field(default_factory=list)
    worlds: list[str] = field(default_factory=lambda: list(SIM_WORLDS))
    trials: int = TRIALS
    seed: int = 0
    steps: int = EPISODE_STEPS
    period: float = CONTROL_PERIOD
    threads: int | None = None
    record: int = 0

    def __post_init__(self) -> None:
        from exdof.sim.worlds import parse_world_name

        if not self.methods:
            raise ConfigError(f"an evaluation needs at least one method, got {self.methods!r}")
        for w in self.worlds:
            family, _ = parse_world_name(w)
            if family == "wheeled":
                raise WorldError(f"{w} has no arm; evaluate in arm/* (Sim) or heldout/* worlds")
        threads_ok = self.threads is None or self.threads >= 1
        if self.trials < 1 or self.steps < 1 or self.period <= 0 or not threads_ok or self.record < 0:
            raise ConfigError(
                "trials, steps and threads must be >= 1, period > 0, record >= 0; got "
                f"trials={self.trials}, steps={self.steps}, threads={self.threads}, period={self.period}, "
                f"record={self.record}"
            )
        self.make_protocol()  # validates the options

    def make_protocol(self):
        return protocol_from_dict(self.protocol)

    def to_dict(self) -> dict:
        return {
            "protocol": dict(self.protocol),
            "methods": [m.to_dict() for m in self.methods],
            "worlds": list(self.worlds),
            "trials": self.trials,
            "seed": self.seed,
            "steps": self.steps,
            "period": self.period,
            "threads": self.threads,
            "record": self.record,
        }


# ---------------------------------------------------------------------- one job (any process)
_CACHE: dict = {"robots": {}, "controllers": {}}


def _robot(world: str, camera):
    from exdof.control import SimArm

    key = (world, camera)  # equal cameras (same to_dict) share an arm
    r = _CACHE["robots"]
    if key not in r:
        r[key] = SimArm(shared_world(world), camera=camera)
    return r[key]


def _controller(spec: MethodSpec):
    c = _CACHE["controllers"]
    key = json.dumps(spec.to_dict(), sort_keys=True)
    if key not in c:
        c[key] = spec.build()
    return c[key]


def _family(world: str) -> str:
    return "sim" if world.startswith("arm/") else "heldout"


def recording_dir(method: str, trial: Trial) -> str:
    """The recording folder of a trial, relative to the evaluation folder."""
    return f"recordings/{slug(method)}/{trial.world}/{trial.index:05d}"


def run_job(job: dict) -> dict:
    """Run one trial of one method and return its row (see :data:`COLUMNS`).

    ``job``: ``{"trial": Trial dict, "method": MethodSpec dict, "protocol": protocol dict,
    "steps", "period", "threads", "record": folder to write the episode to or None}``. Worlds,
    arms and controllers are cached per process.
    """
    from exdof.geometry import DualFisheye

    t0 = time.perf_counter()
    trial = Trial.from_dict(job["trial"])
    spec = MethodSpec(**job["method"])
    protocol = protocol_from_dict(job["protocol"])
    ctrl = _controller(spec)
    camera = getattr(ctrl, "camera", None) or DualFisheye(LENS_SIZE)
    robot = _robot(trial.world, camera)
    protocol.setup(trial, robot.world)
    ep = _episode(job, trial, protocol, robot, ctrl)
    rec = _record(job, ep, trial, spec) if job.get("record") else ""
    return _trial_row(trial, spec, ep, rec, time.perf_counter() - t0)


def _episode(job: dict, trial: Trial, protocol, robot, ctrl):
    """The closed-loop episode of ``trial`` (set up in ``robot.world``), with the trial's torch
    thread count and global seed, both restored afterwards: a trial run in the caller's process
    (workers=0) leaves its torch settings as they were. An object trial's object is parked after."""
    import torch

    from exdof.control.episode import run_episode

    world = robot.world
    after = (lambda: protocol.displace(trial, world)) if trial.object else None
    threads = torch.get_num_threads()
    torch.set_num_threads(int(job["threads"]))
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(trial.seed % 2**63)
            return run_episode(
                robot,
                ctrl,
                np.asarray(trial.goal_joints),
                np.asarray(trial.start_joints),
                steps=int(job["steps"]),
                period=float(job["period"]),
                predict=bool(job.get("record")),
                target_pose=trial.target,
                after_goal=after,
                seed=trial.seed % 2**63,
            )
    finally:
        torch.set_num_threads(threads)
        if trial.object:
            world.park_object(trial.object)


def _record(job: dict, ep, trial: Trial, spec: MethodSpec) -> str:
    """Write the episode and its strip figure to ``job["record"]``; returns the recording folder
    relative to the evaluation folder."""
    from exdof.control.episode import write_episode
    from exdof.viz import episode_strip

    out = Path(job["record"])
    write_episode(ep, out, meta={"trial": trial.to_dict(), "method": spec.to_dict()})
    episode_strip(ep, out / "strip.png", title=f"{spec.label}  {trial.key}")
    return job["record_rel"]


def _trial_row(trial: Trial, spec: MethodSpec, ep, recording: str, seconds: float) -> dict:
    """The row (:data:`COLUMNS`) of ``trial`` run by ``spec`` as the episode ``ep``: errors at
    the best step (the paper's rule) and at the last, initial errors, ``seconds`` of wall time,
    and the ``recording`` folder (``""``: none)."""
    s = ep.summary
    start_pose = np.asarray(ep.records[0]["camera_pose"])
    init_e_p, init_e_r = pose_errors(start_pose, trial.target)
    return {
        "key": trial.key,
        "protocol": trial.protocol,
        "method": spec.method,
        "data": spec.data,
        "world": trial.world,
        "family": _family(trial.world),
        "trial": trial.index,
        "seed": trial.seed,
        "start_joints": list(trial.start_joints),
        "goal_joints": list(trial.goal_joints),
        "start_pose": start_pose.reshape(16).tolist(),
        "target_pose": list(trial.target_pose),
        "init_e_p": init_e_p,
        "init_e_r": init_e_r,
        "e_p": s["best_e_p"],
        "e_r": s["best_e_r"],
        "best_step": s["best_step"],
        "final_e_p": s["final_e_p"],
        "final_e_r": s["final_e_r"],
        "success": trial_success(s),
        "steps": s["steps"],
        "stuck": bool(s["stuck"]),
        "time": seconds,
        "sim_time": s["sim_seconds"],
        "object": trial.object,
        "dx": trial.displacement[0],
        "dy": trial.displacement[1],
        "recording": recording,
        **why_columns(ep.records),
    }


def why_columns(records: list[dict]) -> dict:
    """The columns of a trial row that say why it ended where it did (see
    :data:`TRIAL_FIELDS`), from its episode records (the control steps' decisions)."""
    out: dict = {name: 0 for name in (*ATTEMPT_REASONS.values(), "attempts_other")}
    chosen, steps, last = [], [], []
    for rec in records:
        if "attempts" not in rec:
            continue  # the start record: no decision
        reasons = [str(reason) for _, reason in rec["attempts"]]
        chosen.append(int(rec["index"]) if rec.get("index") is not None else 0)
        steps.append(",".join(reasons))
        for reason in reasons:
            if reason != "ok":
                out[ATTEMPT_REASONS.get(reason, "attempts_other")] += 1
        last = reasons if rec.get("stuck") else []
    out.update(
        chosen=chosen,
        stuck_reason=", ".join(f"{r} x{n}" for r, n in collections.Counter(last).most_common()),
        step_attempts=";".join(steps),
    )
    return out


# ---------------------------------------------------------------------- storage
def read_rows(out: str | Path) -> list[dict]:
    """The finished rows in ``out/trials.jsonl``, one per (method, trial) (the first kept); a
    line cut off by a kill is dropped."""
    path = Path(out) / "trials.jsonl"
    rows: dict = {}
    if not path.exists():
        return []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # the last line of a killed run
        rows.setdefault(row_id(row), row)
    return list(rows.values())


def write_parquet(rows: Iterable[dict], path: str | Path) -> Path:
    """Write ``rows`` (sorted by method and key) as ``trials.parquet`` atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    rows = sorted(rows, key=lambda r: (r["protocol"], r["method"], r["data"], r["key"]))
    table = pa.Table.from_pylist([{c: r.get(c) for c in COLUMNS} for r in rows], schema=_schema())
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)
    return path


def combine(dirs: Iterable[str | Path], out: str | Path) -> Path:
    """The rows of several evaluation folders as one ``out/trials.parquet`` (recordings by
    absolute path, so they stay where they are); returns ``out``. Raises
    :class:`~exdof.errors.EvalError` if none has rows."""
    out = Path(out)
    rows, dirs = [], [Path(d) for d in dirs]
    for d in dirs:
        for r in read_rows(d):
            rows.append({**r, "recording": str((d / r["recording"]).resolve()) if r["recording"] else ""})
    if not rows:
        raise EvalError(f"no trials in {[str(d) for d in dirs]}: run the evaluation there first")
    out.mkdir(parents=True, exist_ok=True)
    write_parquet(rows, out / "trials.parquet")
    return out


def row_id(row: dict) -> tuple[str, str]:
    """The identity of a row: ``(method label, trial key)``; one row per identity is kept."""
    return (f"{row['method']}:{row['data']}" if row["data"] else row["method"], row["key"])


class RowAppender:
    """Appends rows to ``trials.jsonl``, each flushed and fsynced; repairs a cut-off last line
    (a kill mid-write) when it opens the file."""

    def __init__(self, path: Path) -> None:
        if path.exists():
            text = path.read_bytes()
            if text and not text.endswith(b"\n"):  # a kill mid-write: drop the partial line
                path.write_bytes(text[: text.rfind(b"\n") + 1])
        self.f = open(path, "a")  # held open for the run

    def add(self, row: dict) -> None:
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


# ---------------------------------------------------------------------- backends
def _serial(jobs: list[dict]) -> Iterator[dict]:
    for job in jobs:
        yield run_job(job)


@contextlib.contextmanager
def _spawnable_main():
    """Spawned workers re-import the parent's ``__main__`` (its file, or its module with ``-m``)
    before they run anything. They need only :func:`run_job`, which lives in this module, so the
    main module is hidden while they start: scripts work without an ``if __name__ ==
    "__main__"`` guard, and so do scripts read from standard input (``python - <<EOF``)."""
    main = sys.modules.get("__main__")
    saved = {k: getattr(main, k) for k in ("__file__", "__spec__") if hasattr(main, k)}
    for k in saved:
        if k == "__file__":
            del main.__file__
        else:
            main.__spec__ = None
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(main, k, v)


def _processes(jobs: list[dict], workers: int) -> Iterator[dict]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # no GL context or torch thread pool crosses a fork
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:  # run_job sets each trial's threads
        with _spawnable_main():
            pending = {pool.submit(run_job, j) for j in jobs}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        finally:
            for f in pending:
                f.cancel()


def _ray(jobs: list[dict], address: str) -> Iterator[dict]:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("--ray needs Ray: pip install 'exdof[cluster]' (or pip install ray)") from exc
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    task = ray.remote(run_job)
    pending = [task.options(num_cpus=int(j["threads"])).remote(j) for j in jobs]  # a CPU per thread
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        for ref in pending:
            ray.cancel(ref)


# ---------------------------------------------------------------------- the evaluation
def method_threads(spec: MethodSpec, cores: int | None = None) -> int:
    """The torch threads a trial of ``spec`` gets when the evaluation leaves them to the runner
    (``EvalConfig.threads=None``): one, for every method, and a worker process per core
    (:func:`_backend`). Measured on 2 cores (docs/benchmarks.md, evaluation throughput): MPC
    gains nothing from a second thread, and RO (CEM through the VUNet, the most network-heavy
    controller) runs 1.6x faster per trial on two threads but 1.2x more trials an hour as two
    one-thread processes. ``spec`` and ``cores`` are the inputs a per-method rule would use."""
    del spec, cores
    return 1


def _thread_plan(out: Path, config: EvalConfig) -> dict[str, int]:
    """Torch threads per method label: ``config.threads`` for all, or (``None``) the plan that
    ``out/config.json`` recorded for the methods it has, :func:`method_threads` for new ones."""
    if config.threads is not None:
        return {m.label: config.threads for m in config.methods}
    path = out / "config.json"
    recorded = json.loads(path.read_text()).get("threads_by_method", {}) if path.exists() else {}
    return {m.label: int(recorded.get(m.label, method_threads(m))) for m in config.methods}


def _adopt_recorded_threads(out: Path, config: EvalConfig) -> None:
    """``threads=None`` means the runner's plan, and a resumed evaluation keeps the plan it was
    started with: an explicit thread count recorded in ``out/config.json`` is adopted."""
    path = out / "config.json"
    if config.threads is None and path.exists():
        with contextlib.suppress(json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            recorded = json.loads(path.read_text())["config"].get("threads")
            if recorded is not None:
                config.threads = int(recorded)


#: Training-config fields that do not change a run's weights (bookkeeping, validation, where it
#: wrote), left out of :func:`_config_fingerprint`.
_NOT_WEIGHTS = ("out", "val_data", "workers", "log_every", "val_every", "val_batches", "checkpoint_every", "keep")


def _names_only(x):
    """``x`` (a JSON value) with every path-like string (one holding a ``/``) cut to its last part."""
    if isinstance(x, dict):
        return {k: _names_only(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_names_only(v) for v in x]
    return Path(x).name if isinstance(x, str) and "/" in x else x


def _config_fingerprint(run: str | Path) -> str | None:
    """12 hex digits of the training settings in ``run/config.json`` that make its weights (the
    config without bookkeeping, the resolved values; paths by their last part, so that the run
    restored elsewhere has the same), or ``None`` where the folder has no readable config."""
    path = Path(run) / "config.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("config"), dict):
        return None
    config = {k: v for k, v in doc["config"].items() if k not in _NOT_WEIGHTS}
    made = {"config": config, "resolved": doc.get("resolved"), "vunet": doc.get("vunet_checkpoint")}
    text = json.dumps(_names_only(made), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _weights_by_method(config: EvalConfig) -> dict[str, dict[str, str | None]]:
    """Which weights each method's rows come from: per method label, per role, the run folder's
    name and its checkpoint, and the fingerprint of its training settings
    (``"envnet_gsplus/step_0014000@1a2b3c4d5e6f"``; ``None``: not loadable now). A resumed
    evaluation refuses a method whose weights changed, so that old rows never stand for other
    weights, also a run trained again under the same name to the same step with other settings
    (data, steps, init); names, not paths, so that a bundle restored elsewhere keeps its rows."""
    from exdof.errors import CheckpointError
    from exdof.models.io import checkpoint_dir

    ids: dict[str, dict[str, str | None]] = {}
    for m in config.methods:
        roles: dict[str, str | None] = {}
        for role, run in sorted(m.runs.items()):
            try:
                ckpt = checkpoint_dir(run)
            except CheckpointError:
                roles[role] = None
                continue
            ident = Path(run).name if ckpt == Path(run) else f"{Path(run).name}/{ckpt.name}"
            fingerprint = _config_fingerprint(run)
            roles[role] = ident if fingerprint is None else f"{ident}@{fingerprint}"
        ids[m.label] = roles
    return ids


def _same_run(a: str, b: str) -> bool:
    """Two weights ids of one run: equal, or, where one has no fingerprint (recorded before
    fingerprints were), the same run folder and checkpoint."""
    if "@" in a and "@" in b:
        return a == b
    return a.split("@")[0] == b.split("@")[0]


def _same_weights(before: dict | None, now: dict) -> bool:
    """Whether a method's recorded weights (``None``: none recorded, an older evaluation) are
    ``now``'s; a role not loadable on either side is not compared."""
    if before is None:
        return True
    if set(before) != set(now):
        return False
    return all(a is None or b is None or _same_run(a, b) for a, b in ((before[k], now[k]) for k in now))


def _check_config(out: Path, config: EvalConfig) -> None:
    from exdof.provenance import provenance

    path = out / "config.json"
    _adopt_recorded_threads(out, config)
    new = config.to_dict()
    if path.exists():
        try:
            doc = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise EvalError(f"{path} is not valid JSON ({exc}): use a new --out folder") from exc
        old = doc["config"]
        diff = [k for k in _FIXED if old.get(k) != new.get(k)]
        if diff:
            raise EvalError(
                f"{out} holds an evaluation with other {diff} ({[old.get(k) for k in diff]} vs "
                f"{[new.get(k) for k in diff]}); use a new --out folder"
            )
        before, now = doc.get("weights_by_method", {}), _weights_by_method(config)
        changed = [label for label, ids in now.items() if not _same_weights(before.get(label), ids)]
        if changed:
            raise EvalError(
                f"{out} holds rows of {changed} made with other weights ({before[changed[0]]} vs "
                f"{now[changed[0]]}); use a new --out folder, or name the new weights as another method"
            )
        doc["config"] = new  # methods, worlds and trials may grow
        doc.setdefault("resumed", []).append(time.strftime("%Y-%m-%dT%H:%M:%S"))
    else:
        doc = {"config": new, "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "provenance": provenance()}
    doc["threads_by_method"] = _thread_plan(out, config)  # what the rows were (and will be) run with
    doc["weights_by_method"] = {**doc.get("weights_by_method", {}), **_weights_by_method(config)}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)


def plan_trials(config: EvalConfig) -> list[Trial]:
    """Every trial of the evaluation, world by world."""
    protocol = config.make_protocol()
    return [t for w in config.worlds for t in protocol.trials(w, config.trials, seed=config.seed)]


def run_evaluation(
    config: EvalConfig,
    out: str | Path,
    workers: int | None = None,
    ray: str | None = None,
    progress: bool = True,
    parquet_every: int = 20,
) -> dict:
    """Run (or resume) ``config`` into ``out``; returns ``{"rows", "ran", "skipped", "seconds",
    "parquet"}``.

    Args:
        workers: local worker processes; ``0`` runs in this process; default: as many as
            each method's threads leave cores for (see :func:`method_threads`).
        ray: a Ray address (``"auto"``, ``"ray://host:10001"``) or ``"local"``; overrides
            ``workers``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, config)
    trials = plan_trials(config)
    (out / "plan.json").write_text(json.dumps([t.to_dict() for t in trials]))
    jobs = _pending_jobs(config, trials, out)
    skipped = len(trials) * len(config.methods) - len(jobs)
    t0 = time.perf_counter()
    results = _backend(jobs, workers, ray)
    bar = None
    if progress and jobs:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"{config.protocol['name']} trials", unit="trial")
    ran, rows = _store(results, out, bar, parquet_every)
    return {
        "rows": rows,
        "ran": ran,
        "skipped": skipped,
        "seconds": time.perf_counter() - t0,
        "parquet": str(out / "trials.parquet"),
    }


def _pending_jobs(config: EvalConfig, trials: list[Trial], out: Path) -> list[dict]:
    """The jobs (:func:`run_job`) of the (trial, method) pairs without a row in ``out``."""
    done = {row_id(r) for r in read_rows(out)}
    threads = _thread_plan(out, config)
    jobs = []
    for t in trials:  # world-major order: workers reuse their world and controllers
        for m in config.methods:
            if (m.label, t.key) in done:
                continue
            job = {
                "trial": t.to_dict(),
                "method": m.to_dict(),
                "protocol": config.protocol,
                "steps": config.steps,
                "period": config.period,
                "threads": threads[m.label],
                "record": None,
            }
            if t.index < config.record:
                rel = recording_dir(m.label, t)
                job.update(record=str(out / rel), record_rel=rel)
            jobs.append(job)
    return jobs


def _backend(jobs: list[dict], workers: int | None, ray: str | None) -> Iterator[dict]:
    """The rows of ``jobs`` as they finish: on Ray, in worker processes, or in this process.

    By default (``workers=None``) jobs run in groups of equal thread count, each group on
    ``cores // threads`` processes (at least one): one-thread trials a process per core,
    all-core trials one after another in this process. Explicit ``workers`` run every job on
    that many processes (0: in this process)."""
    if ray:
        return _ray(jobs, ray)
    if workers is not None:
        return _serial(jobs) if workers == 0 or len(jobs) <= 1 else _processes(jobs, workers)
    return _grouped(jobs, os.cpu_count() or 1)


def _grouped(jobs: list[dict], cores: int) -> Iterator[dict]:
    """:func:`_backend`'s default: groups of equal ``threads`` (fewest threads first), each
    on as many processes as its threads leave cores for."""
    for t in sorted({int(j["threads"]) for j in jobs}):
        group = [j for j in jobs if int(j["threads"]) == t]
        n = min(len(group), max(1, cores // t))
        yield from _serial(group) if n <= 1 else _processes(group, n)


def _store(results: Iterator[dict], out: Path, bar, parquet_every: int) -> tuple[int, int]:
    """Append each row of ``results`` to ``out/trials.jsonl`` as it arrives, rewrite
    ``trials.parquet`` every ``parquet_every`` rows and at the end (also on an error or Ctrl-C);
    returns the rows appended and the rows ``out`` then holds."""
    appender = RowAppender(out / "trials.jsonl")
    n = 0
    try:
        for row in results:
            appender.add(row)
            n += 1
            if bar is not None:
                where = row["key"].split("/", 1)[1]
                bar.set_postfix_str(f"{row['method']} {where} e_p={100 * row['e_p']:.1f} cm", refresh=False)
                bar.update()
            if n % parquet_every == 0:
                write_parquet(read_rows(out), out / "trials.parquet")
    finally:
        appender.close()
        if bar is not None:
            bar.close()
        rows = read_rows(out)
        if rows:
            write_parquet(rows, out / "trials.parquet")
    return n, len(rows)
