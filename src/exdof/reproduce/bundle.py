"""A reproduction's bundle: what ``exdof reproduce`` made, small enough to commit, so that a
reproduction whose working folder does not survive (a session, a spot machine, a CI runner)
goes on elsewhere: ``exdof reproduce --preset P --out DIR --bundle BUNDLE``.

At the start the finished work in ``BUNDLE`` that ``DIR`` lacks is restored into ``DIR``; after
each training run and evaluation job, every ``PACK_EVERY_S``, and when the command stops (also
on an error, Ctrl-C or SIGTERM), ``DIR``'s work is written to ``BUNDLE``. The data is not
bundled: the data stage remakes it, and only training needs it. The same seeds give the same
episodes on the same machine; another CPU may round the physics differently, so each run of the
data stage records a digest per set (``Dataset.digest``) and the report says whether they all
agree.

Layout of ``BUNDLE``::

    reproduce.json            the record of the stages (merged: a stage run in several places
                              keeps each place's seconds under "history")
    runs/<name>/              a finished training run:
        model.json            its last checkpoint's description
        model.safetensors     its weights, float16 (half the size; see "dtype" in bundle.json)
        config.json, metrics.json, metrics.csv   as the run wrote them (curves, provenance)
        bundle.json           {"step", "dtype", "source_sha256": SHA-256 of the float32 weights}
    eval/<job>/               an evaluation job: config.json, plan.json, trials.jsonl (resumable:
                              the runner skips the trials it holds), recordings' strip.png and
                              episode.json (not the MP4 and Rerun files)
    manifest.json, report.md, report_figures/

    partial/<name>/           a training run stopped mid-way: its last checkpoint whole (float32
                              weights, optimizer and RNG state), latest.json and the run files;
                              removed when the run is bundled finished

A restored run is a finished run folder (``checkpoints/step_N`` with ``latest.json``), so
training skips it and evaluation loads it; its weights are the float16 values (in float32 after
loading). A restored partial run is the run folder as it was at its last checkpoint, so training
resumes it exactly as if it had not stopped (``exdof.train.run``): a run longer than a session
goes on in the next one. A partial run costs its checkpoint's size (about 3x the float32
weights: 13 MB for the `cpu` preset's EnvNet, 40 MB for its VUNet) each time it is committed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from exdof.errors import EvalError

__all__ = ["finished_step", "pack", "restore", "stage_history"]

#: Per evaluation job, the files that are bundled (recordings: only these names).
_EVAL_FILES = ("config.json", "plan.json", "trials.jsonl")
_RECORDING_FILES = ("strip.png", "episode.json")
_RUN_FILES = ("config.json", "metrics.json", "metrics.csv")
#: A checkpoint's files (exdof.models.io.save_checkpoint); a partial run carries them all.
_CHECKPOINT_FILES = ("model.json", "model.safetensors", "optimizer.safetensors", "state.json")


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)


def _copy(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` through a temporary name (a kill never leaves half a file)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)


def finished_step(run: str | Path) -> int | None:
    """The step of ``run``'s last checkpoint if the run reached its configured steps, else
    ``None`` (no run, a run stopped mid-way, or one without ``config.json``)."""
    from exdof.train.configs import run_config

    run = Path(run)
    try:
        steps = run_config(run).optim.steps
    except (OSError, ValueError, KeyError):
        return None
    latest = _latest(run)
    step = _step(latest)
    ckpt = run / str(latest.get("checkpoint", ""))
    if step < steps or not (ckpt / "model.safetensors").is_file():
        return None
    return step


def stage_history(*entries: dict | None) -> list[dict]:
    """Every distinct run of a stage (``finished``, ``seconds``, ``made``) in the ``reproduce.json``
    stage ``entries`` given (``None`` skipped) and in their ``"history"``, in order of finish."""
    runs: dict = {}
    for e in entries:
        for h in [*(e or {}).get("history", []), *([e] if e else [])]:
            runs.setdefault((h["finished"], h["seconds"]), {k: h[k] for k in ("finished", "seconds", "made") if k in h})
    return [runs[k] for k in sorted(runs)]


def _merge_record(dst: Path, src: Path) -> None:
    """Merge the ``reproduce.json`` at ``src`` into the one at ``dst`` (created if missing).

    A stage known to one side only is taken from it. A stage known to both keeps the later
    finish as its entry, and under ``"history"`` every distinct run of it (finish time,
    seconds, what it made), so the report can give the total time of a stage run in pieces.
    """
    new = json.loads(src.read_text())
    if not dst.exists():
        _write_json(dst, new)
        return
    doc = json.loads(dst.read_text())
    if doc.get("preset") != new.get("preset"):
        raise EvalError(
            f"{dst} records a {doc.get('preset')!r} reproduction, {src} a {new.get('preset')!r} one: "
            "use one bundle per preset"
        )
    stages = doc.setdefault("stages", {})
    for name, entry in new.get("stages", {}).items():
        old = stages.get(name)
        latest = entry if not old or entry["finished"] >= old["finished"] else old
        stages[name] = {**latest, "history": stage_history(old, entry)}
    doc["provenance"] = new.get("provenance", doc.get("provenance"))
    _write_json(dst, doc)


def pack(out: str | Path, bundle: str | Path) -> dict:
    """Write ``out``'s finished work, and its runs stopped mid-way, to ``bundle`` (see the module
    docstring); returns what it wrote: ``{"runs": [names], "partial": [names], "eval": {job:
    trials}}``. Idempotent: a run whose float32 weights are unchanged since the last pack, or a
    partial run at the step the bundle holds, is not rewritten."""
    from exdof.eval.runner import read_rows
    from exdof.models.io import cast_weights
    from exdof.provenance import sha256_file

    out, bundle = Path(out), Path(bundle)
    bundle.mkdir(parents=True, exist_ok=True)
    wrote: dict = {"runs": [], "partial": [], "eval": {}}
    for run in sorted(p for p in (out / "runs").glob("*") if p.is_dir()):
        step = finished_step(run)
        if (run / "bundle.json").exists():  # itself restored finished
            continue
        if step is None:
            if _pack_partial(run, bundle / "partial" / run.name):
                wrote["partial"].append(run.name)
            continue
        ckpt = run / json.loads((run / "latest.json").read_text())["checkpoint"]
        digest = sha256_file(ckpt / "model.safetensors")
        dst = bundle / "runs" / run.name
        meta_path = dst / "bundle.json"
        if meta_path.exists() and json.loads(meta_path.read_text()).get("source_sha256") == digest:
            continue
        dst.mkdir(parents=True, exist_ok=True)
        cast_weights(ckpt / "model.safetensors", dst / "model.safetensors", "float16")
        _copy(ckpt / "model.json", dst / "model.json")
        for name in _RUN_FILES:
            if (run / name).exists():
                _copy(run / name, dst / name)
        _write_json(meta_path, {"step": step, "checkpoint": ckpt.name, "dtype": "float16", "source_sha256": digest})
        shutil.rmtree(bundle / "partial" / run.name, ignore_errors=True)  # finished now
        wrote["runs"].append(run.name)
    for job in sorted(p for p in (out / "eval").glob("*") if p.is_dir() and (p / "trials.jsonl").exists()):
        dst = bundle / "eval" / job.name
        for name in _EVAL_FILES:
            if (job / name).exists():
                _copy(job / name, dst / name)
        for f in job.glob("recordings/**/*"):
            if f.name in _RECORDING_FILES and f.is_file():
                target = dst / f.relative_to(job)
                if not target.exists() or target.stat().st_size != f.stat().st_size:
                    _copy(f, target)
        wrote["eval"][job.name] = len(read_rows(job))
    for name in ("manifest.json", "report.md"):
        if (out / name).exists():
            _copy(out / name, bundle / name)
    if (out / "report_figures").is_dir():
        for f in (out / "report_figures").iterdir():
            _copy(f, bundle / "report_figures" / f.name)
    if (out / "reproduce.json").exists():
        _merge_record(bundle / "reproduce.json", out / "reproduce.json")
    return wrote


def restore(bundle: str | Path, out: str | Path) -> dict:
    """Restore into ``out`` the work of ``bundle`` that ``out`` lacks; returns ``{"runs":
    [names], "partial": [names], "eval": {job: trials}}``. A run ``out`` already finished, or is
    training (it has a ``latest.json``), is left alone, unless ``out``'s is behind the bundle's
    partial run of that name (then the bundle's is restored over it); an evaluation job's rows
    are merged (the union of both sides' trials, by trial)."""
    out, bundle = Path(out), Path(bundle)
    done: dict = {"runs": [], "partial": [], "eval": {}}
    if not bundle.exists():
        return done
    for src in sorted(p for p in (bundle / "runs").glob("*") if (p / "bundle.json").exists()):
        run = out / "runs" / src.name
        if (run / "latest.json").exists():
            continue
        meta = json.loads((src / "bundle.json").read_text())
        ckpt = run / "checkpoints" / meta["checkpoint"]
        for name in ("model.json", "model.safetensors"):
            _copy(src / name, ckpt / name)
        for name in _RUN_FILES:
            if (src / name).exists():
                _copy(src / name, run / name)
        _write_json(run / "bundle.json", {**meta, "restored_from": str(bundle.resolve())})
        _write_json(run / "latest.json", {"checkpoint": f"checkpoints/{meta['checkpoint']}", "step": meta["step"]})
        done["runs"].append(src.name)
    for src in sorted(p for p in (bundle / "partial").glob("*") if (p / "latest.json").exists()):
        if not (bundle / "runs" / src.name / "bundle.json").exists() and _restore_partial(src, out / "runs" / src.name):
            done["partial"].append(src.name)
    for src in sorted(p for p in (bundle / "eval").glob("*") if (p / "trials.jsonl").exists()):
        job = out / "eval" / src.name
        for f in src.rglob("*"):
            if f.is_file() and f.name != "trials.jsonl" and not (job / f.relative_to(src)).exists():
                _copy(f, job / f.relative_to(src))
        done["eval"][src.name] = _merge_rows(src / "trials.jsonl", job / "trials.jsonl")
    if (bundle / "reproduce.json").exists():
        _merge_record(out / "reproduce.json", bundle / "reproduce.json")
    return done


def _latest(run: Path) -> dict:
    """``run``'s ``latest.json`` (``{}`` without a readable one)."""
    try:
        latest = json.loads((run / "latest.json").read_text())
    except (OSError, ValueError):
        return {}
    return latest if isinstance(latest, dict) else {}


def _step(latest: dict) -> int:
    """The step of a ``latest.json``'s content (-1 without one)."""
    try:
        return int(latest.get("step", -1))
    except (TypeError, ValueError):
        return -1


def _pack_partial(run: Path, dst: Path) -> bool:
    """Write the unfinished ``run``'s last checkpoint, run files and ``latest.json`` to ``dst``
    (``latest.json`` last: a pack cut off leaves the step before, whole); ``False`` if there is
    no checkpoint yet or ``dst`` holds that step already."""
    latest = _latest(run)
    step = _step(latest)
    if step < 0 or _step(_latest(dst)) == step:
        return False
    ckpt = run / latest["checkpoint"]
    if not all((ckpt / name).is_file() for name in _CHECKPOINT_FILES[:2]):
        return False  # pruned while we read latest.json: the next pack takes the next one
    for name in _CHECKPOINT_FILES:
        if (ckpt / name).exists():
            _copy(ckpt / name, dst / latest["checkpoint"] / name)
    for name in _RUN_FILES:
        if (run / name).exists():
            _copy(run / name, dst / name)
    _write_json(dst / "latest.json", latest)
    for old in (dst / "checkpoints").glob("*"):
        if old.name != ckpt.name:
            shutil.rmtree(old, ignore_errors=True)
    return True


def _restore_partial(src: Path, run: Path) -> bool:
    """Restore the bundle's partial run ``src`` into ``run`` if ``run`` is behind it (no run, or
    an earlier last checkpoint); its own newer checkpoints are never replaced."""
    latest = _latest(src)
    if _step(_latest(run)) >= _step(latest):
        return False
    for f in (src / latest["checkpoint"]).iterdir():
        _copy(f, run / latest["checkpoint"] / f.name)
    for name in _RUN_FILES:
        if (src / name).exists():
            _copy(src / name, run / name)
    _write_json(run / "latest.json", latest)
    return True


def _merge_rows(src: Path, dst: Path) -> int:
    """Append to ``dst`` the rows of ``src`` it lacks (a row is keyed by method, data and trial
    key, as the runner keys them); returns the rows ``dst`` then holds."""
    from exdof.eval.runner import RowAppender, read_rows, row_id

    have = read_rows(dst.parent) if dst.exists() else []
    seen = {row_id(r) for r in have}
    extra = [r for r in read_rows(src.parent) if row_id(r) not in seen]
    if extra:
        dst.parent.mkdir(parents=True, exist_ok=True)
        rows = RowAppender(dst)  # the runner's own appender: repairs a line cut off by a kill
        for r in extra:
            rows.add(r)
        rows.close()
    return len(have) + len(extra)
