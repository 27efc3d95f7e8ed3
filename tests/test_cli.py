"""The one CLI, generated from the config dataclasses: every command documents itself and refuses bad flags."""

import json
import subprocess
import sys

import pytest

from icadapt.cli import _commands, main

# What a command's own module pulls in; the parsers are built from the configs alone (benchmarks/bench_cli.py times it).
HEAVY = ("torch", "diffusers", "accelerate", "gymnasium", "metaworld", "mujoco", "ray", "matplotlib", "h5py")


def test_the_cli_and_every_command_print_their_help(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    listing = capsys.readouterr().out
    assert "success with 95% CIs" in " ".join(listing.split())  # a literal percent sign, wherever argparse wraps
    for name in _commands():
        assert name in listing
        with pytest.raises(SystemExit) as done:
            main([name, "--help"])
        assert done.value.code == 0
        assert f"usage: icadapt {name}" in capsys.readouterr().out


def test_building_every_commands_parser_imports_no_heavy_package():
    # A fresh interpreter: this one has imported torch long ago.
    code = ("import sys, json; from icadapt.cli import _commands, build_parser; build_parser(_commands()); "
            "print(json.dumps(sorted(m for m in sys.modules if m.partition('.')[0] in %r or m.startswith('icadapt.'))))"
            % (HEAVY,))
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout)
    assert [m for m in loaded if not m.startswith("icadapt.")] == []
    # The commands' own modules stay unimported too: only the configs and what they check with.
    assert set(loaded) <= {"icadapt.cli", "icadapt.config", "icadapt.config.data", "icadapt.config.train",
                           "icadapt.config.evaluate", "icadapt.config.reproduction", "icadapt.device", "icadapt.errors",
                           "icadapt.fields",
                           "icadapt.policy", "icadapt.policy.config", "icadapt.dynamics", "icadapt.dynamics.base",
                           "icadapt.dynamics.constant", "icadapt.dynamics.timevarying", "icadapt.dynamics.composite",
                           "icadapt.dynamics.grammar"}, loaded


def test_an_unknown_flag_exits_2_naming_it(capsys):
    with pytest.raises(SystemExit) as done:
        main(["report", "results", "--no-such-flag"])
    assert done.value.code == 2 and "--no-such-flag" in capsys.readouterr().err


def test_an_error_icadapt_raises_on_purpose_is_one_line_and_a_bug_is_a_traceback(monkeypatch, capsys):
    import icadapt.report
    from icadapt.errors import InputError

    def refuse(cfg):
        raise InputError("results/sweep.json: key 'policy' must be a JSON dict")

    monkeypatch.setattr(icadapt.report, "write_report", refuse)
    assert main(["report", "results"]) == 2
    assert capsys.readouterr().err == "icadapt report: error: results/sweep.json: key 'policy' must be a JSON dict\n"

    def bug(cfg):
        return {}["missing"]

    monkeypatch.setattr(icadapt.report, "write_report", bug)
    assert main(["report", "results"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError: 'missing'" in err and "this is a bug in icadapt" in err


def test_model_flags_set_the_presets_shape_fields_and_only_those():
    from icadapt.cli import build_parser, config_from_args
    from icadapt.config import MODEL_HELP, TrainConfig

    parser = build_parser(_commands())
    args = parser.parse_args(["train", "--data", "d.hdf5", "--model.width", "256", "--model.num-inference-steps", "4",
                              "--no-model.causal"])
    assert config_from_args(TrainConfig, args).model == {"width": 256, "num_inference_steps": 4, "causal": False}
    assert config_from_args(TrainConfig, parser.parse_args(["train", "--data", "d.hdf5"])).model == {}
    flags = {a.option_strings[0] for a in parser._subparsers._group_actions[0].choices["train"]._actions
             if a.option_strings and a.option_strings[0].startswith("--model.")}
    assert flags == {"--model." + k.replace("_", "-") for k in MODEL_HELP}


def test_a_bad_model_value_names_its_flag():
    from icadapt.cli import _user_message
    from icadapt.config import TrainConfig
    from icadapt.errors import InputError
    from icadapt.training import resolve_policy_config

    with pytest.raises(InputError) as err:
        resolve_policy_config(TrainConfig(data="d.hdf5", model={"sampler": "euler"}), has_pixels=False)
    assert _user_message(err.value, TrainConfig).startswith("--model over the 'cpu' preset: PolicyConfig.sampler must be")
    with pytest.raises(InputError) as err:
        TrainConfig(data="d.hdf5", model={"width": "wide"})
    assert _user_message(err.value, TrainConfig) == "--model.width: expected int, got str 'wide'"
