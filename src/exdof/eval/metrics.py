"""The trial metrics of the paper's evaluation (Sec. V-D1), in one place.

- ``e_p``: the distance between the camera and the target pose, m; ``e_r``: the angle of the
  relative rotation, rad (both from the simulator's true camera poses:
  :func:`exdof.control.episode.pose_errors`);
- a trial's error is taken at the step where the composed error ``e_p + 0.1 e_r`` is smallest
  (:func:`exdof.control.episode.best_step`);
- success: that ``e_p`` under :data:`SUCCESS_E_P` (5 cm): :func:`trial_success` of an episode's
  summary. :func:`final_success` judges the last step instead (``exdof demo``'s verdict: where
  the arm ended, as the video shows it).
"""

from __future__ import annotations

from exdof.control.episode import COMPOSED_WEIGHT, best_step, composed_error, pose_errors

__all__ = [
    "COMPOSED_WEIGHT",
    "SUCCESS_E_P",
    "best_step",
    "composed_error",
    "final_success",
    "is_success",
    "pose_errors",
    "trial_success",
]

#: Success: the trial's (min-composed-error) position error under 5 cm, m.
SUCCESS_E_P = 0.05


def is_success(e_p: float) -> bool:
    """Whether a position error ``e_p`` (m) is a success: under :data:`SUCCESS_E_P`."""
    return bool(e_p < SUCCESS_E_P)


def trial_success(summary: dict) -> bool:
    """The paper's success of an episode (:attr:`exdof.control.episode.Episode.summary`): its
    ``e_p`` at the best step (the smallest composed error) under :data:`SUCCESS_E_P`."""
    return is_success(summary["best_e_p"])


def final_success(summary: dict) -> bool:
    """Whether an episode ended within :data:`SUCCESS_E_P` of the target: its ``e_p`` at the
    last step (``exdof demo``'s verdict on where the arm ended)."""
    return is_success(summary["final_e_p"])
