"""One-command reproduction of the paper's experiments: ``exdof reproduce --preset P --out DIR``.

- :mod:`exdof.reproduce.pipeline`: the presets and the stages (data, train, eval, report), each
  resumable and recorded in ``DIR/reproduce.json``; :func:`reproduce` runs them.
- :mod:`exdof.reproduce.summary`: the reproduction's part of ``DIR/report.md`` (stage times,
  data, training metrics and curves).
- :mod:`exdof.reproduce.bundle`: the finished work as a small folder that carries a
  reproduction across machines (``--bundle``).
"""

from exdof.reproduce.pipeline import (
    CELLS,
    EVAL_JOBS,
    MODELS,
    PACK_EVERY_S,
    REPRODUCE_PRESETS,
    STAGES,
    CarriedSet,
    ObjnetStage,
    ReproducePreset,
    reproduce,
)

__all__ = [
    "CELLS",
    "EVAL_JOBS",
    "MODELS",
    "PACK_EVERY_S",
    "REPRODUCE_PRESETS",
    "STAGES",
    "CarriedSet",
    "ObjnetStage",
    "ReproducePreset",
    "reproduce",
]
