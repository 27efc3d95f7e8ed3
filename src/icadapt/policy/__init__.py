"""The history-conditioned transformer diffusion policy.

Its names load on first use (PEP 562), so that `icadapt.policy.config`, which the command configs read,
comes without the network and diffusers.
"""

import importlib

_EXPORTS = {
    "PRESETS": "icadapt.policy.config",
    "PolicyConfig": "icadapt.policy.config",
    "Normalizer": "icadapt.policy.normalizer",
    "DiffusionPolicy": "icadapt.policy.policy",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
