"""The trial metrics of the paper's evaluation (Sec. V-D1), in one place.

- ``e_p``: the distance between the camera and the target pose, m; ``e_r``: the angle of the
  relative rotation, rad (both from the simulator's true camera poses:
  :func:`exdof.control.episode.pose_errors`);
- a trial's error is taken at the step where the composed error ``e_p + 0.1 e_r`` is smallest
  (:func:`exdof.control.episode.best_step`);
- success: that ``e_p`` under :data:`SUCCESS_E_P` (5 cm).
"""

from __future__ import annotations

from exdof.control.episode import COMPOSED_WEIGHT, best_step, composed_error, pose_errors

__all__ = ["COMPOSED_WEIGHT", "SUCCESS_E_P", "best_step", "composed_error", "pose_errors"]

#: Success: the trial's (min-composed-error) position error under 5 cm, m.
SUCCESS_E_P = 0.05
