"""The exceptions exdof raises.

Every error exdof raises on purpose is an instance of a subclass of :class:`ExdofError`, so
callers (the ``exdof`` command first) catch the library's errors in one place. Each subclass
also derives from the builtin exception a Python user would expect (``ValueError`` for bad
input), so ``except ValueError`` keeps working. The message names the bad input (the
setting, file, episode, world or run), what was expected, and where it helps, what to do.
This module is the leaf of the package: it imports nothing of exdof.

Which error for what (class, builtin base: raised for); take the first that fits:

- :class:`ShapeError`, ``ValueError``: a tensor, array or image of the wrong shape, dtype or
  layout (a pose that is not ``4x4``, joints that are not 6 angles, a frame of the wrong
  aspect ratio).
- :class:`RotationError`, ``ValueError``: a matrix or angles that should be a rotation and are
  not (not orthonormal, a reflection, not finite).
- :class:`LensModelError`, ``ValueError``: a camera or lens model that cannot work (bad lens
  parameters, a fov out of range, a raw-frame layout whose circles leave the frame).
- :class:`ConfigError`, ``ValueError``: a setting with a bad value or an unknown name (a config
  field, a function's option, a preset, protocol, stage, mode or kind, a CLI flag).
- :class:`UnknownKeyError`, ``ValueError`` and ``KeyError``: a :class:`ConfigError` naming a
  key that a table does not have (a column to group trials by).
- :class:`DatasetError`, ``ValueError``: a dataset on disk, or an importer's source, that is
  malformed, corrupt or incomplete.
- :class:`CheckpointError`, ``ValueError``: a run folder, checkpoint or shipped weights that are
  missing, incomplete or of another model.
- :class:`WorldError`, ``ValueError``: a simulated world that is unknown or lacks what is asked
  of it (an arm, a desk, free floor).
- :class:`RobotError`, ``ValueError``: a robot asked what it cannot do (joints outside the
  limits or in collision, a trajectory that leaves the limits or starts elsewhere).
- :class:`SafetyViolation`, a :class:`RobotError`: a motion a real arm's safety limits refuse
  before any command leaves (joint limits, speed or acceleration caps, the workspace box, a
  keep-out plane, self-collision); ``reason`` names which, ``index`` the first offending command.
- :class:`RobotStopped`, ``RuntimeError``: a real arm that stopped or was lost while in use
  (protective or emergency stop, a safety fault, the watchdog, a lost connection, Ctrl-C);
  ``reason`` names which. An episode ends with it.
- :class:`CameraError`, ``OSError``: a camera or video source that cannot be opened or read, or
  whose frames do not match its camera file.
- :class:`ControllerError`, ``ValueError``: a controller that cannot be built or used as asked
  (missing runs, mismatched models, images).
- :class:`EvalError`, ``ValueError``: an evaluation, report or reproduction that cannot go on
  with what it was given (no trials, rows of another preset, runs not trained yet).
- :class:`MissingFileError`, ``FileNotFoundError``: a file exdof reads that is not there
  (trials, a manifest); the message names the command that writes it.
- :class:`ImageFileError`, ``OSError``: an image or video file that cannot be read or written.
- :class:`RenderError`, ``RuntimeError``: no headless OpenGL context for the renderer.
- :class:`TrainError`, ``RuntimeError``: a training run that cannot start or resume (wrong
  data, a run made with another config).

A programming error (a wrong type passed, a broken internal invariant) stays a builtin
``TypeError`` or ``AssertionError``, so that it keeps its traceback.
"""

from __future__ import annotations

__all__ = [
    "CameraError",
    "CheckpointError",
    "ConfigError",
    "ControllerError",
    "DatasetError",
    "EvalError",
    "ExdofError",
    "ImageFileError",
    "LensModelError",
    "MissingFileError",
    "RenderError",
    "RobotError",
    "RobotStopped",
    "RotationError",
    "SafetyViolation",
    "ShapeError",
    "TrainError",
    "UnknownKeyError",
    "WorldError",
]


class ExdofError(Exception):
    """Base class of every error exdof raises on purpose; raise a subclass, never this one."""


class ShapeError(ExdofError, ValueError):
    """A tensor, array or image has the wrong shape, dtype or layout."""


class RotationError(ExdofError, ValueError):
    """A matrix that should be a rotation (orthonormal, det +1) is not one."""


class LensModelError(ExdofError, ValueError):
    """A camera or lens model is invalid: bad parameters, not monotonic, or a fov it cannot cover."""


class ConfigError(ExdofError, ValueError):
    """A setting has a bad value or an unknown name (config field, option, preset, protocol, flag)."""


class UnknownKeyError(ConfigError, KeyError):
    """A key the table does not have (a column to group by); also a ``KeyError``."""

    # KeyError's own __str__ quotes the message; keep the plain text of every exdof error.
    __str__ = BaseException.__str__


class DatasetError(ExdofError, ValueError):
    """A dataset is malformed, corrupt or incomplete; the message names the file and episode."""


class CheckpointError(ExdofError, ValueError):
    """A checkpoint is missing, incomplete, or of another model than expected."""


class WorldError(ExdofError, ValueError):
    """A simulated world is unknown or lacks what is asked of it (an arm, a desk, free floor)."""


class RobotError(ExdofError, ValueError):
    """A robot is asked what it cannot do: joints outside the limits or in collision, a bad trajectory."""


class SafetyViolation(RobotError):
    """A motion the safety limits refuse; nothing was sent. ``reason``: which limit (one of
    :data:`exdof.hardware.safety.VIOLATIONS`); ``index``: the first offending command (or None)."""

    def __init__(self, message: str, reason: str, index: int | None = None) -> None:
        super().__init__(message)
        self.reason, self.index = reason, index


class RobotStopped(ExdofError, RuntimeError):
    """A real arm stopped, or was lost, while in use. ``reason``: ``protective stop``,
    ``emergency stop``, ``safeguard stop``, ``safety fault``, ``watchdog``, ``connection lost``,
    ``interrupted`` (Ctrl-C) or ``not ready``."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class CameraError(ExdofError, OSError):
    """A camera or video source cannot be opened or read, or its frames do not match its camera file."""


class ControllerError(ExdofError, ValueError):
    """A controller cannot be built or used as asked (missing runs, mismatched models, images)."""


class EvalError(ExdofError, ValueError):
    """An evaluation, report or reproduction cannot go on with what it was given."""


class MissingFileError(ExdofError, FileNotFoundError):
    """A file exdof reads is not there; the message names the command that writes it."""


class ImageFileError(ExdofError, OSError):
    """An image file cannot be read or written."""


class RenderError(ExdofError, RuntimeError):
    """No headless OpenGL context could be made."""


class TrainError(ExdofError, RuntimeError):
    """A run cannot start or resume (wrong data, a run made with another config, ...)."""
