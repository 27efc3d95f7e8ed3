"""Recipes: every shipped recipe (icadapt/recipes/) resolves for both simulators at every profile; bad ones are named."""

import dataclasses
import json
import re
from pathlib import Path

import pytest

import icadapt
from icadapt.checkpoint import load_policy, read_run_config
from icadapt.cli import main
from icadapt.data.collect import collect
from icadapt.policies import ExplicitOptions, NoOptions
from icadapt.policy.config import PolicyConfig
from icadapt.recipe import RecipeError
from icadapt.recipe_parse import available_recipes, find_recipe, load_recipe
from icadapt.reproduce import plan_difference, resolved_plan
from icadapt.training import TrainConfig, train_or_reuse

TASKS = ("metaworld/pick-place-v3", "libero/libero_90/60")
RECIPES = ("fig3", "fig4", "fig5", "fig6", "mt10", "timevarying")
PUBLISHED = sorted((Path(__file__).resolve().parents[1] / "docs" / "results").glob("**/reproduce.json"))


def test_the_six_recipes_are_shipped():
    assert set(available_recipes()) == set(RECIPES)


def test_a_recipe_name_is_read_from_the_package_wherever_the_command_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert Path(str(find_recipe("fig3"))) == Path(icadapt.__file__).parent / "recipes" / "fig3.toml"
    assert load_recipe("fig3").name == "fig3"


@pytest.mark.parametrize("name", RECIPES)
def test_every_recipe_resolves_for_both_simulators_at_every_profile(name):
    recipe = load_recipe(name)
    assert set(recipe.profiles) == {"smoke", "cpu", "paper"}
    baselines = {b.name: (b.source, b.adapter) for b in recipe.baselines}
    assert {k: baselines[k] for k in ("expert", "oracle", "explicit")} == {
        "expert": ("expert", "none"), "oracle": ("nominal", "oracle"), "explicit": ("nominal", "explicit")}
    for task in TASKS:
        for profile in recipe.profiles:
            plan = recipe.plan(task, profile, Path("out"))
            runs = {job.name: job for job in plan.trains}
            assert all(isinstance(j.config, TrainConfig) and isinstance(j.policy, PolicyConfig) for j in runs.values())
            nominal = runs["nominal"].config
            assert (nominal.history, nominal.train_dynamics) == (0, "none")
            assert runs["reactive"].config.history == 0 and runs["reactive"].config.train_dynamics != "none"
            assert {(j.sweep, j.entry) for j in plan.evals} >= {(s.name, p) for s in recipe.sweeps for p in s.policies}
            assert plan.collect.noise == 0.3 and not plan.collect.drop_noops
            if profile == "smoke":
                assert plan.collect.episodes <= 4 and max(j.config.steps for j in runs.values()) <= 20
                assert plan.eval.episodes == 1 and all(len(j.spec.cells) == 3 for j in plan.evals if j.spec.grid)
            elif profile == "cpu":
                assert plan.collect.obs_mode == "state" and plan.collect.episodes == 60 and plan.eval.episodes == 20
                assert {(j.config.preset, j.config.steps) for j in runs.values()} == {("cpu", 6000)}
            else:
                assert plan.collect.obs_mode == "pixels" and plan.eval.episodes == 50
                assert {j.config.preset for j in runs.values()} == {"paper"}
                assert all(j.policy.uses_pixels for j in runs.values())


@pytest.mark.parametrize("manifest", PUBLISHED, ids=lambda p: p.parent.name)
def test_every_published_reproduction_resolves_to_the_configs_it_ran(manifest):
    """A changed default of icadapt's is pinned in the recipes, so that each published directory resumes."""
    have = json.loads(manifest.read_text())
    assert plan_difference(have, resolved_plan(load_recipe(have["recipe"]["name"]), have["task"], have["profile"])) is None


def test_the_paper_recipe_is_the_default_history():
    plan = load_recipe("fig3").plan(TASKS[0], "cpu", Path("out"))
    a = next(j for j in plan.trains if j.name == "A")
    assert (a.config.history, a.config.history_encoding, a.config.compensation) == (1, "actions", "learned")
    icadapt = next(j for j in plan.trains if j.name == "A-icadapt")
    assert (icadapt.policy.history, icadapt.policy.history_encoding, icadapt.policy.compensation) == (8, "estimator", "inverse")


