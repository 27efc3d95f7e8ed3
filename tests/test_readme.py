"""Every `icadapt` example in README.md runs as written, at a tiny budget, in README order.

The README's fenced ``bash`` blocks are what a newcomer copies. Each `icadapt` line
in them (``\\`` continuations joined, comments dropped) runs through the CLI's entry
point, `icadapt.cli.main`, which the `icadapt` console script calls; in process,
because a fresh interpreter per example would spend more time importing torch than
running it. All examples share one working directory and run in README order, so
each finds what the ones before it wrote (`collect` the demonstrations `train`
reads, `train` the run `eval` and `probe` load), as for a reader following along.

Only the budget changes, by the table `TINY`. An `icadapt` command without an entry
there fails, so the README cannot gain an example this test does not run; a flag the
CLI does not have fails in its parser. `make` lines are left to tests/test_demo.py
(`make demo`) and CI (`make test`).
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Callable
from pathlib import Path

import pytest
from official_libero import write_official_file

from icadapt.cli import main
from icadapt.data.collect import expert_episodes
from icadapt.data.libero_import import ImportConfig
from icadapt.envs import make_task
from icadapt.envs.libero import configure_libero

README = Path(__file__).resolve().parents[1] / "README.md"


def three_cells(grid: str) -> str:
    """``additive:x:-1.0..1.0:13`` -> ``additive:x:-1.0..1.0:3``: the README's range, its ends and centre."""
    return grid.rpartition(":")[0] + ":3"


# Per command, its budget flags and their tiny values (none: it runs as written). A string is set
# whether the README gives the flag or leaves it at its (larger) default; a function rewrites the
# README's value.
TINY: dict[str, dict[str, str | Callable[[str], str]]] = {
    "collect": {"--episodes": "1"},
    # A one-layer, width-32 model sampled in 2 DDIM steps, so that every later eval of the run is cheap too.
    "train": {"--steps": "4", "--model.layers": "1", "--model.width": "32", "--model.num-inference-steps": "2"},
    # Workers 0 steps the envs in this process: spawning two adds more time than the three episodes take.
    "eval": {"--episodes": "1", "--workers": "0", "--sweep": three_cells},
    "probe": {"--episodes": "1", "--grid": "additive:x:-0.5..0.5:2", "--windows": "4", "--steps": "3"},
    "import-libero": {"--image-size": "32"},  # still re-rendered, with both cameras, at a quarter of the width
    "export-lerobot": {},  # as fast as the tiny collection it exports
    "export-pretrained": {},  # as fast as the 4-step run it exports
    "reproduce": {"--profile": "smoke", "--workers": "0"},  # the recipe's own budget of seconds
    "report": {},
}


def bash_commands(markdown: str) -> list[list[str]]:
    """The argv of every command in the text's ```bash blocks, continuations joined, comments dropped."""
    commands = []
    for block in re.findall(r"^```bash\n(.*?)^```", markdown, flags=re.DOTALL | re.MULTILINE):
        for line in block.replace("\\\n", " ").splitlines():
            if argv := shlex.split(line, comments=True):
                commands.append(argv)
    return commands


def flag_value(argv: list[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv else None


def shrink(args: list[str]) -> list[str]:
    """``args`` (a command and its arguments) with the command's budget flags set by `TINY`."""
    args = list(args)
    for flag, tiny in TINY[args[0]].items():
        if flag in args:
            i = args.index(flag) + 1
            args[i] = tiny(args[i]) if callable(tiny) else tiny
        elif isinstance(tiny, str):
            args += [flag, tiny]
    return args


def write_official_stand_in(path: Path, task_name: str) -> None:
    """One scripted demonstration of the task, in the layout of LIBERO's official files, at ``path``."""
    task = make_task(task_name)
    (episode, result), = expert_episodes(task, task.make_expert(), [0])
    assert result.success, f"the scripted expert of {task_name} failed from initial state 0 ({result.error})"
    env = task.make_env()
    try:
        states = episode.states.copy()
        states[0] = env.init_states[0]  # LIBERO records the state before the settle steps; the replay starts there
        write_official_file(path, env, [(episode.actions, states)])
    finally:
        env.close()


EXAMPLES = [argv for argv in bash_commands(README.read_text()) if argv[0] != "make"]


def test_bash_blocks_are_read_as_a_reader_types_them():
    markdown = "text `icadapt x`\n```bash\n# a comment\nicadapt a --b 'c d' \\\n    --e f  # why\nmake g\n```\n"
    assert bash_commands(markdown) == [["icadapt", "a", "--b", "c d", "--e", "f"], ["make", "g"]]
    assert EXAMPLES, f"found no commands in the bash blocks of {README}"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("readme")


@pytest.mark.slow
@pytest.mark.parametrize("argv", EXAMPLES, ids=[f"{i:02d}-{argv[1] if argv[0] == 'icadapt' else argv[0]}" for i, argv in enumerate(EXAMPLES)])
def test_readme_example_runs(argv: list[str], workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert argv[0] == "icadapt", f"README runs {shlex.join(argv)!r}; this test knows icadapt and make commands"
    command = argv[1]
    assert command in TINY, f"README's `icadapt {command}` has no budget in TINY (tests/test_readme.py): add one"
    task = flag_value(argv, "--task") or (ImportConfig.task if command == "import-libero" else "")
    if task.startswith("libero/"):
        configure_libero()  # before libero.libero is imported: the original package would prompt for paths
        pytest.importorskip("libero.libero", reason="LIBERO is not installed (the `libero` extra provides it)")
    if command == "export-lerobot" or not (flag_value(argv, "--data") or ".hdf5").endswith(".hdf5"):
        pytest.importorskip("pyarrow", reason="LeRobot datasets need the `lerobot` extra (pyarrow)")
    monkeypatch.chdir(workdir)
    if command == "import-libero":
        # The official file is not on this machine: a stand-in goes where the README names it (the positional).
        write_official_stand_in(Path(argv[2]), task)
    tiny = shrink(argv[1:])
    try:
        status = main(tiny)
    except SystemExit as exit_:  # argparse rejects the command line
        status = exit_.code
    assert status == 0, f"`icadapt {shlex.join(tiny)}` exited with {status} (README: `{shlex.join(argv)}`)"
