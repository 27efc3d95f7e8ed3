"""icadapt: in-context adaptation for imitation-learned robot policies.

The Python API is the names of ``__all__``: ``import icadapt`` imports none of their modules, and each
name imports its own the first time it is used (PEP 562), so that a notebook, or ``icadapt --help``,
loads torch and the simulators only when it needs them. The README's "Python API" section has an
example.
"""

__version__ = "0.1.0"  # the package's version: pyproject.toml reads it from here

import importlib

# Each exported name and the module that defines it: exporting one more is one more line. No name is also a
# submodule's (hence icadapt.training): importing a submodule sets it on the package, over the name.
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
    "train": "icadapt.training",
    "load_policy": "icadapt.checkpoint",
    "save_pretrained": "icadapt.pretrained",  # the Hugging Face model layout (docs/pretrained.md)
    "from_pretrained": "icadapt.pretrained",
    # sweeps over dynamics, and reading their results
    "EvalConfig": "icadapt.config",
    "run_eval": "icadapt.sweep",
    "PolicySpec": "icadapt.policies",
    "ExplicitOptions": "icadapt.policies",  # PolicySpec(..., adapter="explicit", options=ExplicitOptions(...))
    "SweepSpec": "icadapt.sweep",
    "LocalExecutor": "icadapt.executors",
    "run_sweep": "icadapt.sweep",
    "load_cells": "icadapt.results",
    "sweep_policy": "icadapt.anypolicy",  # any object with reset() and select_action(obs)
    "SuccessRate": "icadapt.metrics",
    "wilson_interval": "icadapt.metrics",
    "red_from_counts": "icadapt.red",
    "format_red": "icadapt.red",
    "Curve": "icadapt.plots",
    "plot_success_curves": "icadapt.plots",
    "LearningCurve": "icadapt.plots",
    "plot_learning_curves": "icadapt.plots",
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
