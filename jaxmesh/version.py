"""The jaxmesh version (one place; the package, file headers and records read it)."""

__version__ = "0.1.0"
