"""icadapt: in-context adaptation for imitation-learned robot policies."""

__version__ = "0.1.0"
