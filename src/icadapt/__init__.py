"""icadapt: in-context adaptation for imitation-learned robot policies.

The Python API is the names of ``__all__``: ``import icadapt`` imports none of their modules, and each
name imports its own the first time it is used (PEP 562), so that a notebook, or ``icadapt --help``,
loads torch and the simulators only when it needs them. The README's "Python API" section has an
example.
"""

__version__ = "0.1.0"  # the package's version: pyproject.toml reads it from here

import importlib
import sys
import types

# Each exported name and the module that defines it: exporting one more is one more line.
_EXPORTS = {
    # a task, and the action dynamics its env executes commands under
    "make_task": "icadapt.envs",
    "parse_dynamics": "icadapt.dynamics",
    "parse_sweep": "icadapt.dynamics",
    "DynamicsWrapper": "icadapt.envs.wrappers",
    # demonstrations
    "CollectConfig": "icadapt.config",
    "collect": "icadapt.data.collect",
    "read_episodes": "icadapt.data.episodes",
    # training, and a trained policy
    "TrainConfig": "icadapt.config",
    "train": "icadapt.train",
    "load_policy": "icadapt.checkpoint",
    # sweeps over dynamics, and reading their results
    "EvalConfig": "icadapt.config",
    "run_eval": "icadapt.sweep",
    "PolicySpec": "icadapt.evaluate",
    "SweepSpec": "icadapt.sweep",
    "LocalExecutor": "icadapt.sweep",
    "run_sweep": "icadapt.sweep",
    "load_cells": "icadapt.sweep",
    "SuccessRate": "icadapt.metrics",
    "wilson_interval": "icadapt.metrics",
    "red_from_counts": "icadapt.metrics",
    "format_red": "icadapt.metrics",
    "Curve": "icadapt.plots",
    "plot_success_curves": "icadapt.plots",
    "IcadaptError": "icadapt.errors",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'icadapt' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later uses find it without calling this
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


class _Package(types.ModuleType):
    def __setattr__(self, name: str, value: object) -> None:
        # The import system sets each submodule it loads on its package: `icadapt.train`, the module,
        # loaded by any import, must not hide `icadapt.train`, the function exported under its name.
        if name in _EXPORTS and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