VALID = """
description = "a test recipe"
[collect]
noise = 0.3
[[policies]]
name = "A"
[[policies]]
name = "nominal"
history = 0
train_dynamics = "none"
[[baselines]]
name = "oracle"
source = "nominal"
adapter = "oracle"
[[sweeps]]
name = "additive"
grid = "additive:x:-1.0..1.0:5"
policies = ["A", "oracle"]
[claims.randomization-needed]
sweep = "additive"
policy = "A"
worse = ["oracle"]
abs_eps = [0.2, 0.5]
[profiles.smoke]
train = { steps = 10 }
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "recipe.toml"
    path.write_text(text)
    return path


def test_a_valid_recipe_file_resolves(tmp_path):
    plan = load_recipe(write(tmp_path, VALID)).plan(TASKS[0], "smoke", tmp_path / "out")
    assert [j.name for j in plan.trains] == ["A", "nominal"] and plan.trains[0].config.steps == 10
    assert [j.out for j in plan.evals] == [tmp_path / "out/sweeps/additive/A", tmp_path / "out/sweeps/additive/oracle"]
    # A sweep records the inference settings it evaluates a run with: icadapt's for A, whole chunks for K = 0.
    assert [(j.spec.policy.n_act, j.spec.policy.n_act_warmup) for j in plan.evals] == [(2, 2), (8, 0)]


@pytest.mark.parametrize(("change", "message"), [
    (("[collect]", "[collect"), "not valid TOML"),
    (('name = "A"', 'name = "A"\nhistroy = 2'), r"\[\[policies\]\] entry 1 \('A'\): unknown TrainConfig field 'histroy'"),
    (("noise = 0.3", "noise = 0.3\nepisode = 3"), r"\[collect\]: unknown CollectConfig field 'episode'"),
    (("noise = 0.3", "noise = 0.3\nout = 'x.hdf5'"), r"\[collect\]: 'out' is set by icadapt reproduce"),
    (("train = { steps = 10 }", "train = { steps = '10' }"), r"\[profiles.smoke\] \[train\].steps: expected int, got str"),
    (("train = { steps = 10 }", "train = { history = 2 }"), r"sets \['history'\], which policies \['nominal'\] set themselves"),
    (('policies = ["A", "oracle"]', 'policies = ["A", "B"]'), r"policies: \['B'\] — expected distinct names among"),
    (('source = "nominal"', 'source = "reactive"'), r"source: 'reactive' is neither 'expert' nor one of the policies"),
    (('worse = ["oracle"]', 'worse = ["nominal"]'), r"\[claims.randomization-needed\]: sweep 'additive' does not evaluate 'nominal'"),
    (('name = "additive"', 'name = "additive"\nschedules = ["gaussian:x:0.3"]'), "exactly one of grid"),
    (('description = "a test recipe"', 'description = "a test recipe"\n[evaluation]'), r"unknown keys \['evaluation'\]"),
    (('name = "nominal"', 'name = "no/minal"'), "is not a valid name"),
    (('adapter = "oracle"', 'adapter = "explicit"\nforgetting = "0.9"'), r"forgetting: expected float, got str"),
    (('adapter = "oracle"', 'adapter = "oracle"\nforgetting = 0.9'), r"unknown keys \['forgetting'\]; expected some of"),
    (('adapter = "oracle"', 'adapter = "explicit"\ndata = "x.hdf5"'), r"'data' is set by icadapt reproduce"),
    (('name = "A"', 'name = "A"\nlike = "nominal"'), r"entry 1 \('A'\).like: 'nominal' is not a policy defined above it"),
])
def test_a_malformed_recipe_is_refused_naming_file_and_key(tmp_path, change, message):
    old, new = change
    assert old in VALID
    path = write(tmp_path, VALID.replace(old, new, 1))
    with pytest.raises(RecipeError, match=message) as err:
        load_recipe(path)
    assert str(path) in str(err.value)


def test_a_policy_like_another_starts_from_its_fields(tmp_path):
    variant = VALID.replace('train_dynamics = "none"\n', 'train_dynamics = "none"\nmodel = { layers = 2 }\n'
                            '[[policies]]\nname = "nominal-K2"\nlike = "nominal"\nhistory = 2\n', 1)
    variant = variant.replace('policies = ["A", "oracle"]', 'policies = ["A", "nominal-K2", "oracle"]')
    recipe = load_recipe(write(tmp_path, variant))
    nominal, k2 = recipe.policies[1:]
    assert k2.train == {**nominal.train, "history": 2} and k2.model == nominal.model == {"layers": 2}
    job = recipe.plan(TASKS[0], "smoke", tmp_path / "out").trains[2]
    assert (job.config.history, job.config.train_dynamics, job.policy.layers) == (2, "none", 2)


def test_a_recipes_n_act_and_model_reach_the_trained_policy_and_a_field_owned_elsewhere_is_refused(tmp_path):
    """Each PolicyConfig field has one owner: n_act is the policy's TrainConfig field, for a policy that reads
    transitions (A) as for one that does not (nominal), and reaches the weights' config; the model table
    holds the shape and is refused a field owned elsewhere, rather than dropping it."""
    four = load_recipe(write(tmp_path, VALID.replace('name = "A"', 'name = "A"\nn_act = 4\nn_act_warmup = 3\n'
                                                     'model = { layers = 2 }', 1)))
    plan = four.plan(TASKS[0], "smoke", tmp_path / "out")
    collect(dataclasses.replace(plan.collect, episodes=2, progress=False))
    job = plan.trains[0]
    assert job.config.model == {"layers": 2}
    config = dataclasses.replace(job.config, steps=2, batch_size=4, normalizer_windows=64, progress=False)
    assert train_or_reuse(config, job.policy) == "trained"
    trained = load_policy(job.config.out).config
    assert (trained.n_act, trained.n_act_warmup, trained.layers) == (4, 3, 2)
    assert (plan.evals[0].spec.policy.n_act, plan.evals[0].spec.policy.n_act_warmup) == (4, 3)
    assert read_run_config(Path(job.config.out))["train"]["model"] == {"layers": 2}
    hidden = write(tmp_path, VALID.replace('name = "A"', 'name = "A"\nmodel = { n_act = 4, layers = 2 }', 1))
    with pytest.raises(RecipeError, match=r"\('A'\).model: 'n_act' is set by the TrainConfig field of the same name"):
        load_recipe(hidden)
    # A shared or a profile's model table shapes every policy; a policy's own is over the shared one, and a
    # profile may not set what a policy sets itself (a profile sets budgets).
    shared = VALID.replace("[collect]", "[train]\nmodel = { layers = 2 }\n[collect]", 1)
    shared = shared.replace('name = "A"', 'name = "A"\nmodel = { layers = 3 }', 1)
    shared = shared.replace("train = { steps = 10 }", "train = { steps = 10, model = { width = 64 } }")
    plan = load_recipe(write(tmp_path, shared)).plan(TASKS[0], "smoke", tmp_path / "out4")
    assert [(j.policy.layers, j.policy.width) for j in plan.trains] == [(3, 64), (2, 64)]
    assert plan.trains[1].config.model == {"layers": 2, "width": 64}
    with pytest.raises(RecipeError, match=r"sets \['model.layers'\], which policies \['A'\] set themselves"):
        load_recipe(write(tmp_path, shared.replace("model = { width = 64 }", "model = { layers = 1 }")))
    reactive = VALID.replace('name = "nominal"\nhistory = 0', 'name = "nominal"\nhistory = 0\nn_act = 4')
    plan = load_recipe(write(tmp_path, reactive)).plan(TASKS[0], "smoke", tmp_path / "out3")
    assert plan.trains[1].policy.n_act == 4  # no transitions to read, and still the TrainConfig field owns it


def test_a_baselines_options_reach_its_adapter_with_the_recipes_demonstrations(tmp_path):
    explicit = VALID.replace('adapter = "oracle"', 'adapter = "explicit"\nforgetting = 0.9')
    plan = load_recipe(write(tmp_path, explicit)).plan(TASKS[0], "smoke", tmp_path / "out")
    assert plan.evals[1].spec.policy.options == ExplicitOptions(data=str(tmp_path / "out" / "demos.hdf5"),
                                                                forgetting=0.9)
    assert load_recipe(write(tmp_path, VALID)).plan(TASKS[0], "smoke", tmp_path / "out").evals[1].spec.policy.options \
        == NoOptions()


def test_a_baseline_may_send_its_sources_commands_undivided_and_names_the_runs_it_needs(tmp_path):
    undivided = VALID.replace('adapter = "oracle"', 'adapter = "oracle"\n[[baselines]]\nname = "A-undivided"\n'
                              'source = "A"\ncommand_units = "model"').replace('["A", "oracle"]',
                                                                             '["A", "oracle", "A-undivided"]')
    recipe = load_recipe(write(tmp_path, undivided))
    plan = recipe.plan(TASKS[0], "smoke", tmp_path / "out")
    assert [j.spec.policy.command_units for j in plan.evals] == [None, None, "model"]
    assert recipe.runs_of(["A-undivided"]) == ("A",) and recipe.runs_of(["oracle", "A"]) == ("A", "nominal")
    with pytest.raises(RecipeError, match=r"no policy or baseline \['B'\]"):
        recipe.runs_of(["B"])
    for bad, message in (('command_units = "metres"', "command_units: expected one of"),
                         ('command_units = "model"\nadapter = "oracle"', "cannot be combined with adapter")):
        text = undivided.replace('command_units = "model"', bad)
        with pytest.raises(RecipeError, match=message):
            load_recipe(write(tmp_path, text)).plan(TASKS[0], "smoke", tmp_path / "out")


def test_values_are_checked_when_the_recipe_is_resolved(tmp_path):
    recipe = load_recipe(write(tmp_path, VALID.replace('name = "A"', 'name = "A"\ntrain_dynamics = "additive:q:U(0,1)"')))
    with pytest.raises(RecipeError, match=r"\(profile 'smoke'\) policy 'A': dynamics spec 'additive:q:U\(0,1\)'"):
        recipe.plan(TASKS[0], "smoke", tmp_path)
    with pytest.raises(RecipeError, match=re.escape("no profile 'gpu'; it defines ['smoke']")):
        recipe.plan(TASKS[0], "gpu", tmp_path)
    with pytest.raises(RecipeError, match=r"no recipe 'fig9': expected a TOML file or one of \['fig3'"):
        load_recipe("fig9")


def test_the_cli_exits_2_naming_the_problem(tmp_path, capsys):
    argv = ["reproduce", "fig3", "--task", TASKS[0], "--out", str(tmp_path / "out")]
    assert main([*argv, "--profile", "gpu"]) == 2
    assert "icadapt reproduce: error:" in (err := capsys.readouterr().err) and "no profile 'gpu'" in err
    assert main([*argv, "--workers", "-1"]) == 2
    assert "--workers must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
