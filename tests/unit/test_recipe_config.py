"""The recipes' Hydra structured configs: published defaults from the library, checked keys and values."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

# helpers first: it puts recipes/ (the recipes' own modules) on the path.
from helpers import compose_recipe, load_config

from ceeus_torchrl.models import training_preset
from ceeus_torchrl.tasks import get_task, task_names

# isort: split
from schemas import common  # the recipes' schemas
from schemas import free_play as free_play_schema

from ceeus_torchrl import builders, runs
from ceeus_torchrl.errors import ConfigError
from ceeus_torchrl.sections import PlaygroundSection

ZERO_SHOT_TASKS = [(env, name) for env in ("playground", "construction")
                   for name in task_names(env) if name != "free_play"]


# ------------------------------------------------- paper and original values
@pytest.mark.parametrize("env", ["playground", "construction"])
def test_free_play_defaults_come_from_the_registry(env):
    cfg = load_config("cee_us", f"env={env}")
    task = get_task(env, "free_play")
    assert dataclasses.asdict(cfg.planner) == dataclasses.asdict(task.planner_config())
    assert (cfg.planner_options.compile, cfg.planner_options.matmul_dtype) == (True, "float32")
    assert cfg.env.episode_length == task.episode_length(task.num_objects)
    assert cfg.env.episodes_per_iteration == task.episodes_per_iteration
    assert cfg.env.iterations == task.iterations
    preset = training_preset(env, "gnn")
    assert cfg.model.hidden == preset.hidden
    train = dataclasses.asdict(cfg.model.train)
    assert train.pop("compile") is True  # the compiled training step, by default
    assert train.pop("num_threads") is None  # the recipe's num_threads
    assert train == preset.trainer_kwargs()


@pytest.mark.parametrize(
    "env,steps,episodes,iterations,hidden,lr,wd,init_std",
    # init_std: the original code's (D4 for CONSTRUCTION; the paper's Table S4 says 0.5)
    [("playground", 200, 10, 250, 64, 1e-4, 5e-5, 0.8),
     ("construction", 100, 20, 300, 128, 1e-5, 1e-3, 0.8)],
)
def test_free_play_defaults_are_the_published_runs(env, steps, episodes, iterations, hidden, lr,
                                                   wd, init_std):
    cfg = load_config("cee_us", f"env={env}")
    assert (cfg.env.episode_length, cfg.env.episodes_per_iteration) == (steps, episodes)
    assert cfg.env.episode_length * cfg.env.episodes_per_iteration == 2000
    assert cfg.env.iterations == iterations
    m = cfg.model
    assert (m.hidden, m.num_layers, m.ensemble_size, m.message_passing_rounds) == (hidden, 2, 5, 1)
    assert (m.train.lr, m.train.weight_decay, m.train.batch_size, m.train.epochs) == (lr, wd, 125, 25)
    assert m.train.adam_eps == 1e-4
    p = cfg.planner
    assert (p.planning_horizon, p.num_samples, p.num_elites, p.iterations) == (30, 128, 10, 3)
    assert (p.noise_beta, p.init_std, p.momentum) == (3.5, init_std, 0.1)
    assert cfg.checkpoint_every == 25 and cfg.planner_options.compile


def test_free_play_wall_check_defaults_to_the_original():
    assert load_config("cee_us", "env=playground").wall_check == "original"  # D18, as published
    assert load_config("cee_us", "env=playground", "wall_check=position").wall_check == "position"


def test_playground_env_holds_one_object_of_each_type():
    cfg = load_config("cee_us", "env=playground")
    assert cfg.env.env_kwargs() == {"objects": ["cube", "cube_light", "cylinder", "pyramid"]}
    assert load_config("cee_us", "env.num_blocks=6").env.env_kwargs() == {"num_blocks": 6}


def test_mlp_baseline_is_table_s7():
    cfg = load_config("cee_us", "env=construction", "model=mlp")
    assert (cfg.model.hidden, cfg.model.num_layers) == (256, 3)
    assert (cfg.model.train.batch_size, cfg.model.train.epochs) == (256, 50)
    assert not hasattr(cfg.model, "message_passing_rounds")
    cfg = load_config("cee_us", "env=playground", "model=mlp")
    assert (cfg.model.hidden, cfg.model.train.batch_size) == (128, 128)


def test_collection_defaults_one_thread_one_env_in_this_process():
    cfg = load_config("cee_us")
    assert (cfg.num_threads, cfg.env.num_envs) == (1, 1)
    assert (cfg.collector.name, cfg.collector.workers, cfg.collector.worker_threads) == (
        "single", 1, 1)
    assert cfg.ray.address is None and cfg.envs_per_iteration == 1
    for name in ("multisync", "ray"):
        scaled = load_config("cee_us", f"collector={name}", "env.num_envs=5")
        assert (scaled.collector.name, scaled.collector.workers) == (name, 2)
        assert scaled.envs_per_iteration == 10  # 20 CONSTRUCTION episodes: 2 batches of 10
    assert load_config("cee_us", "num_threads=null").num_threads is None
    assert load_config("zero_shot", "task=push", "checkpoint=x").num_threads == 1


@pytest.mark.parametrize("value", [True, False])
def test_train_compile_reaches_the_trainer(value):
    from ceeus_torchrl.models import GNNEnsemble

    cfg = load_config("cee_us", "env=playground", f"model.train.compile={value}")
    trainer = builders.make_trainer(cfg.model.train, GNNEnsemble.preset("playground", hidden=8),
                                 seed=0)
    assert trainer.compiled is value
    assert trainer.optimizer.param_groups[0]["fused"] is (True if value else None)


def test_train_num_threads_applies_while_training():
    cfg = load_config("cee_us", "env=playground", "model.train.num_threads=2")
    assert cfg.model.train.num_threads == 2
    before = torch.get_num_threads()
    with runs.torch_threads(cfg.model.train.num_threads):
        assert torch.get_num_threads() == 2
    assert torch.get_num_threads() == before
    with runs.torch_threads(load_config("cee_us").model.train.num_threads):
        assert torch.get_num_threads() == before


def test_smoke_budget_shrinks_every_loop():
    cfg = load_config("cee_us", "env=playground", "budget=smoke")
    assert cfg.env.iterations <= 2 and cfg.env.episode_length <= 10
    assert cfg.planner.num_samples <= 16 and cfg.model.train.epochs <= 2
    assert not cfg.planner_options.compile and not cfg.model.train.compile


@pytest.mark.parametrize("env,name", ZERO_SHOT_TASKS)
def test_zero_shot_task_options_come_from_the_registry(env, name):
    cfg = load_config("zero_shot", f"env={env}", f"task={name}", "checkpoint=x")
    task = get_task(env, name)
    assert dataclasses.asdict(cfg.planner) == dataclasses.asdict(task.planner_config())
    assert (cfg.env, cfg.task.env, cfg.task.name) == (env, env, name)
    assert (cfg.num_objects, cfg.seed) == (task.num_objects, task.eval_seed)
    # The task's own length where it does not depend on the object count (shown by
    # --cfg job), else None: the task's rule for the count played (push).
    fixed = cfg.task.episode_length
    assert fixed == task.episode_length(cfg.num_objects) if name != "push" else fixed is None


def test_zero_shot_table_s4_values():
    throw = load_config("zero_shot", "task=throw", "checkpoint=x").planner
    assert (throw.planning_horizon, throw.noise_beta) == (35, 2.0)
    push = load_config("zero_shot", "task=push", "checkpoint=x")
    assert (push.env, push.planner.planning_horizon, push.planner.init_std) == ("playground", 40, 0.8)
    stack = load_config("zero_shot", "task=stack", "checkpoint=x").planner
    assert (stack.use_mean_actions, stack.cost_along_trajectory) == (False, "best")


def test_zero_shot_env_arguments_come_from_the_task():
    push = load_config("zero_shot", "task=push", "checkpoint=x", "num_objects=6",
                 "task.reward_form=paper")
    assert push.task_spec().env_kwargs() == {
        "objects": get_task("playground", "push").object_types(6),  # the push6 mix
        "reward_form": "paper", "success_form": "original",
    }
    assert push.task_spec().env_kwargs()["objects"].count("pyramid") == 2
    stack = load_config("zero_shot", "task=stack", "checkpoint=x", "num_objects=3")
    assert stack.task_spec().env_kwargs() == {"num_blocks": 3, "reward_form": "original",
                                  "success_form": "paper"}
    stack = load_config("zero_shot", "task=stack", "checkpoint=x", "num_objects=3",
                  "task.reward_form=paper")
    assert stack.task_spec().env_kwargs() == {"num_blocks": 3, "reward_form": "paper", "success_form": "paper"}


def test_zero_shot_forms_default_to_the_published_ones():
    """Each task option defaults to the forms behind the published numbers (the original's)."""
    push = load_config("zero_shot", "task=push", "checkpoint=x").task
    assert (push.reward_form, push.success_form) == ("original", "original")
    stack = load_config("zero_shot", "task=stack", "checkpoint=x").task
    assert (stack.reward_form, stack.success_form) == ("original", "paper")  # no original success
    paper = load_config("zero_shot", "task=push", "checkpoint=x", "task.reward_form=paper",
                  "task.success_form=paper").task
    assert (paper.reward_form, paper.success_form) == ("paper", "paper")
    for env, name in ZERO_SHOT_TASKS:
        task = get_task(env, name)
        section = load_config("zero_shot", f"env={env}", f"task={name}", "checkpoint=x").task
        assert (section.reward_form, section.success_form) == (
            task.published_reward_form, task.published_success_form), name


# ------------------------------------------------------- planner.profile
def _resolved(recipe: str, task, *overrides: str):
    cfg = load_config(recipe, *overrides)
    return common.resolve_planner(cfg, task, overrides).planner


def test_default_profile_holds_the_tasks_original_values():
    construction = get_task("construction", "free_play")
    assert load_config("cee_us", "env=construction").planner.profile == "original"
    default = _resolved("cee_us", construction)
    assert (default.profile, default.init_std) == ("original", 0.8)  # D4
    explicit = _resolved("cee_us", construction, "planner.profile=original")
    assert (explicit.profile, explicit.init_std) == ("original", 0.8)
    playground = _resolved("cee_us", get_task("playground", "free_play"), "env=playground")
    assert playground.fraction_elites_reused == 0.1  # D23
    pick = get_task("construction", "pick_and_place")
    assert not _resolved("zero_shot", pick, "task=pick_and_place", "checkpoint=x").shift_elites
    assert not _resolved("zero_shot", pick, "task=pick_and_place", "checkpoint=x",
                         "planner.profile=original").shift_elites  # D5


def test_paper_profile_takes_the_tasks_paper_values_unless_set():
    construction = get_task("construction", "free_play")
    resolved = _resolved("cee_us", construction, "planner.profile=paper")
    assert (resolved.profile, resolved.init_std) == ("paper", 0.5)  # Table S4 (D4)
    assert dataclasses.asdict(resolved) == dataclasses.asdict(construction.planner_config("paper"))
    assert _resolved("cee_us", construction, "planner.profile=paper",
                     "planner.init_std=0.6").init_std == 0.6
    # The values budget=smoke changed are kept; the rest take the paper's.
    smoke = _resolved("cee_us", construction, "planner.profile=paper", "budget=smoke")
    assert (smoke.planning_horizon, smoke.num_samples, smoke.num_elites, smoke.init_std) == (
        5, 16, 4, 0.5)
    assert smoke.profile == "paper"
    playground = _resolved("cee_us", get_task("playground", "free_play"), "env=playground",
                           "planner.profile=paper")
    assert playground.fraction_elites_reused == 0.3  # D23: Table S3's
    pick = get_task("construction", "pick_and_place")
    assert _resolved("zero_shot", pick, "task=pick_and_place", "checkpoint=x",
                     "planner.profile=paper").shift_elites  # D5: the paper's


def test_paper_profile_keeps_values_named_on_the_command_line_even_the_originals():
    construction = get_task("construction", "free_play")
    for named in ("planner.init_std=0.8", "++planner.init_std=0.8"):
        resolved = _resolved("cee_us", construction, "env=construction",
                             "planner.profile=paper", named)
        assert (resolved.profile, resolved.init_std) == ("paper", 0.8), named
    pick = get_task("construction", "pick_and_place")
    assert not _resolved("zero_shot", pick, "task=pick_and_place", "checkpoint=x",
                         "planner.profile=paper", "planner.shift_elites=false").shift_elites
    # A key of another section that merely ends like a planner field changes nothing.
    assert _resolved("cee_us", construction, "planner.profile=paper",
                     "model.train.epochs=3").init_std == 0.5


# ------------------------------------------------------------ bad values
@pytest.mark.parametrize(
    "overrides,named",
    [(["+planner.typo=1"], "planner.typo"),
     (["+planner.init_sdt=0.8"], "planner.init_sdt"),
     (["+env.typo=1"], "env.typo"),
     (["+typo=1"], "typo"),
     (["planner.init_std=0"], "planner.init_std"),
     (["planner.num_elites=500"], "planner.num_elites"),
     (["planner.momentum=1.5"], "planner.momentum"),
     (["planner_options.matmul_dtype=fp8"], "planner_options.matmul_dtype"),
     (["planner.profile=paperr"], "planner.profile"),
     (["device=tpu"], "device"),
     (["model.ensemble_size=1"], "model.ensemble_size"),
     (["model.train.lr=0"], "model.train.lr"),
     (["env.iterations=0"], "env.iterations"),
     (["resume=maybe"], "resume"),
     (["logger=csvv"], "logger"),
     (["env.objects=[]"], "env.objects"),
     (["env.objects=[cube,cube,cube,cube,cube,cube,cube,cube,cube]"], "env.objects"),
     (["env.objects=[cube,foo]"], "env.objects"),
     (["model.init=foo"], "model.init"),
     (["model.train.normalizer_mode=all"], "model.train.normalizer_mode"),
     (["model.train.num_threads=0"], "model.train.num_threads"),
     (["intrinsic_reward.disagreement=max"], "intrinsic_reward.disagreement"),
     (["env.num_envs=0"], "env.num_envs"),
     (["env.num_envs=3"], "env.num_envs"),  # 10 episodes per iteration
     (["collector.workers=2"], "collector.workers"),  # collector=single
     (["collector=multisync", "collector.workers=3"], "collector.workers"),
     (["collector=ray", "env.num_envs=5", "collector.workers=5"], "collector.workers"),
     (["collector=multisync", "collector.worker_threads=0"], "collector.worker_threads"),
     (["num_threads=0"], "num_threads"),
     (["ray.address=''"], "ray.address")],
)
def test_free_play_bad_values_exit_naming_the_key(overrides, named):
    with pytest.raises(SystemExit) as exit_:
        load_config("cee_us", "env=playground", *overrides)
    message = str(exit_.value.code)
    assert message.startswith("config error: ") and "\n" not in message
    assert f" {named}" in message, message


@pytest.mark.parametrize("blocks", [0, 9])
def test_construction_block_count_is_checked(blocks):
    with pytest.raises(SystemExit, match=r"^config error: env.num_blocks: .*1\.\.8"):
        load_config("cee_us", "env=construction", f"env.num_blocks={blocks}")
    with pytest.raises(SystemExit, match="num_objects"):
        load_config("zero_shot", "task=stack", "checkpoint=x", f"num_objects={blocks}")


@pytest.mark.parametrize(
    "overrides,named",
    [(["planner.init_std=abc"], "planner.init_std"),
     (["planner.typo=1"], "planner.typo"),
     (["env.num_blocks=6"], "env.num_blocks"),  # a CONSTRUCTION key in PLAYGROUND
     (["seed=abc"], "seed"),
     (["model.train.lr=fast"], "model.train.lr")],
)
def test_free_play_wrong_types_and_keys_fail_to_compose(overrides, named):
    with pytest.raises(Exception) as error:  # noqa: B017 - Hydra's composition error
        compose_recipe("cee_us", "env=playground", *overrides)
    assert named in f"{error.value} {error.value.__cause__}"


@pytest.mark.parametrize(
    "overrides,named",
    [(["task=push"], "checkpoint="),
     (["env=construction", "task=push", "checkpoint=x"], "env"),
     (["task=stack", "task.success_form=original", "checkpoint=x"], "task.success_form"),
     (["task=throw", "task.reward_form=new", "checkpoint=x"], "task.reward_form"),
     (["task=stack", "num_objects=9", "checkpoint=x"], "num_objects"),
     (["task=stack", "task.episode_length=0", "checkpoint=x"], "task.episode_length"),
     (["task=stack", "+task.typo=1", "checkpoint=x"], "task.typo")],
)
def test_zero_shot_bad_values_exit_naming_the_key(overrides, named):
    with pytest.raises(SystemExit) as exit_:
        load_config("zero_shot", *overrides)
    assert named in str(exit_.value.code)


@pytest.mark.parametrize(
    "override",
    ["planner.init_std=0.8", "env.num_blocks=6", "model.train.lr=1e-4", "device=cuda", "seed=3",
     "num_threads=2", "env.iterations=5", "resume=true", "resume=false", "video=true",
     "model.train.normalizer_mode=running", "intrinsic_reward.space=normalized",
     "env.num_envs=2", "collector.worker_threads=2", "ray.address=auto",
     "ray.address=10.0.0.1:6379"],
)
def test_free_play_accepts_the_readme_overrides(override):
    key, value = override.split("=")
    cfg = load_config("cee_us", override)
    got = cfg
    for part in key.split("."):
        got = getattr(got, part)
    assert str(got).lower() == str(float(value) if "e-" in value else value).lower()


def test_zero_shot_accepts_the_readme_options():
    cfg = load_config("zero_shot", "env=playground", "task=push", "checkpoint=runs/x", "num_objects=6",
                "task.episode_length=20", "episodes=3", "task.reward_form=original",
                "task.success_form=original", "video=true")
    assert (cfg.num_objects, cfg.task.episode_length, cfg.episodes, cfg.video) == (6, 20, 3, True)
    assert get_task("playground", "push").episode_length(6) == 700


# ------------------------------------------------------------------ resume
def _new_run(*overrides: str):
    """The config a new free-play run saves, as ``cee_us.py`` gets it."""
    return free_play_schema.new_run_config(compose_recipe("cee_us", *overrides), overrides)


def _resume(saved, *overrides: str):
    return free_play_schema.resumed_config(compose_recipe("cee_us", *overrides), dataclasses.asdict(saved),
                                overrides)


def test_resumed_config_keeps_the_runs_settings():
    saved = dataclasses.asdict(_new_run("env=playground", "budget=smoke", "seed=4"))
    # The command line names only output_dir (and a resumable key): the run's own settings return.
    cfg = free_play_schema.resumed_config(compose_recipe("cee_us", "output_dir=x", "device=cpu"), saved,
                               ["output_dir=x", "device=cpu"])
    resumed = dataclasses.asdict(cfg)
    assert (resumed["output_dir"], resumed["device"]) == ("x", "cpu")
    flat_resumed, flat_saved = runs.flat_config(resumed), runs.flat_config(saved)
    for key in flat_saved:
        if not free_play_schema._resumable(key):
            assert flat_resumed[key] == flat_saved[key], key
    assert isinstance(cfg.env, PlaygroundSection)
    # Threads and the compiled training step may change on resume; the rest of model may not.
    overrides = ["model.train.num_threads=2", "model.train.compile=false"]
    cfg = free_play_schema.resumed_config(compose_recipe("cee_us", *overrides), saved, overrides)
    assert (cfg.model.train.num_threads, cfg.model.train.compile) == (2, False)
    assert cfg.model.train.epochs == saved["model"]["train"]["epochs"]
    with pytest.raises(ConfigError, match="model.train.lr"):
        free_play_schema.resumed_config(compose_recipe("cee_us", "model.train.lr=0.5"), saved, ["model.train.lr=0.5"])
    with pytest.raises(ConfigError, match="seed.*planner.num_samples|planner.num_samples"):
        free_play_schema.resumed_config(compose_recipe("cee_us", "seed=3", "planner.num_samples=8"), saved,
                             ["seed=3", "planner.num_samples=8"])


def test_a_new_run_saves_its_planner_resolved_and_a_resumed_run_keeps_it():
    # What config.yaml, the hparams and the resume state are written from.
    assert _new_run("env=construction", "planner.profile=paper").planner.init_std == 0.5
    assert _new_run("env=construction").planner.init_std == 0.8
    # The explicit original value of the paper command line survives the resume: the saved
    # planner is the run's, not resolved again.
    explicit = ("env=construction", "budget=smoke", "planner.profile=paper",
                "planner.init_std=0.8")
    saved = _new_run(*explicit)
    assert (saved.planner.profile, saved.planner.init_std) == ("paper", 0.8)
    for command_line in (["output_dir=x"], [*explicit, "output_dir=x"]):
        resumed = _resume(saved, *command_line)
        assert resumed.planner == saved.planner, command_line


def test_resume_accepts_group_options_that_compose_to_the_runs_settings():
    for original in (["env=playground", "budget=smoke"],
                     ["env=construction", "budget=smoke", "planner.profile=paper"],
                     ["env=playground", "model=mlp", "seed=2"]):
        saved = _new_run(*original)
        resumed = _resume(saved, *original, "output_dir=x", "logger=tensorboard")
        assert (resumed.output_dir, resumed.logger) == ("x", "tensorboard")
        assert resumed.planner == saved.planner and resumed.env == saved.env


@pytest.mark.parametrize(
    "command_line,named",
    [(["env=playground", "budget=paper"], "env.iterations"),
     (["budget=smoke"], "env.name"),  # composes a CONSTRUCTION run
     (["env=playground", "budget=smoke", "model_preset=construction_gnn"], "model.hidden"),
     (["env=playground", "budget=smoke", "model=mlp"], "model.name")],
)
def test_resume_refuses_group_options_that_change_the_run(command_line, named):
    saved = _new_run("env=playground", "budget=smoke")
    with pytest.raises(ConfigError, match=rf"(?s)different settings.*\n  {named}: the run has"):
        _resume(saved, *command_line, "output_dir=x")



def test_a_resumed_logger_continues_where_the_run_directory_is_now(tmp_path):
    """The saved logger state goes on in the run's current directory; another kind starts anew."""
    cfg = _new_run("env=playground", "budget=smoke")
    first = runs.make_logger(cfg.logger, tmp_path / "old")
    first.log_scalar("train/loss", 1.0, step=0)
    saved = runs.logger_state(first, cfg.logger)
    assert saved["kind"] == "csv"
    moved = tmp_path / "moved"
    again = runs.make_logger(cfg.logger, moved, saved)
    again.log_scalar("train/loss", 0.5, step=1)
    assert (moved / "logs" / "scalars" / "train" / "loss.csv").is_file()
    first.flush()
    assert "0.5" not in (tmp_path / "old" / "logs" / "scalars" / "train" / "loss.csv").read_text()
    # A W&B state given to a CSV run (the logger changed on resume) is not applied to it.
    other = {**saved, "kind": "wandb", "exp_name": "somewhere_else"}
    fresh = runs.make_logger(cfg.logger, tmp_path / "third", other)
    fresh.log_scalar("train/loss", 2.0, step=0)
    assert (tmp_path / "third" / "logs" / "scalars" / "train" / "loss.csv").is_file()
    # States saved before they named their kind resume too (a CSV state is not given to W&B).
    untagged = {k: v for k, v in saved.items() if k != "kind"}
    assert runs.make_logger(cfg.logger, tmp_path / "fourth", untagged).log_dir == str(tmp_path / "fourth")
    assert runs.saved_logger_kind(untagged) == "csv"
    # TensorBoard resumes in run_dir/logs (its saved log_dir already ends in logs/).
    pytest.importorskip("tensorboard")
    tb_cfg = dataclasses.replace(cfg, logger="tensorboard")
    board = runs.make_logger(tb_cfg.logger, tmp_path / "tb")
    resumed = runs.make_logger(tb_cfg.logger, tmp_path / "tb", runs.logger_state(board, "tensorboard"))
    assert Path(resumed.log_dir) == Path(board.log_dir) == tmp_path / "tb" / "logs"


if __name__ == "__main__":
    pytest.main([__file__])


@pytest.mark.parametrize("name, steps", [("open_drawer", 250), ("open_slide", 250),
                                         ("push_green", 150), ("flat_block_off_table", 300)])
def test_robodesk_zero_shot_options_are_the_originals(name, steps):
    """The original's controller_tasks.yaml and per-task files: horizon 40, 64 samples,
    5 elites, its episode lengths and cost functions (reward_form=original)."""
    cfg = load_config("zero_shot", f"task={name}", "model=ground_truth")
    p = cfg.planner
    assert (p.planning_horizon, p.num_samples, p.num_elites) == (40, 64, 5)
    assert (cfg.task.episode_length, cfg.task.reward_form, cfg.task.counting) == (
        steps, "original", "total")
