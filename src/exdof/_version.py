"""The package version, in a leaf module so that anything inside exdof can read it without
importing the root package (whose ``__init__`` imports most of exdof)."""

__all__ = ["__version__"]

__version__ = "0.1.0"
