"""The model card of a pretrained directory (its README.md, `icadapt.pretrained.save_pretrained`).

YAML front matter for the hub, then the policy, its training config, the cells of the sweeps
given (each with its Wilson interval, the command that reruns it, and the comment that lets the
repository's tests check a published table) and where the weights came from; all read from
config.json's content and the sweeps' own files, nothing typed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from icadapt import fileio
from icadapt.errors import InputError, MissingError


@dataclass(frozen=True)
class CardSweep:
    path: Path
    description: dict[str, Any]
    cells: tuple[tuple[str, float | None, int, int], ...]  # (cell, grid value, successes, episodes), in order
    red: dict[str, Any] | None


def read_sweep(path: Path) -> CardSweep:
    description = fileio.read_json(path / "sweep.json", "a sweep's description (written by icadapt eval)")
    for key in ("task", "policy", "cells", "episodes", "seed"):
        if key not in description:
            raise InputError(f"{path / 'sweep.json'}: lacks {key!r}; is {path} a sweep written by icadapt eval?")
    cells_file = path / "cells.jsonl"
    if not cells_file.is_file():
        raise MissingError(f"{cells_file}: missing; the sweep has no finished cell to list")
    found: dict[str, tuple[float | None, int, int]] = {}
    for number, line in enumerate(cells_file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            found[str(row["cell"])] = (None if row["value"] is None else float(row["value"]),
                                       sum(bool(r["success"]) for r in row["records"]), len(row["records"]))
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise InputError(f"{cells_file}, line {number}: not a finished cell ({err!r})") from None
    cells = tuple((c, *found[c]) for c in description["cells"] if c in found)
    red_file = path / "red.json"
    red = fileio.read_json(red_file, "a sweep's RED (written by icadapt eval)") if red_file.exists() else None
    return CardSweep(path, description, cells, red)


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _eval_command(sweep: CardSweep, policy: str, overrides: Sequence[tuple[str, Any]]) -> str:
    d = sweep.description
    flags = [f"--policy {policy}", f"--task {d['task']['name']}"]
    if d.get("grid"):
        flags.append(f"--sweep '{d['grid']}'")
    else:
        flags.append("--schedules " + " ".join(f"'{s}'" for s in d.get("schedules", [])))
    flags += [f"--episodes {d['episodes']}", f"--seed {d['seed']}"]
    spec = d["policy"]
    if spec.get("adapter", "none") != "none":
        flags.append(f"--adapter {spec['adapter']}")
    obs_mode = d["task"].get("settings", {}).get("obs_mode", "state")
    if obs_mode != "state":
        flags.append(f"--obs-mode {obs_mode}")
    flags += [f"--{key.replace('_', '-')} {value}" for key, value in overrides]
    return "icadapt eval " + " ".join(flags) + " --out OUT"


def _cell_text(successes: int, episodes: int) -> str:
    from icadapt.metrics import wilson_interval

    lo, hi = wilson_interval(successes, episodes)
    return f"{successes}/{episodes}, {_pct(successes / episodes)} [{_pct(lo)}, {_pct(hi)}]"


def _results_section(sweep: CardSweep, config: dict[str, Any], card_dir: Path) -> list[str]:
    from icadapt.metrics import wilson_interval

    d = sweep.description
    spec = d["policy"]
    policy = config["policy"]
    differs = [(k, spec[k]) for k in ("n_act", "n_act_warmup", "num_inference_steps")
               if spec.get(k) not in (None, policy.get(k))]
    # Named relative to the card, as a reader of the repository or hub that holds both finds it.
    source = os.path.relpath(Path(os.path.abspath(sweep.path)), card_dir)
    lines = [f"### `{Path(source).as_posix()}`", "",
             f"Task `{d['task']['name']}`, {d['episodes']} episodes per cell, episode k with env seed "
             f"{d['seed']} + k in every cell; swept at commit {d.get('git_commit') or 'unknown'}"
             + (f", acting with {', '.join(f'{k} {v}' for k, v in differs)}" if differs else "") + ". To rerun it:", "",
             "```bash", _eval_command(sweep, "THIS_DIRECTORY_OR_HUB_ID", differs), "```", ""]
    # Where the table's numbers come from, for the repository's check of published tables
    # (tests/test_doc_numbers.py); markdown does not render it.
    name = sweep.path.name
    if all(value is not None for _, value, _, _ in sweep.cells):
        lines += [f"<!-- numbers from {source}", "transpose", "-->",
                  f"| value | {name}: successes, rate [95% Wilson] |", "| --- | --- |",
                  *(f"| {value:+.2f} | {_cell_text(s, n)} |" for _, value, s, n in sweep.cells)]
    else:
        lines += [f"<!-- numbers from {source} -->", "| sweep | " + " | ".join(f"`{c}`" for c, _, _, _ in sweep.cells)
                  + " |", "| --- |" + " --- |" * len(sweep.cells),
                  f"| {name} | " + " | ".join(_cell_text(s, n) for _, _, s, n in sweep.cells) + " |"]
    total_s, total_n = sum(s for _, _, s, _ in sweep.cells), sum(n for _, _, _, n in sweep.cells)
    missing = len(d["cells"]) - len(sweep.cells)
    lo, hi = wilson_interval(total_s, total_n)
    lines += ["", f"All {len(sweep.cells)} cells: {total_s}/{total_n} [{_pct(lo)}, {_pct(hi)}]"
              + (f"; {missing} of the sweep's cells are not finished." if missing else ".")]
    red = sweep.red
    if red and isinstance(red.get("negative"), dict) and isinstance(red.get("positive"), dict):
        from icadapt.red import format_interval

        def text(value: float, side: dict[str, Any]) -> str:  # ≥: success is above half as far as the grid goes
            return format_interval(value, bool(side.get("lower_bound")), None)

        neg, pos = red["negative"], red["positive"]
        bound = " (≥: the grid ends before success falls to half)" if red.get("lower_bound") else ""
        lines.append(f"Relative extrapolation distance (red.json, training half-width {red.get('delta')}): mean "
                     f"{text(red['mean'], red)}, {text(neg['red'], neg)} on the negative side, "
                     f"{text(pos['red'], pos)} on the positive{bound}.")
    return lines + [""]


def model_card(config: dict[str, Any], sweeps: Sequence[CardSweep] = (), notes: Sequence[str] = (),
               parameters: int | None = None, card_dir: Path = Path(".")) -> str:
    """The README.md of a pretrained directory ``card_dir``: YAML front matter, then the policy, its training,
    the results of ``sweeps`` and where it came from, all from ``config`` (config.json's content) and the
    sweeps' own files."""
    from icadapt.pretrained import INDEX_FILE, NORMALIZER_PREFIX, WEIGHTS_FILE  # the layout it describes
    from icadapt.provenance import machine

    policy, train = config["policy"], config.get("train") or {}
    tasks = sorted({s.description["task"]["name"] for s in sweeps})
    simulators = sorted({t.partition("/")[0] for t in tasks})
    tags = ["robotics", "diffusion-policy", "imitation-learning", "in-context-adaptation", *simulators]
    k = policy["history"]
    design = (f"K = {k} past transitions, `{policy['history_encoding']}` history encoding, `{policy['compensation']}` "
              "compensation" if k else "K = 0 (reactive: no history)")
    lines = ["---", "library_name: icadapt", "license: mit", "tags:", *(f"- {t}" for t in tags), "---", "",
             f"# icadapt diffusion policy: {design}", "",
             "A transformer diffusion policy over action chunks trained with icadapt's `icadapt train`"
             + (f" under the action dynamics `{train['train_dynamics']}`" if train.get("train_dynamics") else "")
             + (f" for {train['steps']} steps" if train.get("steps") else "")
             + (f", evaluated on {', '.join(f'`{t}`' for t in tasks)}" if tasks else "") + ".", "",
             "## Use", "", "```bash",
             "icadapt eval --policy THIS_DIRECTORY_OR_HUB_ID --task TASK --sweep 'additive:x:-1.0..1.0:9' "
             "--episodes 10 --out OUT",
             "```", "", "```python", "from icadapt import from_pretrained", "",
             "policy = from_pretrained(\"THIS_DIRECTORY_OR_HUB_ID\")  # what icadapt.checkpoint.load_policy returns",
             "policy.reset()",
             "actions = policy.select_action({\"state\": states})  # (N, state_dim) -> (N, action_dim) commands", "```",
             "", "## Policy", "", "| | |", "| --- | --- |"]
    shapes = config["shapes"]
    rows = [("weights", f"{config['weights']}" + (f" at step {config['step']}" if "step" in config else "")),
            ("parameters", f"{parameters:,}" if parameters is not None else None),
            ("action / state dims", f"{shapes['action_dim']} / {shapes.get('state_dim')}"),
            ("image shape", shapes.get("image_shape")),
            ("recorded with (the task settings eval uses unless --task-options says otherwise)",
             ", ".join(f"{k} {v}" for k, v in sorted(shapes.get("task_settings", {}).items())) or None),
            *((f"`{key}`", policy[key]) for key in sorted(policy))]
    lines += [f"| {name} | {value} |" for name, value in rows if value is not None]
    lines += ["", "The inference settings (`sampler`, `num_inference_steps`, `ddim_eta`, `n_act`, `n_act_warmup`) are "
              "the ones eval uses by default; `icadapt eval --n-act` and `from_pretrained(..., n_act=...)` override "
              "them.", ""]
    if train:
        lines += ["## Training", "", "`icadapt train` with (the run's TrainConfig, as recorded):", "",
                  "| | |", "| --- | --- |", *(f"| `{key}` | `{train[key]}` |" for key in sorted(train)), "",
                  "The demonstrations (`data`) are not part of this directory; `--adapter explicit` needs them "
                  "(`--adapter-data`).", ""]
    if sweeps:
        lines += ["## Results", "", "Every cell of the sweeps below, as their `cells.jsonl` record it, with 95% "
                  "Wilson intervals. The same weights, seeds and kernels give the same episodes.", ""]
        for sweep in sweeps:
            lines += _results_section(sweep, config, card_dir)
    exported = config.get("exported") or {}
    lines += ["## Provenance", "",
              f"- Trained at commit {config.get('git_commit') or 'unknown'} on {machine(config.get('environment'))}"
              + (f" (torch {config['environment']['packages'].get('torch')})"
                 if (config.get("environment") or {}).get("packages") else "") + ".",
              f"- Exported by icadapt {exported.get('icadapt_version', config['icadapt_version'])} at commit "
              f"{exported.get('git_commit') or 'unknown'}.",
              "- A rollout is bit-reproducible only where the numeric kernels are the same (`config.json`'s "
              "`environment`): elsewhere a last-bit difference can flip an episode.", ""]
    if notes:
        lines += ["## Notes", "", *(p for note in notes for p in (note, ""))]
    lines += ["## Files", "", "- `config.json`: format, the policy config, shapes, the training config and "
              "provenance", f"- `{WEIGHTS_FILE}` (or its shards and `{INDEX_FILE}`): the weights and, under "
              f"`{NORMALIZER_PREFIX}`, the normalizer's fitted ranges, float32", "- `README.md`: this card", ""]
    return "\n".join(lines).rstrip("\n") + "\n"
