"""The exceptions exdof raises.

Every error exdof raises on purpose derives from :class:`ExdofError`, so callers can catch
the library's errors in one place. Each subclass also derives from the builtin exception a
Python user would expect (``ValueError`` for bad input), so ``except ValueError`` works too.
This module is the leaf of the package: it imports nothing of exdof.
"""

from __future__ import annotations

__all__ = ["ConfigError", "ExdofError", "ImageFileError", "LensModelError", "RotationError", "ShapeError"]


class ExdofError(Exception):
    """Base class of every error exdof raises on purpose."""


class ConfigError(ExdofError, ValueError):
    """A configuration field holds a value it cannot take; the message names the field and value."""


class ShapeError(ExdofError, ValueError):
    """A tensor or image has the wrong shape, dtype or layout."""


class RotationError(ExdofError, ValueError):
    """A matrix that should be a rotation (orthonormal, det +1) is not one."""


class LensModelError(ExdofError, ValueError):
    """A lens model is invalid: bad parameters, not monotonic, or a fov it cannot cover."""


class ImageFileError(ExdofError, OSError):
    """An image file cannot be read or written."""
