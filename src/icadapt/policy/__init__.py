"""The history-conditioned transformer diffusion policy."""

from icadapt.policy.config import PRESETS, PolicyConfig
from icadapt.policy.normalizer import Normalizer
from icadapt.policy.policy import DiffusionPolicy

__all__ = ["PRESETS", "DiffusionPolicy", "Normalizer", "PolicyConfig"]
