"""icadapt: in-context adaptation for imitation-learned robot policies."""

__version__ = "0.1.0"  # the package's version: pyproject.toml reads it from here
