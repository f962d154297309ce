"""One-command reproduction of the paper's experiments: ``exdof reproduce --preset P --out DIR``.

Stages, each resumable (rerunning skips finished work) and recorded in ``DIR/reproduce.json``
(what it made, its settings, seconds, the git revision):

1. ``data``: the GS data (the wheeled robot in ``wheeled/`` worlds, never in a test world) with
   a validation set from other wheeled worlds, the carried-object GS sets (the wheeled robot
   with an object riding before its camera, for ObjNet), and the Arm data (the UR3e in
   ``arm/0..2``, the Sim test worlds, as in the paper).
2. ``train``: for each training-data cell ``gs-`` (GS data without VCR), ``gs+`` (GS data with
   VCR) and ``arm`` (arm data): VUNet-6DoF, EnvNet (through that VUNet) and IL; and ObjNet on
   ``gs+``, fine-tuned from its EnvNet, then on GS data in which the wheeled robot carries an
   object (:class:`ObjnetStage`, :class:`CarriedSet`). One recipe for every cell, so only the
   data differs.
3. ``eval``: random pose reaching with MPC (``envnet``), IL and RO on each cell, plus the
   ``oracle`` and ``still`` bounds; object reaching with EnvNet and Full on ``gs+`` (Full with
   the last ObjNet stage's); in the Sim
   worlds ``arm/0..2`` and held-out worlds. The manifest of runs is ``DIR/manifest.json``.
4. ``report``: ``DIR/report.md`` (Tables I and II beside the paper's numbers, with figures;
   the reproduction's own part, :mod:`exdof.reproduce.summary`).

Layout of ``DIR``: ``data/{gs_0,gs_1,...,gs_val,arm}`` (one GS set per camera mount) and the
carried-object sets (``data/carry_*``),
``runs/<model>_<cell>``, ``eval/{pose,pose_ro,object}``, ``manifest.json``, ``report.md``,
``reproduce.json``.

Presets: ``smoke`` (minutes on a CPU: wiring, CI), ``cpu`` (2 CPU cores, hours), ``paper``
(the paper's sizes, for GPUs).
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from exdof.control.controllers import REFINE_ITERS
from exdof.control.episode import EPISODE_STEPS
from exdof.errors import ConfigError, EvalError
from exdof.eval.protocols import SIM_WORLDS
from exdof.reproduce.bundle import finished_step, pack, restore, stage_history
from exdof.reproduce.summary import summary_lines

# MODELS: the train stage trains each per cell (ObjNet on gs+ only).
from exdof.train.configs import MODELS, TRAIN_PRESETS

if TYPE_CHECKING:
    from exdof.sim.carry import CarryConfig
    from exdof.train.configs import TrainConfig

__all__ = [
    "CELLS",
    "EVAL_JOBS",
    "CarriedSet",
    "MODELS",
    "ObjnetStage",
    "PACK_EVERY_S",
    "REFINED_VARIANTS",
    "REPRODUCE_PRESETS",
    "ReproducePreset",
    "STAGES",
    "planned_runs",
    "recipe_config",
    "run_inputs",
    "reproduce",
]

STAGES = ("data", "train", "eval", "report")
#: The training-data cells: (label, data set, sample mode).
CELLS = (("gs-", "gs", "gs-"), ("gs+", "gs", "gs+"), ("arm", "arm", "arm"))
#: The eval stage's jobs, in order: pose reaching (MPC, IL and the baselines), pose reaching by
#: runtime optimisation (RO, the slow one) and object reaching (Table II).
EVAL_JOBS = ("pose", "pose_ro", "object")
#: Seconds between the bundle writes while the train or eval stage runs (an evaluation job's
#: rows are also bundled after each job, a run when it finishes), so a killed job loses at most
#: this much of its rows, and a killed training run this much plus a checkpoint interval.
PACK_EVERY_S = 600.0


@dataclass(frozen=True)
class CarriedSet:
    """A GS set in which the wheeled robot carries an object (:mod:`exdof.sim.carry`;
    docs/ablation.md, "A carried object"), made by the data stage as ``data/<name>``.

    Attributes:
        name: the set's folder under ``data/``.
        worlds: wheeled worlds, one run of ``frames`` frames each, cut into episodes of
            ``segment`` frames with one object each.
        mount: the camera mount ``(height m, pitch rad)``.
        seed: added to the reproduction's seed: other runs than the GS sets' in the same worlds.
        segment, still, radius, tray, pace: :class:`~exdof.sim.carry.CarryConfig`'s.
    """

    name: str
    worlds: tuple[str, ...]
    frames: int
    mount: tuple[float, float]
    seed: int
    segment: int = 60
    still: float = 0.0
    radius: float = 0.08
    tray: bool = False
    pace: float = 1.0

    def __post_init__(self) -> None:
        if not self.worlds or not all(w.startswith("wheeled/") for w in self.worlds):
            raise ConfigError(f"carried set {self.name!r}: wheeled worlds only, got {self.worlds}")
        if self.frames < self.segment:
            raise ConfigError(f"carried set {self.name!r}: frames ({self.frames}) below one segment ({self.segment})")
        self.carry_config()  # its checks, before any stage runs

    def carry_config(self) -> CarryConfig:
        """The :class:`~exdof.sim.carry.CarryConfig` the data stage collects with."""
        from exdof.sim.carry import CarryConfig

        return CarryConfig(segment=self.segment, still=self.still, radius=self.radius, tray=self.tray, pace=self.pace)


@dataclass(frozen=True)
class ObjnetStage:
    """A fine-tune of ObjNet gs+ after its first run (the one before it: ObjNet gs+ or the stage
    before), as ``runs/<name>``; the last stage's ObjNet is the evaluated and shipped one.

    Attributes:
        name: the run's folder under ``runs/``.
        data: data sets under ``data/``; ``"gs"`` stands for the GS sets (one per mount).
        val: the validation set under ``data/``.
        steps: optimizer steps; the stage's lr anneals over its last ``lr_decay`` steps.
        lr: its learning rate.
        vcr_curriculum: steps over which VCR grows to uniform SO(3) (0: from the start; the
            stage continues a network trained to the end of the curriculum).
    """

    name: str
    data: tuple[str, ...]
    val: str
    steps: int
    lr: float
    lr_decay: int
    vcr_curriculum: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.lr_decay <= self.steps or not self.lr > 0:
            raise ConfigError(f"ObjNet stage {self.name!r}: lr > 0 and 0 <= lr_decay <= steps ({self.steps})")


@dataclass(frozen=True)
class ReproducePreset:
    """The sizes of a reproduction.

    Attributes:
        size: pixels per lens of the data and the networks: the training preset's (not an
            argument, so the data and the networks cannot disagree).
        train_preset: the :mod:`exdof.train.configs` preset (widths, batch, checkpoints).
        gs_worlds, gs_frames: the wheeled worlds of the GS data and frames per world.
        gs_mounts: the wheeled robot's camera mounts ``(height m, pitch rad)``
            (:func:`~exdof.sim.wheeled.camera_mount`); world ``i`` is recorded with mount
            ``i mod len(gs_mounts)``, into one dataset per mount (``data/gs_0``, ``data/gs_1``...).
        gs_near_obstacles: the wheeled explorer's share of goals next to walls and furniture in
            the GS worlds (:class:`~exdof.sim.wheeled.ExplorerConfig`); the validation set keeps 0.
        val_worlds, val_frames: wheeled worlds of the validation set.
        arm_worlds, arm_frames: the arm data.
        rate_hz: the recording rate of both.
        steps: optimizer steps per model.
        lr_decay: per model, the last steps over which its lr anneals to 0
            (:attr:`~exdof.train.OptimConfig.lr_decay`; absent: constant).
        carried: the carried-object sets the data stage makes (:class:`CarriedSet`).
        objnet_stages: ObjNet gs+'s fine-tunes after its first run, in order
            (:class:`ObjnetStage`); the last one's ObjNet is the ``full`` controller's.
        policy: extra training settings of the policies (EnvNet, ObjNet, IL).
        controller: controller settings per evaluated controller (``envnet``, ``full``...),
            :class:`~exdof.control.ControllerConfig` fields, written to the manifest's
            ``"settings"``; export shipped weights with those of ``full``
            (``exdof pretrained export --set``), as ``exdof demo`` runs them. The variants
            ``envnet+refine`` and ``full+refine`` (the refinement through the VUNet, beyond the
            paper) are evaluated on gs+ beside the paper's methods.
        eval_worlds: the evaluation worlds (``arm/*`` Sim, ``heldout/*`` Held-out).
        pose_trials, ro_trials, object_trials: trials per world.
        trial_steps: control steps per trial.
        workers: evaluation worker processes (``None``: one per core).
        train_parallel: training runs at once in the train stage, each in a process of its own
            with its share of the cores (:mod:`exdof.reproduce.schedule`); 1: one after the
            other in this process.
    """

    size: int = field(init=False)
    train_preset: str
    gs_worlds: tuple[str, ...]
    gs_frames: int
    val_worlds: tuple[str, ...]
    val_frames: int
    arm_worlds: tuple[str, ...]
    arm_frames: int
    rate_hz: float
    gs_mounts: tuple[tuple[float, float], ...] = ((0.9, 0.0),)
    gs_near_obstacles: float = 0.0
    steps: dict = field(default_factory=dict)
    lr_decay: dict = field(default_factory=dict)
    carried: tuple[CarriedSet, ...] = ()
    objnet_stages: tuple[ObjnetStage, ...] = ()
    policy: dict = field(default_factory=dict)
    controller: dict = field(default_factory=lambda: copy.deepcopy(REFINED_VARIANTS))
    eval_worlds: tuple[str, ...] = (*SIM_WORLDS, "heldout/0", "heldout/1", "heldout/2")
    pose_trials: int = 50
    ro_trials: int = 15
    object_trials: int = 50
    trial_steps: int = EPISODE_STEPS
    workers: int | None = None
    train_parallel: int = 1

    def __post_init__(self) -> None:
        if self.train_preset not in TRAIN_PRESETS:
            raise ConfigError(f"train_preset must be one of {sorted(TRAIN_PRESETS)}, got {self.train_preset!r}")
        if not 1 <= len(self.gs_mounts) <= len(self.gs_worlds):
            raise ConfigError(
                f"gs_mounts: one to {len(self.gs_worlds)} mounts (world i takes mount i mod the count), "
                f"got {len(self.gs_mounts)}"
            )
        object.__setattr__(self, "size", TRAIN_PRESETS[self.train_preset]["size"])
        if self.train_parallel < 1:
            raise ConfigError(f"train_parallel must be >= 1, got {self.train_parallel}")
        made = {"gs_val", "arm", *(f"gs_{k}" for k in range(len(self.gs_mounts)))}
        carried = [c.name for c in self.carried]
        if len(set(carried)) < len(carried) or made & set(carried):
            raise ConfigError(f"carried sets need names of their own (not {sorted(made)}), got {carried}")
        sets = {"gs", *made, *carried} - {"arm"}  # the stages train in gs+ mode: wheeled sets only
        for stage in self.objnet_stages:
            unknown = sorted({*stage.data, stage.val} - sets)
            if unknown:
                raise ConfigError(
                    f"ObjNet stage {stage.name!r} reads {unknown}, which the data stage does not make as wheeled "
                    f"sets ({sorted(sets)})"
                )
        from exdof.eval.methods import slug

        names = [st.name for st in self.objnet_stages]
        taken = {f"{m}_{slug(c)}" for m in MODELS for c, _, _ in CELLS}
        if len(set(names)) < len(names) or taken & set(names):
            raise ConfigError(f"ObjNet stages need run names of their own (not the cells' runs), got {names}")

    @property
    def objnet(self) -> str:
        """The run name of the evaluated (and shipped) ObjNet: the last stage's."""
        return self.objnet_stages[-1].name if self.objnet_stages else "objnet_gsplus"


#: The policies' recipe (docs/ablation.md, chosen on Sim worlds only):
#: - goals (docs/control.md): half the pairs played backwards (a wheeled robot only drives
#:   forward), and the current view sometimes its own goal ("still goals": without them a policy
#:   never learns to stop and, in closed loop, hovers 5-15 cm from the goal);
#: - the UR3e's self-view hidden in the inputs and left out of J_i;
#: - per-step increments bounded by the data's per-step motion;
#: - VCR up to uniform SO(3), grown from 0.9 rad over the first 4,000 steps;
#: - J_a toward the recorded motion (k_a = 5: stuck -18 points in the calibration; IL has its own
#:   loss and no J_a).
_POLICY = {
    "reverse_goals": 0.5,
    "goal_min_index": 0,
    "self_mask_file": "ur3e",
    "step_bound": "auto",
    "vcr_curriculum": 4000,
    "k_a": 5.0,
}
#: The evaluated policies' run-time settings. Each looks at the goal once, as trained
#: (``ControllerConfig.derotate``): two more looks at it de-rotated gave +10 points in the
#: calibration, but -4.0 and -4.7 on the re-run's own EnvNet (docs/ablation.md, 2026-12-21).
#: EnvNet and IL also read 3 copies of each pair turned by fixed rotations, read back and
#: averaged (``ControllerConfig.ensemble``; ObjNet takes none): on the re-run's EnvNet gs+, 150
#: Sim pose trials, 33.3% read once, 82.7% with these 3 (the turned front lens at or below the
#: horizon), against 67.3 / 76.7 / 63.3% with 3 / 7 / 15 uniform turns and 73.3 / 74.7% with 7 /
#: 15 of the rule's (docs/ablation.md, "A rotation ensemble at run time"); ``envnet+single``
#: goes on measuring it.
_RUN_TIME = {"derotate": 0, "ensemble": 3}
#: The refined variants of the evaluation (docs/control.md, "Refinement through the predictor"):
#: the shipped weights' settings.
REFINED_VARIANTS = {
    "envnet+refine": {"refine_iters": REFINE_ITERS},
    "full+refine": {"refine_iters": REFINE_ITERS, "eta_p": 0.08, "eta_r": 0.1, "other_before_stuck": True},
}
#: The controllers' settings of the `cpu` reproduction: the recipe's run-time settings
#: everywhere, and ``envnet+single`` (MPC + GS+ reading each pair once, the paper's policy as
#: it is), which measures the ensemble on the reproduction's own weights and trials.
_CONTROLLERS = {
    **{name: dict(_RUN_TIME) for name in ("envnet", "full", "il")},
    **{name: {**settings, **_RUN_TIME} for name, settings in REFINED_VARIANTS.items()},
    "envnet+single": {**_RUN_TIME, "ensemble": 0},
}
#: The wheeled camera mounts (height m, pitch rad): GS4's mast (0.9 m, level), a lower camera
#: pitched down as the arm's is over a desk, and two higher ones: the arm's camera heights
#: span 0.6-1.3 m. (Under uniform SO(3) VCR a mount's pitch matters little; its height does.)
_MOUNTS = ((0.9, 0.0), (0.6, 0.4), (1.1, 0.2), (1.3, 0.0))
#: ObjNet's carried-object data and fine-tunes (docs/ablation.md, "A carried object": ObjNet
#: `c5` then `c6`, Full 15.3% -> 38.0% of 150 Sim object trials). In static wheeled worlds the RoI
#: and the rest of the view always ask for the same motion, so ObjNet trained on them reads the
#: scene; with an object carried before the camera it learns the object's motion, but only where
#: the robot stands still part of the time (``carry_still``), and it keeps the scene's alignment
#: only when the wheeled data comes back (the second stage). In the second stage the still
#: episodes' object stands on a tray fixed in the world (``carry_still_tray``: the same episodes
#: as ``carry_still`` with the tray; ObjNet `c6t`: Full 38.0% -> 42.0% in its first run, 39.3% in
#: the reproduction's on this data): a near surface under the object, as the desk is under the
#: arm's. The order matters: one 14,000-step run on the GS and carried sets together, from
#: EnvNet, reaches 7.3% (docs/ablation.md, "One ObjNet run on the mixed data"). Wheeled worlds
#: only: 12 worlds x 900 frames per set, one mount each; the validation set has other worlds and
#: another mount.
_W_EVEN, _W_ODD = tuple(f"wheeled/{i}" for i in range(0, 24, 2)), tuple(f"wheeled/{i}" for i in range(1, 24, 2))
_CARRIED = (
    CarriedSet("carry_still", _W_EVEN, 900, (0.9, 0.0), seed=1000, still=0.5, radius=0.12),
    CarriedSet("carry_move", _W_EVEN, 900, (0.9, 0.0), seed=1000),
    CarriedSet("carry_still_tray", _W_EVEN, 900, (0.9, 0.0), seed=1000, still=0.5, radius=0.12, tray=True),
    CarriedSet("carry_val", _W_ODD, 900, (0.6, 0.4), seed=2000, still=0.5, radius=0.12),
)
_OBJNET_STAGES = (
    ObjnetStage("objnet_gsplus_still", ("carry_still",), "carry_val", steps=6000, lr=1e-3, lr_decay=2000),
    ObjnetStage(
        "objnet_gsplus_carry", ("gs", "carry_still_tray", "carry_move"), "gs_val", steps=3000, lr=3e-4, lr_decay=1000
    ),
)

#: The CPU reproduction (the shipped weights' preset); ``paper`` is it at the paper's sizes.
_CPU = ReproducePreset(
    train_preset="cpu",
    gs_worlds=tuple(f"wheeled/{i}" for i in range(50)),
    gs_frames=800,
    gs_mounts=_MOUNTS,
    val_worlds=("wheeled/100", "wheeled/101"),
    val_frames=500,
    arm_worlds=SIM_WORLDS,
    arm_frames=4000,
    rate_hz=9.0,
    # EnvNet at 6,000 steps plateaus 5-12 cm from goals in closed loop (validation action
    # correlation ~0.5); the longer run is what reached 3-4 cm before (docs/control.md).
    # IL and ObjNet train as long as EnvNet (the same budget, issue 23; ObjNet then goes on in
    # its carried-object stages, 9,000 steps more). The policies' last
    # 2,000 steps anneal the lr (docs/ablation.md: validation J_i 0.0380 -> 0.0352, Sim stuck
    # -10.7 points).
    steps={"vunet": 6000, "envnet": 14000, "objnet": 14000, "il": 14000},
    lr_decay={"envnet": 2000, "objnet": 2000, "il": 2000},
    carried=_CARRIED,
    objnet_stages=_OBJNET_STAGES,
    policy=_POLICY,
    controller=copy.deepcopy(_CONTROLLERS),
    # Two runs at once on 2 cores, a thread each: a pair trains 1.2-1.6x the samples a second of
    # one run with both threads, the stage about 1.25x faster (docs/benchmarks.md, "The train
    # stage's runs side by side").
    train_parallel=2,
)

REPRODUCE_PRESETS: dict[str, ReproducePreset] = {
    "smoke": ReproducePreset(
        train_preset="tiny",
        gs_worlds=("wheeled/0", "wheeled/1"),
        gs_frames=40,
        gs_mounts=_MOUNTS[:2],
        val_worlds=("wheeled/100",),
        val_frames=30,
        arm_worlds=("arm/0",),
        arm_frames=40,
        rate_hz=3.0,
        steps={"vunet": 4, "envnet": 4, "objnet": 4, "il": 4},
        lr_decay={"envnet": 2, "objnet": 2, "il": 2},
        carried=tuple(replace(c, worlds=c.worlds[:1], frames=40, segment=20) for c in _CARRIED),
        # Steps, lr and decay of their own, so that the test sees each stage's settings applied.
        objnet_stages=tuple(replace(st, steps=3 - k, lr_decay=1, lr=st.lr / 2) for k, st in enumerate(_OBJNET_STAGES)),
        policy=_POLICY,
        controller=copy.deepcopy(_CONTROLLERS),
        eval_worlds=("arm/0", "heldout/0"),
        pose_trials=1,
        ro_trials=1,
        object_trials=1,
        trial_steps=2,
        workers=0,
    ),
    "cpu": _CPU,
    "paper": replace(
        _CPU,
        train_preset="paper",
        gs_worlds=tuple(f"wheeled/{i}" for i in range(60)),
        gs_frames=4000,
        val_worlds=("wheeled/100", "wheeled/101", "wheeled/102"),
        val_frames=2000,
        arm_frames=70000,
        steps={"vunet": 100_000, "envnet": 100_000, "objnet": 50_000, "il": 50_000},
        lr_decay={"envnet": 14_000, "objnet": 7_000, "il": 7_000},  # the `cpu` share, 1/7
        # The carried-object sets and ObjNet's fine-tunes are the `cpu` preset's, untried at these
        # sizes: beside 60 x 4,000 GS frames the carried windows' share in the second stage falls
        # from about 32% to 7%, and the stages' steps stay those of a 14,000-step ObjNet.
        pose_trials=250,
        ro_trials=50,
        object_trials=500,
        train_parallel=1,  # one run at a time on the GPU (or under torchrun for several)
    ),
}


class _Record:
    """``DIR/reproduce.json``: the preset, provenance, and per stage what it made and how long."""

    def __init__(self, out: Path, preset: str, seed: int) -> None:
        from exdof.provenance import provenance

        self.path = out / "reproduce.json"
        try:
            self.doc = json.loads(self.path.read_text()) if self.path.exists() else {}
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise EvalError(f"{self.path} is not valid JSON ({exc}): use another --out") from exc
        if self.doc and self.doc.get("preset") != preset:
            raise EvalError(f"{out} holds a {self.doc.get('preset')!r} reproduction; use another --out for {preset!r}")
        self.doc.update(
            preset=preset, seed=seed, settings=_jsonable(asdict(REPRODUCE_PRESETS[preset])), provenance=provenance()
        )
        self.doc.setdefault("stages", {})
        self.save()

    def stage(self, name: str, fn: Callable[[], dict]) -> dict:
        t0 = time.perf_counter()
        made = fn()
        entry = {"made": made, "seconds": round(time.perf_counter() - t0, 1), "finished": _now()}
        prev = self.doc["stages"].get(name)
        entry["runs"] = (prev or {}).get("runs", 0) + 1
        # Every run of the stage (one run in pieces, across restarts or machines), this one
        # included, stays under "history", so the report can give the stage's total time.
        entry["history"] = stage_history(prev, entry)
        self.doc["stages"][name] = entry
        self.save()
        return made

    def save(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.doc, indent=1))
        tmp.replace(self.path)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def _jsonable(x):
    return json.loads(json.dumps(x))


# ---------------------------------------------------------------------- stages
def _data(p: ReproducePreset, out: Path, seed: int) -> dict:
    from exdof.data import Dataset
    from exdof.sim.collect import collect
    from exdof.sim.wheeled import camera_mount

    d = out / "data"
    made = {}
    near = p.gs_near_obstacles
    # (name, robot, worlds, frames, camera mount, near_obstacles, seed, carry)
    sets = [
        (f"gs_{k}", "wheeled", p.gs_worlds[k :: len(p.gs_mounts)], p.gs_frames, camera_mount(*mount), near, seed, None)
        for k, mount in enumerate(p.gs_mounts)
    ]
    sets += [
        ("gs_val", "wheeled", p.val_worlds, p.val_frames, None, 0.0, seed, None),
        ("arm", "arm", p.arm_worlds, p.arm_frames, None, 0.0, seed, None),
    ]
    sets += [
        (c.name, "wheeled", c.worlds, c.frames, camera_mount(*c.mount), 0.0, seed + c.seed, c.carry_config())
        for c in p.carried
    ]  # fmt: skip
    workers = max(1, p.workers if p.workers is not None else (os.cpu_count() or 1))
    for name, robot, worlds, frames, T_c, near_obstacles, set_seed, carry in sets:
        # Each world is one run with its own seed (a carried set's cut into episodes), and episodes
        # are read in name order, so the data does not depend on the number of workers.
        res = collect(
            robot, list(worlds), frames, d / name, size=p.size, seed=set_seed, rate_hz=p.rate_hz, T_c=T_c,
            workers=workers, near_obstacles=near_obstacles, carry=carry,
        )  # fmt: skip
        made[name] = {
            "path": str(d / name),
            "worlds": len(worlds),
            "frames": frames * len(worlds),
            "status": res,
            # The same seeds give the same episodes on the same machine; another CPU may round the
            # physics differently: the digest says whether a reproduction made in pieces saw one data.
            "digest": Dataset(d / name).digest(),
        }
    return made


def _gs_sets(p: ReproducePreset, out: Path) -> tuple[str, ...]:
    return tuple(str(out / "data" / f"gs_{k}") for k in range(len(p.gs_mounts)))


def _sets(p: ReproducePreset, out: Path, names: tuple[str, ...]) -> tuple[str, ...]:
    """The paths of data sets by name (``"gs"``: the GS sets, one per mount)."""
    return tuple(path for n in names for path in (_gs_sets(p, out) if n == "gs" else (str(out / "data" / n),)))


def _run_settings(
    p: ReproducePreset, out: Path, model: str, data: str, stage: ObjnetStage | None, extra: dict
) -> tuple[dict, tuple[str, ...], tuple[str, ...]]:
    """A run's training options beside the preset's (``extra``: its VUNet, init), its data sets
    and its validation sets."""
    opts = dict(p.policy) if model != "vunet" else {}
    if model == "il":
        opts.pop("k_a", None)  # IL's loss is its own (MSE to the recorded motion)
    opts.update(extra)
    if p.lr_decay.get(model):
        opts["lr_decay"] = p.lr_decay[model]
    if stage:
        opts.update(lr=stage.lr, lr_decay=stage.lr_decay, vcr_curriculum=stage.vcr_curriculum)
        return opts, _sets(p, out, stage.data), _sets(p, out, (stage.val,))
    return opts, _sets(p, out, (data,)), (str(out / "data" / "gs_val"),) if data == "gs" else ()


def recipe_config(
    preset: str | ReproducePreset,
    out: str | Path,
    model: str,
    cell: str = "gs+",
    *,
    stage: str | None = None,
    run: str | Path | None = None,
    seed: int = 0,
    **overrides,
) -> TrainConfig:
    """The :class:`~exdof.train.TrainConfig` the train stage of the reproduction in ``out``
    gives ``model`` of ``cell`` (an ObjNet ``stage`` by name), with ``overrides`` (flat
    :func:`~exdof.train.configs.resolve` names, e.g. ``grad_clip=1.0``) on top.

    Its data, validation sets, VUNet and init are those of ``out`` (``out/data/...``,
    ``out/runs/...``); it is written to ``run`` (default the stage's own ``out/runs/<name>``).
    So the recipe trains again beside the reproduction's runs, with another ``seed`` or one
    lever changed: ``train(recipe_config("cpu", DIR, "envnet", run="e_s1", seed=1))``.
    """
    from exdof.eval.methods import slug
    from exdof.train.configs import resolve

    p = REPRODUCE_PRESETS[preset] if isinstance(preset, str) else preset
    kinds = {c: (data, mode) for c, data, mode in CELLS}
    if cell not in kinds:
        raise ConfigError(f"cell must be one of {sorted(kinds)}, got {cell!r}")
    if model not in MODELS:
        raise ConfigError(f"model must be one of {list(MODELS)}, got {model!r}")
    if model == "objnet" and cell != "gs+":
        raise ConfigError(f"ObjNet trains on the gs+ cell only, got {cell!r}")
    stages = {st.name: st for st in p.objnet_stages}
    if stage is not None and (model != "objnet" or stage not in stages):
        raise ConfigError(f"stage must be one of ObjNet's {sorted(stages)} (model objnet), got {stage!r} ({model})")
    data, mode = kinds[cell]
    r, base = Path(out) / "runs", slug(cell)
    extra = {"vunet": str(r / f"vunet_{base}")} if model in ("envnet", "objnet") else {}
    if model == "objnet":  # from the cell's EnvNet, then each stage from the one before
        chain = [f"envnet_{base}", f"objnet_{base}", *stages]
        extra["init"] = str(r / chain[chain.index(stage or f"objnet_{base}") - 1])
    st = stages.get(stage) if stage else None
    opts, data_paths, val_paths = _run_settings(p, Path(out), model, data, st, extra)
    return resolve(
        model,
        p.train_preset,
        data=data_paths,
        val_data=val_paths,
        out=str(run if run is not None else r / (stage or f"{model}_{base}")),
        mode=mode,
        steps=st.steps if st else p.steps[model],
        seed=seed,
        **{**opts, **overrides},
    )


def _check_trained_as(run: Path, cfg: TrainConfig) -> None:
    """Refuse a finished ``run`` that the preset would train otherwise (``cfg``, its
    :func:`recipe_config`): on other data sets, from another run or through another VUNet (by
    folder name, so that a run restored from a bundle made elsewhere passes), or with another lr
    or decay. The train stage skips a finished run, so without this a changed recipe would keep
    the old weights."""
    from exdof.train.configs import run_config

    was = run_config(run)

    def name(path: str | None) -> str | None:
        return path and Path(path).name

    said = {
        "data": ([name(x) for x in was.data], [name(x) for x in cfg.data]),
        "init": (name(was.init), name(cfg.init)),
        "vunet": (name(was.vunet), name(cfg.vunet)),
        "lr": (was.optim.lr, cfg.optim.lr),
        "lr_decay": (was.optim.lr_decay, cfg.optim.lr_decay),
    }
    differ = [f"{k} {then} (the preset: {now})" for k, (then, now) in said.items() if then != now]
    if differ:
        raise EvalError(
            f"runs/{run.name} is trained, but not as the preset trains it: {'; '.join(differ)}. Remove runs/{run.name} "
            "(and its copy in the bundle) to train it again, or give the new recipe's run a name of its own"
        )


def planned_runs(p: ReproducePreset, cells: tuple[str, ...]) -> list[tuple[str, str, ObjnetStage | None]]:
    """The train stage's runs ``(model, cell, ObjNet stage)``, in the order they train one
    after the other (and are started in side by side: the longest chain first)."""
    # gs+ first: its VUNet, EnvNet and ObjNet are the ones `exdof demo` ships (and the longest
    # chain of runs); then arm, the in-domain reference that tells a transfer gap (GS -> arm)
    # from a model that cannot do the task.
    order = {"gs+": 0, "arm": 1}
    runs: list[tuple[str, str, ObjnetStage | None]] = []
    for cell, _, _ in sorted(CELLS, key=lambda c: order.get(c[0], 2)):
        if cell not in cells:
            continue
        runs += [("vunet", cell, None), ("envnet", cell, None)]  # EnvNet through the cell's VUNet
        if cell == "gs+":  # ObjNet starts from the cell's EnvNet (same network, RoI loss), then
            # learns the object's motion (carried objects), each stage from the one before
            runs += [("objnet", cell, None), *(("objnet", cell, st) for st in p.objnet_stages)]
        runs.append(("il", cell, None))
    return runs


def run_inputs(cfg: TrainConfig) -> tuple[str, ...]:
    """The runs a run trains from (paths): its VUNet and the run it starts from, where it has them."""
    return tuple(d for d in (cfg.vunet, cfg.init) if d is not None)


def _train(
    p: ReproducePreset,
    out: Path,
    seed: int,
    device: str | None,
    cells: tuple[str, ...],
    models: tuple[str, ...],
    saved: Callable[[], object],
    parallel: int = 1,
) -> dict:
    """The train stage: every run of ``cells`` and ``models`` that is not trained yet, one after
    the other in this process (``parallel`` 1), or up to ``parallel`` at once in processes of
    their own (:mod:`exdof.reproduce.schedule`; logs in ``DIR/logs/train_<run>.log``)."""
    made: dict[str, str] = {}
    todo: list[TrainConfig] = []
    for model, cell, stage in planned_runs(p, cells):
        cfg = recipe_config(p, out, model, cell, stage=stage and stage.name, seed=seed)
        path = Path(cfg.out)
        step = finished_step(path)
        if step is not None and step >= cfg.optim.steps:
            _check_trained_as(path, cfg)
            print(f"exdof reproduce: {path.name} is trained ({cfg.optim.steps} steps), skipped", flush=True)
            made[path.name] = str(path)  # (restored from a bundle, or finished before: needs no data)
        elif model in models:
            todo.append(cfg)
    names = {Path(c.out).name for c in todo}
    for cfg in todo:  # before anything trains: what each run needs is trained or trains here
        name = Path(cfg.out).name
        for dep in run_inputs(cfg):
            if finished_step(dep) is None and Path(dep).name not in names:
                raise EvalError(f"{name} trains from {Path(dep).name}, which is not trained: train it first")
        missing = [Path(x).name for x in (*cfg.data, *cfg.val_data) if not (Path(x) / "dataset.json").is_file()]
        if missing:
            raise EvalError(f"{name} trains on {missing}, which are not collected: run --stage data first")
        made[name] = cfg.out
    if parallel <= 1:
        from exdof.train.run import train

        for cfg in todo:
            train(cfg, device=device, progress=True)
            saved()
    else:
        _train_side_by_side(todo, out, device, parallel, saved)
    return made


def _train_side_by_side(
    todo: list[TrainConfig], out: Path, device: str | None, parallel: int, saved: Callable[[], object]
) -> None:
    """:func:`_train`'s runs in up to ``parallel`` processes (spawned: a fresh interpreter each,
    so no thread pool or open file is shared), each with its share of the cores."""
    import multiprocessing

    from exdof.reproduce.schedule import Job, run_graph, train_in_process, usable_cores

    by = {Path(c.out).name: c for c in todo}
    jobs = [Job(n, tuple(Path(d).name for d in run_inputs(c))) for n, c in by.items()]
    ctx = multiprocessing.get_context("spawn")

    def start(job: Job, threads: int):
        log = out / "logs" / f"train_{job.name}.log"
        args = (by[job.name].to_dict(), device, threads, str(log), os.getpid())
        # Not a daemon: a daemonic process may not start the loader's workers. run_graph
        # terminates it on a stop, and it ends by itself when this process is killed.
        proc = ctx.Process(target=train_in_process, args=args, name=f"exdof-train-{job.name}")
        proc.start()
        print(f"exdof reproduce: training {job.name} ({threads} thread(s)), log {log}", flush=True)
        return proc

    def finished(job: Job) -> None:
        print(f"exdof reproduce: {job.name} trained", flush=True)
        saved()

    def status(running: list[str]) -> None:
        print(f"exdof reproduce: training {', '.join(f'{n} at {_logged_step(by[n])}' for n in running)}", flush=True)

    run_graph(jobs, start, slots=parallel, cores=usable_cores(), finished=finished, status=status)


def _logged_step(cfg: TrainConfig) -> str:
    """``"step S/N"`` of a run from the last row of its ``metrics.csv`` (``"start"`` before one)."""
    try:
        with open(Path(cfg.out) / "metrics.csv", "rb") as f:
            f.seek(max(0, f.seek(0, 2) - 200))
            last = f.read().decode(errors="replace").strip().splitlines()[-1]
        return f"step {int(last.split(',')[0]):,}/{cfg.optim.steps:,}"
    except (OSError, ValueError, IndexError):
        return "start"


def _manifest(out: Path, p: ReproducePreset) -> Path:
    """``DIR/manifest.json``: the runs of each (controller, data) cell."""
    from exdof.eval.methods import slug

    r = out / "runs"
    doc: dict = {"envnet": {}, "il": {}, "ro": {}, "full": {}}
    for cell, _, _ in CELLS:
        s = slug(cell)
        doc["envnet"][cell] = {"vunet": str(r / f"vunet_{s}"), "envnet": str(r / f"envnet_{s}")}
        doc["il"][cell] = {"il": str(r / f"il_{s}")}
        doc["ro"][cell] = {"vunet": str(r / f"vunet_{s}")}
    doc["full"]["gs+"] = {
        "vunet": str(r / "vunet_gsplus"),  # for the refined variant
        "envnet": str(r / "envnet_gsplus"),
        "objnet": str(r / p.objnet),
    }
    doc["settings"] = _jsonable(p.controller)
    path = out / "manifest.json"
    path.write_text(json.dumps(doc, indent=1))
    return path


def _eval(
    p: ReproducePreset, out: Path, seed: int, saved: Callable[[], object], only: tuple[str, ...] = EVAL_JOBS
) -> dict:
    from exdof.eval.methods import load_manifest, resolve
    from exdof.eval.runner import EvalConfig, run_evaluation

    manifest = load_manifest(_manifest(out, p))
    cells = [c for c, _, _ in CELLS]
    made = {}
    jobs = (
        (
            "pose",
            "pose-reaching",
            [f"{m}:{c}" for m in ("envnet", "il") for c in cells]
            + ["envnet+refine:gs+", "envnet+single:gs+", "oracle", "still"],
        ),
        ("pose_ro", "pose-reaching", [f"ro:{c}" for c in cells]),
        ("object", "object-reaching", ["envnet:gs+", "full:gs+", "full+refine:gs+", "oracle", "still"]),
    )

    def given(method: str) -> bool:  # a variant runs only where the preset gives its settings
        name = method.partition(":")[0]
        return "+" not in name or name in p.controller

    jobs = tuple(
        (name, protocol, resolve([m for m in methods if given(m)], manifest))
        for name, protocol, methods in jobs
        if name in only
    )
    for name, _, specs in jobs:  # refuse before any trial runs, not when a worker loads a missing run
        missing = sorted({Path(r).name for s in specs for r in s.runs.values() if finished_step(r) is None})
        if missing:
            raise EvalError(
                f"the eval job {name!r} needs {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} "
                "not trained: run the train stage first (or leave the job out with --jobs)"
            )
    for name, protocol, specs in jobs:
        trials = {"pose": p.pose_trials, "pose_ro": p.ro_trials, "object": p.object_trials}[name]
        cfg = EvalConfig(
            protocol={"name": protocol},
            methods=specs,
            worlds=list(p.eval_worlds),
            trials=trials,
            seed=seed,
            steps=p.trial_steps,
            threads=None,  # the runner's plan; an evaluation started before keeps its threads
            record=1,
        )
        res = run_evaluation(cfg, out / "eval" / name, workers=p.workers)
        made[name] = {"path": str(out / "eval" / name), **{k: res[k] for k in ("rows", "ran", "skipped")}}
        saved()
    return made


def _report(out: Path) -> dict:
    import pyarrow.parquet as pq

    from exdof.eval.report import write_report
    from exdof.eval.runner import combine

    dirs = [out / "eval" / name for name in EVAL_JOBS]
    try:
        combined = combine(dirs, out / "eval" / "all")
    except EvalError:
        raise EvalError(f"no evaluation rows under {out / 'eval'}: run the eval stage first") from None
    path = write_report(combined, out / "report.md", preamble=summary_lines(out, STAGES))
    return {"report": str(path), "trials": pq.read_metadata(combined / "trials.parquet").num_rows}


@contextlib.contextmanager
def _terminated_as_exit():
    """While the block runs, SIGTERM (a session, a scheduler or ``kill`` ending the job) raises
    ``SystemExit(143)`` in the main thread, so the block's ``finally`` runs as on Ctrl-C: the
    bundle gets the finished work and the runs stopped mid-way. Only in the main thread (a
    signal handler can be set nowhere else); the previous handler is put back on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame) -> None:
        raise SystemExit(128 + signum)

    before = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


@contextlib.contextmanager
def _every(seconds: float | None, fn: Callable[[], object]):
    """Call ``fn`` every ``seconds`` (wall time) in a daemon thread while the block runs
    (``None``: never). A failing call warns and the block goes on; the thread is joined on exit."""
    if seconds is None:
        yield
        return
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(seconds):
            try:
                fn()
            except Exception as e:  # a full disk must not stop an evaluation job
                warnings.warn(f"exdof reproduce: the periodic bundle write failed: {e!r}", stacklevel=1)

    t = threading.Thread(target=loop, name="exdof-reproduce-bundle", daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join()


def _some(what: str, given: tuple[str, ...] | None, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """``given`` (default: all ``allowed``), refused where empty or naming one not allowed."""
    got = allowed if given is None else tuple(given)
    if not got or set(got) - set(allowed):
        raise ConfigError(f"{what} must be some of {allowed}, got {got}")
    return got


def reproduce(
    preset: str = "smoke",
    out: str | Path = "reproduce",
    stages: tuple[str, ...] = STAGES,
    seed: int = 0,
    device: str | None = None,
    cells: tuple[str, ...] | None = None,
    bundle: str | Path | None = None,
    models: tuple[str, ...] | None = None,
    jobs: tuple[str, ...] | None = None,
    parallel: int | None = None,
) -> dict:
    """Run the ``stages`` of a reproduction into ``out``; returns ``reproduce.json``'s content.

    ``cells``: train only these training-data cells (default: all of :data:`CELLS`), e.g. to
    spread the train stage over sessions or machines; the other stages are unaffected.
    ``models``: train only these of :data:`MODELS` (default: all); a policy needs its VUNet (and
    ObjNet its EnvNet) trained before.
    ``jobs``: run only these of the eval stage's :data:`EVAL_JOBS` (default: all), e.g. the jobs
    whose runs are trained while another cell still trains; each job needs all of its runs.
    ``parallel``: training runs at once (default: the preset's ``train_parallel``); a run then
    trains in a process of its own, its output in ``DIR/logs/train_<run>.log``.
    ``bundle``: a folder that carries the finished work across machines (:mod:`exdof.reproduce.bundle`):
    restored into ``out`` first (also the runs a session stopped mid-way, which then resume),
    written after each run and evaluation job, every :data:`PACK_EVERY_S` while the train or
    eval stage runs (a run stopped mid-way as its last checkpoint), and at the end."""
    if preset not in REPRODUCE_PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; presets: {sorted(REPRODUCE_PRESETS)}")
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ConfigError(f"unknown stages {bad}; stages: {STAGES}")
    cells = _some("cells", cells, tuple(c for c, _, _ in CELLS))
    models = _some("models", models, MODELS)
    jobs = _some("jobs", jobs, EVAL_JOBS)
    p, out = REPRODUCE_PRESETS[preset], Path(out)
    parallel = p.train_parallel if parallel is None else parallel
    if parallel < 1:
        raise ConfigError(f"parallel must be >= 1, got {parallel}")
    out.mkdir(parents=True, exist_ok=True)
    if bundle is not None:
        got = restore(bundle, out)
        if got["runs"] or got["partial"] or got["eval"]:
            print(
                f"exdof reproduce: restored from {bundle}: runs {got['runs']}, runs to resume "
                f"{got['partial']}, evaluation rows {got['eval']}"
            )
    rec = _Record(out, preset, seed)

    lock = threading.Lock()  # the periodic write (a thread) and the main thread's writes

    def saved() -> None:  # after each training run and evaluation job, and every PACK_EVERY_S
        if bundle is not None:
            with lock:
                pack(out, bundle)

    with _terminated_as_exit():
        try:
            for stage in STAGES:
                if stage not in stages:
                    continue
                print(f"exdof reproduce: stage {stage} ({preset})", flush=True)
                if stage == "data":
                    rec.stage("data", lambda: _data(p, out, seed))
                elif stage == "train":
                    with _every(PACK_EVERY_S if bundle is not None else None, saved):
                        rec.stage("train", lambda: _train(p, out, seed, device, cells, models, saved, parallel))
                elif stage == "eval":
                    before = rec.doc["stages"].get("eval", {}).get("made", {})  # the jobs another run made
                    with _every(PACK_EVERY_S if bundle is not None else None, saved):
                        rec.stage("eval", lambda before=before: {**before, **_eval(p, out, seed, saved, jobs)})
                else:
                    rec.stage("report", lambda: _report(out))
        finally:  # also on an error, Ctrl-C or SIGTERM: what finished is kept
            saved()
    return rec.doc
