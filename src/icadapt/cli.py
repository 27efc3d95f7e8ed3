"""The `icadapt` command line, generated from each command's config dataclass.

Every field of a command's frozen config dataclass becomes a flag
(``--field-name``; booleans get ``--x/--no-x``; ``metadata={"positional": True}``
makes a positional argument) with the field's ``metadata["help"]``; a mapping field with
``metadata={"nested": (cls, helps, default)}`` becomes one ``--field.key`` flag per key of ``helps``,
typed by ``cls``'s field of that name (``icadapt train --model.width 256``).

One error boundary: an `icadapt.errors.IcadaptError`, or an OS error met on a user's file, is printed
as one line naming the flag, file or key and exits with status 2; any other exception is a bug in
icadapt, printed with its traceback, and exits with status 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import traceback
import types
import typing
from typing import Any, Callable, Sequence

from icadapt.errors import IcadaptError

Command = tuple[type, Callable[[Any], Any], str]


def _base_type(annotation: Any) -> Any:
    """``int | None`` -> ``int``; other annotations unchanged."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def add_config_arguments(parser: argparse.ArgumentParser, config_cls: type) -> None:
    """Add one argument per field of ``config_cls``."""
    hints = typing.get_type_hints(config_cls)
    for f in dataclasses.fields(config_cls):
        kind = _base_type(hints[f.name])
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else None
        help_text = f.metadata.get("help", "")
        if has_default and kind is not bool:
            help_text += f" (default: {default})"
        help_text = help_text.replace("%", "%%")  # argparse %-formats help: "95%" must not read as a placeholder
        if "nested" in f.metadata:
            _add_nested_arguments(parser, f.name, *f.metadata["nested"])
            continue
        if f.metadata.get("positional"):
            parser.add_argument(f.name, type=kind, help=help_text, metavar=f.name.upper())
            continue
        flag = "--" + f.name.replace("_", "-")
        if kind is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        elif typing.get_origin(kind) is tuple:
            item = typing.get_args(kind)[0]
            parser.add_argument(flag, dest=f.name, type=item, nargs="+", default=default, required=not has_default, help=help_text)
        else:
            parser.add_argument(flag, dest=f.name, type=kind, default=default, required=not has_default, help=help_text)


def _add_nested_arguments(parser: argparse.ArgumentParser, name: str, cls: type, helps: dict[str, str],
                          default: str) -> None:
    """``--name.key`` for each field ``key`` of ``cls`` in ``helps``, unset (``default`` says what then
    applies): the field is a mapping of the values given, as lerobot's ``--policy.n_obs_steps``."""
    hints = typing.get_type_hints(cls)
    for key, text in helps.items():
        kind, flag, dest = _base_type(hints[key]), f"--{name}.{key.replace('_', '-')}", f"{name}.{key}"
        text = f"{text} (default: {default})".replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            parser.add_argument(flag, dest=dest, type=kind, default=None, help=text, metavar=key.upper())


def _nested_values(args: argparse.Namespace, name: str) -> dict[str, Any]:
    prefix = f"{name}."
    return {k[len(prefix):]: v for k, v in vars(args).items() if k.startswith(prefix) and v is not None}


def config_from_args(config_cls: type, args: argparse.Namespace) -> Any:
    values = {f.name: _nested_values(args, f.name) if "nested" in f.metadata else getattr(args, f.name)
              for f in dataclasses.fields(config_cls)}
    for f in dataclasses.fields(config_cls):
        if isinstance(values[f.name], list):
            values[f.name] = tuple(values[f.name])
    return config_cls(**values)


def _collect(cfg: Any) -> None:
    from icadapt.data.collect import collect

    print(collect(cfg))


def _eval(cfg: Any) -> None:
    from icadapt.sweep import run_eval

    run_eval(cfg)


def _train(cfg: Any) -> None:
    from icadapt.training import train

    print(f"run directory: {train(cfg)}")


