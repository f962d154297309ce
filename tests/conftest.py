"""Test-session set-up shared by all tests.

``exdof.sim`` is imported first so that it chooses MuJoCo's headless OpenGL backend
(``MUJOCO_GL``) before any test module imports ``mujoco`` itself (MuJoCo reads the variable once,
at import).
"""

import exdof.sim  # noqa: F401
