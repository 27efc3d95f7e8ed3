"""Where a trained policy runs: the ``--device`` of ``icadapt eval``, ``probe`` and ``reproduce``.

Only the policy moves: the simulators stay on the CPU, their observations reach the policy as numpy
arrays and `DiffusionPolicy.select_action` moves them to its own device (and its commands back).
The device is how a command runs, not what it computes, so it is never part of what identifies a
sweep (``sweep.json``) or a reproduction: either resumes on another device. (The samplers draw each
episode's noise on the CPU, `DiffusionPolicy.seed_episode`, so the noise is the same on any device;
the arithmetic of the network is not bit-for-bit the same on a GPU as on a CPU.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from icadapt.errors import InputError

if TYPE_CHECKING:
    import torch

AUTO = "auto"
DEVICE_HELP = ("where the policy runs: auto (CUDA when it is available, else the CPU), cpu, cuda or cuda:N; "
               "the environments stay on the CPU")


def resolve_device(name: str, flag: str = "--device") -> torch.device:
    """The torch device ``name`` means here (``auto``: CUDA when available, else the CPU); an
    `InputError` naming ``flag`` for a name torch does not know, a kind other than cpu or cuda, or a
    CUDA device this machine does not have."""
    import torch  # here, not at the top: the command configs check --device, and --help must not load torch

    if not isinstance(name, str) or not name:
        raise InputError(f"{flag} must be auto, cpu, cuda or cuda:N, got {name!r}")
    if name == AUTO:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise InputError(f"{flag} must be auto, cpu, cuda or cuda:N, got {name!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise InputError(f"{flag} must be auto, cpu, cuda or cuda:N, got {name!r}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"{flag} {name}: CUDA is not available on this machine (torch {torch.__version__}, "
                             f"built for CUDA {torch.version.cuda}); pass --device cpu, or auto")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise InputError(f"{flag} {name}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return device