def _probe(cfg: Any) -> None:
    from icadapt.probe import run_probe

    print(run_probe(cfg).summary())


def _demo(cfg: Any) -> None:
    from icadapt.demo import run_demo

    run_demo(cfg)


def _import_libero(cfg: Any) -> None:
    from icadapt.data.libero_import import run_import

    print(run_import(cfg))


def _export_lerobot(cfg: Any) -> None:
    from icadapt.data.lerobot import run_export

    print(run_export(cfg))


def _export_pretrained(cfg: Any) -> None:
    from icadapt.pretrained import run_export

    print(f"pretrained policy: {run_export(cfg)}")


def _reproduce(cfg: Any) -> None:
    from icadapt.reproduce import run_reproduce

    print(f"report: {run_reproduce(cfg)}")


def _report(cfg: Any) -> None:
    from icadapt.report import write_report

    print(f"report: {write_report(cfg)}")


def _commands() -> dict[str, Command]:
    # The configs only: a command's own module (torch, simulators) is imported when that command runs.
    from icadapt.config import (
        CollectConfig,
        DemoConfig,
        EvalConfig,
        ExportConfig,
        ExportPretrainedConfig,
        ImportConfig,
        ProbeConfig,
        ReportConfig,
        ReproduceConfig,
        TrainConfig,
    )

    return {
        "collect": (CollectConfig, _collect, "roll out a task's scripted expert, or a run it labels (DAgger), into an HDF5 episode file"),
        "train": (TrainConfig, _train, "train a history-conditioned diffusion policy under randomized dynamics"),
        "eval": (EvalConfig, _eval, "sweep a policy over action dynamics: success with 95% CIs, RED, plot"),
        "demo": (DemoConfig, _demo, "collect, train an in-context and a reactive policy, sweep both, write a report"),
        "import-libero": (ImportConfig, _import_libero, "import official LIBERO demos with OpenVLA's processing"),
        "export-lerobot": (ExportConfig, _export_lerobot, "write an episode file as a LeRobotDataset v3.0 directory "
                           "(parquet frames, PNG images), which train --data also reads"),
        "export-pretrained": (ExportPretrainedConfig, _export_pretrained, "write a training run as a Hugging Face "
                              "model directory (config.json, safetensors, model card), which --policy also reads"),
        "reproduce": (ReproduceConfig, _reproduce, "run one of the paper's studies (a shipped recipe, or a TOML file) end to end: "
                      "collect, train, sweep, report; reruns resume"),
        "report": (ReportConfig, _report, "one markdown report (plot, tables with CIs, RED, probes) over a directory of sweeps"),
        "probe": (ProbeConfig, _probe, "self-delusion diagnostic: eps read-out teacher-forced vs closed loop"),
    }


def build_parser(commands: dict[str, Command]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="icadapt", description="In-context adaptation for imitation-learned robot policies.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (config_cls, _, help_text) in commands.items():
        add_config_arguments(sub.add_parser(name, help=help_text.replace("%", "%%"), description=help_text), config_cls)
    return parser


def _user_message(err: BaseException, config_cls: type) -> str:
    """The error's message, with ``TrainConfig.steps`` (how a config names its field) read as ``--steps``."""
    return re.sub(rf"\b{config_cls.__name__}\.(\w+)", lambda m: "--" + m.group(1).replace("_", "-"), str(err))


def main(argv: Sequence[str] | None = None) -> int:
    commands = _commands()
    parser = build_parser(commands)
    args = parser.parse_args(argv)
    config_cls, run, _ = commands[args.command]
    try:
        cfg = config_from_args(config_cls, args)
        run(cfg)
    except (IcadaptError, OSError) as err:
        print(f"icadapt {args.command}: error: {_user_message(err, config_cls)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"icadapt {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        print(f"icadapt {args.command}: internal error: this is a bug in icadapt, not a problem with your input; "
              "please report it with the command line and the traceback above", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
