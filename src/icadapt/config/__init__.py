"""Every command's config: the frozen dataclasses `icadapt.cli` turns into flags and the Python API takes.

They live apart from the code that runs them, and this package imports nothing heavier than numpy (no
torch, no simulator, no matplotlib), so that ``icadapt --help`` and ``icadapt COMMAND --help`` build
every parser in well under a second, and a notebook can write a config before anything loads
(`benchmarks/bench_cli.py` times it; `tests/test_cli.py` checks that torch stays unimported).
Each command's module imports its config from here (``from icadapt.training import TrainConfig`` works). The
package holds one module per group of commands: `.data` (collect, import-libero, export-lerobot,
export-pretrained), `.train`, `.evaluate` (eval, probe) and `.reproduction` (report, reproduce, demo); every
public name is here.
"""


from icadapt.config.data import (
    MAX_COLLECT_EPISODES,
    MAX_SHARD_SIZE,
    WEIGHTS,
    CollectConfig,
    ExportConfig,
    ExportPretrainedConfig,
    ImportConfig,
)
from icadapt.config.evaluate import LANES_HELP, MAX_EPISODES, EvalConfig, ProbeConfig, probe_dim
from icadapt.config.reproduction import PROFILES, DemoConfig, DemoProfile, ReportConfig, ReproduceConfig
from icadapt.config.train import MODEL_HELP, MODEL_RESERVED, TRANSITIONS_N_ACT, TrainConfig

__all__ = [
    "LANES_HELP",
    "MAX_COLLECT_EPISODES",
    "MAX_EPISODES",
    "MAX_SHARD_SIZE",
    "MODEL_HELP",
    "MODEL_RESERVED",
    "PROFILES",
    "TRANSITIONS_N_ACT",
    "WEIGHTS",
    "CollectConfig",
    "DemoConfig",
    "DemoProfile",
    "EvalConfig",
    "ExportConfig",
    "ExportPretrainedConfig",
    "ImportConfig",
    "ProbeConfig",
    "ReportConfig",
    "ReproduceConfig",
    "TrainConfig",
    "probe_dim",
]
