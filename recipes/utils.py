"""Factories and helpers shared by the two recipes (``cee_us.py`` and ``zero_shot.py``).

Everything here composes library pieces; nothing of the library imports it.
"""

from __future__ import annotations

import ctypes.util
import math
import os
import shutil
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

import matplotlib

# Headless MuJoCo rendering (videos only): EGL where the library exists. mujoco
# imports the named backend at import time, so never name a missing one.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "disable")
matplotlib.use("Agg")
import logging  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

_log = logging.getLogger(__name__)

PLANNER_KEYS = (
    "planning_horizon",
    "num_samples",
    "num_elites",
    "iterations",
    "noise_beta",
    "init_std",
    "momentum",
    "keep_elites",
    "shift_elites",
    "fraction_elites_reused",
    "use_mean_actions",
    "cost_along_trajectory",
    "profile",
    "execute",
    "add_mean_sample",
    "best_skip_first",
    "shift_mean",
    "shift_mode",
    "elite_std_over_ensemble_copies",
    "std_ddof",
    "population_decay",
    "noise_normalization",
    "compile",
    "matmul_dtype",
)


class ConfigError(ValueError):
    """A configuration value is missing or out of range."""


def check(cond: bool, key: str, value, expected: str) -> None:
    """Raise :class:`ConfigError` naming ``key`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"config value {key}={value!r} is invalid: expected {expected}")


def is_int(value) -> bool:
    """An integer that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value) -> bool:
    """An int or float that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def positive_int(cfg: Mapping, key: str, prefix: str) -> None:
    """Check that ``cfg[key]`` is an integer >= 1."""
    value = cfg[key]
    check(
        is_int(value) and value >= 1,
        f"{prefix}{key}",
        value,
        "an integer >= 1",
    )


def validate_planner(cfg: Mapping) -> None:
    """Check the planner section; raises :class:`ConfigError` naming the bad key."""
    for key in ("planning_horizon", "num_samples", "num_elites", "iterations"):
        positive_int(cfg, key, "planner.")
    check(
        cfg["num_elites"] <= cfg["num_samples"],
        "planner.num_elites",
        cfg["num_elites"],
        f"at most planner.num_samples ({cfg['num_samples']})",
    )
    for key in ("noise_beta", "init_std", "momentum", "fraction_elites_reused"):
        check(is_number(cfg[key]), f"planner.{key}", cfg[key], "a number")
    check(cfg["noise_beta"] >= 0, "planner.noise_beta", cfg["noise_beta"], ">= 0")
    check(cfg["init_std"] > 0, "planner.init_std", cfg["init_std"], "> 0")
    check(
        0.0 <= cfg["momentum"] < 1.0, "planner.momentum", cfg["momentum"], "in [0, 1)"
    )
    check(
        0.0 <= cfg["fraction_elites_reused"] <= 1.0,
        "planner.fraction_elites_reused",
        cfg["fraction_elites_reused"],
        "in [0, 1]",
    )
    check(
        cfg["cost_along_trajectory"] in ("sum", "best"),
        "planner.cost_along_trajectory",
        cfg["cost_along_trajectory"],
        "'sum' or 'best'",
    )
    check(
        cfg["profile"] in ("paper", "original"),
        "planner.profile",
        cfg["profile"],
        "'paper' or 'original'",
    )
    for key in ("keep_elites", "shift_elites", "use_mean_actions"):
        check(isinstance(cfg[key], bool), f"planner.{key}", cfg[key], "true or false")
    check(
        cfg["matmul_dtype"] in ("float32", "bfloat16"),
        "planner.matmul_dtype",
        cfg["matmul_dtype"],
        "'float32' or 'bfloat16'",
    )


def validate_common(cfg: DictConfig) -> None:
    """Checks shared by both recipes: device, threads, planner."""
    check(
        cfg.device in ("auto", "cpu", "cuda") or str(cfg.device).startswith("cuda:"),
        "device",
        cfg.device,
        "'auto', 'cpu', 'cuda' or 'cuda:N'",
    )
    if cfg.num_threads is not None:
        positive_int(cfg, "num_threads", "")
    check(is_int(cfg.seed) and cfg.seed >= 0, "seed", cfg.seed, "an integer >= 0")
    validate_planner(cfg.planner)


def hparams(cfg: DictConfig) -> dict[str, object]:
    """The config as flat scalar hparams (TensorBoard accepts no nesting, lists or None)."""
    return {k: v if isinstance(v, (int, float, str, bool)) else str(v)
            for k, v in flat_config(cfg).items()}


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config value device={name!r} is invalid: CUDA is not available")
    return device


def require_rendering(what: str) -> None:
    """Fail at start-up, not at the end of a run, when no GL backend is available."""
    if os.environ.get("MUJOCO_GL") == "disable":
        raise ConfigError(
            f"{what} needs MuJoCo rendering, but no GL backend is available: install "
            "Mesa's EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri) or set MUJOCO_GL=osmesa"
        )


def make_logger(cfg: DictConfig, run_dir: Path, state_dict: dict | None = None):
    """The TorchRL logger of ``cfg.logger``, writing under ``run_dir/logs``."""
    from torchrl.record.loggers import get_logger

    if cfg.logger == "wandb":  # the W&B run is named after the run directory
        return get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name,
                          state_dict=state_dict, wandb_kwargs={"project": cfg.wandb.project,
                                                               "mode": cfg.wandb.mode})
    return get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs",
                      state_dict=state_dict)


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def planner_kwargs(cfg: Mapping) -> dict:
    """The planner section as keyword arguments of :class:`ICEMPlanner`."""
    return {key: cfg[key] for key in PLANNER_KEYS}


def plot_history(history: list[dict], keys: Iterable[str], path: Path, title: str) -> None:
    """Plot metrics (one line each) over iterations and save a PNG atomically."""
    keys = list(keys)
    fig, ax = plt.subplots(figsize=(7, 4))
    iterations = [h["iteration"] for h in history]
    for key in keys:
        ax.plot(iterations, [h.get(key, math.nan) for h in history], marker="o", label=key)
    ax.set_xlabel("free-play iteration")
    ax.set_ylabel("fraction of time steps")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def save_gif(frames: list[np.ndarray], path: Path, fps: int = 25) -> None:
    """Save RGB frames as an animated GIF (Pillow ships with matplotlib)."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
    )


# ----------------------------------------------------------------- validation
ENV_NAMES = ("playground", "construction")


def validate_env(cfg: Mapping) -> None:
    """Check the env section (names; object counts are checked by the envs)."""
    check(cfg["name"] in ENV_NAMES, "env.name", cfg["name"], f"one of {ENV_NAMES}")


def validate_model(cfg: Mapping) -> None:
    """Check the model section."""
    check(cfg["name"] in ("gnn", "mlp"), "model.name", cfg["name"], "'gnn' or 'mlp'")
    for key in ("hidden", "num_layers", "ensemble_size"):
        positive_int(cfg, key, "model.")
    check(cfg["ensemble_size"] >= 2, "model.ensemble_size", cfg["ensemble_size"],
          ">= 2 (disagreement needs at least two members)")
    train = cfg["train"]
    for key in ("batch_size", "epochs"):
        positive_int(train, key, "model.train.")
    for key in ("lr", "weight_decay", "adam_eps"):
        check(is_number(train[key]), f"model.train.{key}", train[key], "a number")
    check(train["lr"] > 0, "model.train.lr", train["lr"], "> 0")
    check(train["weight_decay"] >= 0, "model.train.weight_decay", train["weight_decay"], ">= 0")
    check(train["adam_eps"] > 0, "model.train.adam_eps", train["adam_eps"], "> 0")


# ------------------------------------------------------------------ factories
def make_env(cfg: Mapping, *, task: str, device: torch.device, seed: int,
             num_objects: int | None = None, max_episode_steps: int | None = None,
             **env_kwargs):
    """The real env of ``cfg.name`` for ``task``, with ``InitTracker`` for the planner."""
    from torchrl.envs import InitTracker, TransformedEnv

    from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv

    steps = max_episode_steps or cfg["episode_length"]
    if cfg["name"] == "playground":
        objects = list(cfg["objects"])
        if num_objects is not None and num_objects != len(objects):
            _log.warning("env.objects has %d objects but %d are asked for: using %s",
                         len(objects), num_objects, playground_objects(num_objects))
            objects = playground_objects(num_objects)
        base = PlaygroundEnv(objects, task, seed=seed, max_episode_steps=steps, device=device,
                             **env_kwargs)
    else:
        blocks = num_objects if num_objects is not None else cfg["num_blocks"]
        base = ConstructionEnv(blocks, task, seed=seed, max_episode_steps=steps, device=device,
                               **env_kwargs)
    return TransformedEnv(base, InitTracker())


def task_episode_length(task: Mapping, num_objects: int) -> int:
    """The task's episode length; push's ``null`` means the original's 500, or 700 above 5 objects."""
    if task["episode_length"] is not None:
        return task["episode_length"]
    return 700 if num_objects > 5 else 500


def task_env_forms(task: Mapping) -> dict[str, str]:
    """The env's reward (and, for push, success) form of the task config."""
    forms = {"reward_form": task["reward_form"]}
    if "success_form" in task:
        check(task["success_form"] in ("paper", "original"), "task.success_form",
              task["success_form"], "'paper' or 'original'")
        forms["success_form"] = task["success_form"]
    return forms


def playground_objects(n: int) -> list[str]:
    """A PLAYGROUND object list of ``n`` objects: the free-play four, then the push6 mix.

    4 gives one of each type; 6 gives the original push6 set (1 cube, 1 light
    cube, 2 cylinders, 2 pyramids); other counts cycle through the types.
    """
    if n == 6:
        return ["cube", "cube_light", "cylinder", "cylinder", "pyramid", "pyramid"]
    types = ["cube", "cube_light", "cylinder", "pyramid"]
    return [types[i % 4] for i in range(n)]


def env_dims(env) -> dict[str, int]:
    """Agent, object, static and action sizes read off an env's specs."""
    obs = env.observation_spec
    objects = obs["objects"]
    return {
        "agent_dim": obs["agent", "observation"].shape[-1],
        "object_dim": objects["observation"].shape[-1],
        "static_dim": objects["static"].shape[-1] if "static" in objects.keys() else 0,
        "action_dim": env.action_spec.shape[-1],
    }


def make_world_model(cfg: Mapping, env):
    """The GNN ensemble, or the MLP baseline for the env's object count."""
    from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble

    dims = env_dims(env)
    common = {"hidden": cfg["hidden"], "num_layers": cfg["num_layers"],
              "ensemble_size": cfg["ensemble_size"], "init": cfg["init"]}
    if cfg["name"] == "gnn":
        return GNNEnsemble(**dims, message_passing_rounds=cfg["message_passing_rounds"],
                           **common)
    num_objects = env.observation_spec["objects", "observation"].shape[-2]
    return MLPEnsemble(**dims, num_objects=num_objects, **common)


def make_planner(cfg: Mapping, env, model, reward, *, phase: str, seed: int, **kwargs):
    """iCEM over the model env built from ``env``'s specs and ``WorldModelWrapper(model, reward)``.

    ``phase`` names the setting of :func:`icem_settings` (``"push"``,
    ``"construction_free_play"``, ...). With ``planner.profile=original`` the
    original code's values for that phase (``method.md`` D4, D5) replace the
    paper's values of the config.
    """
    from torchrl.modules import WorldModelWrapper

    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.planners import ICEMPlanner, icem_settings

    settings = planner_kwargs(cfg)
    if settings["profile"] == "original":
        paper, original = icem_settings(phase), icem_settings(phase, "original")
        settings.update({k: v for k, v in original.items() if paper.get(k) != v})
    model_env = ObjectCentricModelEnv.from_env(env, WorldModelWrapper(model, reward))
    return ICEMPlanner(model_env, **settings, seed=seed, **kwargs)


def task_reward_context(task: Mapping, env) -> dict:
    """Task-reward arguments from the task config and the real env's set-up."""
    name = task["name"]
    if name == "flip":
        return {"initial_gripper_pos": torch.as_tensor(env.base_env.initial_gripper_pos,
                                                       dtype=torch.float32)}
    if name == "throw":
        return {"height_threshold": float(env.base_env.height_offset),
                "form": task["reward_form"]}
    if name == "push":
        return {"form": task["reward_form"]}
    return {}


def make_disagreement_reward(cfg: Mapping, model):
    """The intrinsic reward; normalised units read the model's target normaliser scales."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward

    check(cfg["disagreement"] in ("std", "var"), "intrinsic_reward.disagreement",
          cfg["disagreement"], "'std' or 'var'")
    check(cfg["space"] in ("raw", "normalized"), "intrinsic_reward.space", cfg["space"],
          "'raw' or 'normalized'")
    scales = {}
    if cfg["space"] == "normalized":
        # The model's output (delta) normaliser scales, updated in place by training.
        scales = {"agent_scale": model.module.agent_delta_norm.scale,
                  "object_scale": model.module.object_delta_norm.scale}
    return EnsembleDisagreementReward(cfg["disagreement"], cfg["space"], **scales)


def make_trainer(cfg: Mapping, model, *, seed: int):
    """The ensemble trainer with the model section's training settings."""
    from ceeus_torchrl.models import EnsembleTrainer

    train = cfg["train"]
    return EnsembleTrainer(
        model, lr=float(train["lr"]), weight_decay=float(train["weight_decay"]),
        batch_size=train["batch_size"], epochs=train["epochs"],
        adam_eps=float(train["adam_eps"]), normalizer_mode=train["normalizer"], seed=seed,
    )


def train_metrics(result) -> dict[str, float]:
    """Per-member and mean losses of one training call, for the logger."""
    out = {"train/loss": result.train_loss.mean().item(), "train/steps": result.num_steps}
    out.update({f"train/loss_member_{i}": v for i, v in enumerate(result.train_loss.tolist())})
    if result.held_out_loss is not None:
        out["heldout/loss"] = result.held_out_loss.mean().item()
        out.update({f"heldout/loss_member_{i}": v
                    for i, v in enumerate(result.held_out_loss.tolist())})
    return out


class PlannerMonitor:
    """Time spent inside the planner and its best costs, gathered through forward hooks.

    ``best_trajectory_cost`` is the lowest cost of the last CEM iteration of each
    call (the original logs it every step), averaged over the calls since the
    last :meth:`pop`.
    """

    def __init__(self, planner: torch.nn.Module) -> None:
        self.planner = planner
        self._start, self._time, self._costs, self._nan = 0.0, 0.0, [], 0
        planner.register_forward_pre_hook(self._pre)
        planner.register_forward_hook(self._post)

    def _pre(self, module, args) -> None:
        self._start = time.perf_counter()

    def _post(self, module, args, output) -> None:
        self._time += time.perf_counter() - self._start
        best = self.planner.last_plan.get("best_costs")
        if best is not None:
            self._costs.append(best[-1].mean().item())
        self._nan += self.planner.last_nan_cost_count

    def pop(self) -> dict[str, float]:
        """The statistics since the last call, as logger metrics."""
        out = {"time/planning": self._time, "planner/nan_costs": float(self._nan)}
        if self._costs:
            out["planner/best_trajectory_cost"] = sum(self._costs) / len(self._costs)
        self._time, self._costs, self._nan = 0.0, [], 0
        return out


# ------------------------------------------------------------------ free play
def heldout_episodes(cfg: Mapping, episodes: int, *, device: torch.device, seed: int):
    """A fixed held-out set for the model's test loss, collected once per run.

    PLAYGROUND: the original's directed random policy that pushes objects
    (``environments.md`` §1.7). CONSTRUCTION: uniform random actions (the
    original ships no generator for its construction test set).
    """
    if episodes == 0:
        return None
    if cfg["name"] == "playground":
        from ceeus_torchrl.metrics import directed_random_episodes

        return directed_random_episodes(
            episodes, seed, objects=list(cfg["objects"]), max_episode_steps=cfg["episode_length"]
        )
    env = make_env(cfg, task="free_play", device=torch.device("cpu"), seed=seed)
    generator = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high

    def policy(td):
        a = torch.rand(env.action_spec.shape, generator=generator)
        return td.set("action", low + (high - low) * a)

    data = torch.stack(
        [env.rollout(cfg["episode_length"], policy, break_when_any_done=False)
         for _ in range(episodes)]
    )
    env.close()
    return data


def interaction_metrics(env, data, *, wall_check: str) -> dict[str, float]:
    """The env's free-play interaction metrics, prefixed with ``interaction/``."""
    from ceeus_torchrl.envs import PlaygroundEnv
    from ceeus_torchrl.metrics import (
        construction_interaction_metrics,
        playground_interaction_metrics,
    )

    if isinstance(env.base_env, PlaygroundEnv):
        metrics = playground_interaction_metrics(data, wall_check=wall_check)
    else:
        metrics = construction_interaction_metrics(data, height_offset=env.base_env.height_offset)
    return {f"interaction/{k}": v for k, v in metrics.items()}


def plot_interaction(history: list[dict], env_name: str, path: Path) -> None:
    keys = sorted(k for k in history[-1] if k.startswith("interaction/"))
    plot_history(history, keys, path, f"CEE-US free play ({env_name}): interaction metrics")


def short_postfix(metrics: Mapping[str, float]) -> dict[str, str]:
    """A few numbers for the progress bar."""
    shown = {"interaction/rel_one_object_time": "one_obj", "train/loss": "loss",
             "heldout/loss": "heldout", "time/planning": "plan_s"}
    return {label: f"{metrics[key]:.3g}" for key, label in shown.items() if key in metrics}


def record_video(env, policy, steps: int, path: Path, logger=None) -> None:
    """Run ``policy`` for ``steps`` steps, render every frame, save a GIF (and log it).

    Rendering needs a GL backend: ``MUJOCO_GL=egl`` (the default picked at import
    when libEGL exists) or ``osmesa``.
    """
    frames = []

    def render(env_, td):
        frames.append(env_.base_env.render())

    if hasattr(policy, "reset"):
        policy.reset()
    env.rollout(steps, policy, callback=render, break_when_any_done=False)
    save_gif(frames, path)
    # The GIF is the CSV logger's video; the others get the frames too (CSVLogger
    # would need torchcodec to write its MP4).
    from torchrl.record.loggers import CSVLogger

    if logger is not None and not isinstance(logger, CSVLogger):
        video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).unsqueeze(0)
        logger.log_video(path.stem, video)


# --------------------------------------------------------------- checkpoints
RESUME_DIR = "resume"


def _numpy_state_to_tensors(state: tuple) -> tuple:
    name, keys, pos, has_gauss, cached = state
    return (name, torch.from_numpy(keys.copy()), int(pos), int(has_gauss), float(cached))


def _rng_state(env, planner) -> dict:
    import random

    return {
        "torch": torch.get_rng_state(),
        # numpy's state holds an array: stored as a tensor so weights_only loading works.
        "numpy": _numpy_state_to_tensors(np.random.get_state()),
        "python": random.getstate(),
        # The collector has already reset the env for the next episode: store the
        # generator as it was before that reset, so the resumed run redraws it.
        "env": env.base_env.last_reset_rng_state,
        "planner": planner.planning_state(),
    }


def _set_rng_state(state: Mapping, env) -> None:
    import random

    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy(), pos, has_gauss, cached))
    random.setstate(state["python"])
    env.base_env.set_rng_state(state["env"])


def save_checkpoint(run_dir: Path, iteration: int, *, config: DictConfig, history, model,
                    trainer, planner, env, buffer, logger=None) -> None:
    """Write the world-model checkpoint and the full resume state, both atomically.

    ``checkpoints/model_iter_XXXX.pt`` (kept for every checkpoint, for zero-shot
    evaluation of intermediate models) and ``checkpoints/model_latest.pt`` hold
    the model with its normalisers (``model_iter_0250.pt`` is the model after
    250 iterations, the original's ``checkpoints_249``). ``resume/`` holds
    the resolved config and everything an exact resume
    needs: optimiser, planner state, all RNG states, the iteration counter, the
    metric history and the replay buffer. It is written to ``resume.tmp/`` and
    swapped in by renames, so a crash at any point leaves a complete previous
    checkpoint (``resume/`` or, mid-swap, ``resume.old/``).
    """
    from ceeus_torchrl.models import atomic_torch_save, save_world_model

    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    env_name = config.env.name
    extra = {"env": env_name, "iteration": iteration}
    save_world_model(ckpt_dir / f"model_iter_{iteration:04d}.pt", model, extra=extra)
    shutil.copyfile(ckpt_dir / f"model_iter_{iteration:04d}.pt", ckpt_dir / ".model_latest.tmp")
    os.replace(ckpt_dir / ".model_latest.tmp", ckpt_dir / "model_latest.pt")

    tmp, final, old = (run_dir / f"{RESUME_DIR}{s}" for s in (".tmp", "", ".old"))
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    state = {
        "format": "ceeus_torchrl/free_play_resume/1",
        "env": env_name,
        "config": OmegaConf.to_container(config, resolve=True),
        "iteration": iteration,
        "history": history,
        "model": model.state_dict(),
        "trainer": trainer.state_dict(),
        "rng": _rng_state(env, planner),
        "logger": logger.state_dict() if logger is not None and hasattr(logger, "state_dict") else None,
    }
    atomic_torch_save(state, tmp / "state.pt")
    buffer.dumps(tmp / "buffer")
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


RESUMABLE_KEYS = (
    "resume", "device", "num_threads", "logger", "wandb", "video", "video_steps",
    "plot_every", "checkpoint_every", "output_dir",
)
"""Top-level keys a resumed run may change; every other setting is the run's own."""


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        out.update(_flatten(value, f"{name}.") if isinstance(value, Mapping) else {name: value})
    return out


def flat_config(cfg) -> dict[str, object]:
    """The resolved config as ``{"a.b.c": value}`` (lists and ``None`` kept)."""
    tree = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    return _flatten(tree)


def resumed_config(cfg: DictConfig, saved: Mapping, overrides: Iterable[str]) -> DictConfig:
    """The saved config of a run, with this command line's resumable keys applied.

    A resumed run keeps its own settings, so they need not be typed again. A
    command-line override that would change any other setting of the run
    (``RESUMABLE_KEYS`` aside) raises :class:`ConfigError` listing the keys.
    """
    current, old = flat_config(cfg), flat_config(dict(saved))
    roots = {o.lstrip("+~").split("=")[0] for o in overrides}
    # A group override (env=..., model=...) names its option; compare that.
    roots = {f"{r}.name" if r in ("env", "model") else r for r in roots}
    conflicts = [
        f"{key}: the run has {old.get(key)!r}, the command line gives {current.get(key)!r}"
        for key in sorted(current.keys() | old.keys())
        if key.split(".")[0] not in RESUMABLE_KEYS
        and current.get(key) != old.get(key)
        and any(key == r or key.startswith(f"{r}.") for r in roots)
    ]
    if conflicts:
        raise ConfigError(
            "cannot resume the run in output_dir with different settings (start a new "
            "output_dir instead):\n  " + "\n  ".join(conflicts)
        )
    merged = OmegaConf.create(dict(saved))
    for key in RESUMABLE_KEYS:
        if key in cfg:
            merged[key] = cfg[key]
    return merged


def find_resume_state(run_dir: Path) -> Path | None:
    """The complete resume folder of a run, if any (``resume/``, else ``resume.old/``)."""
    for name in (RESUME_DIR, f"{RESUME_DIR}.old"):
        folder = run_dir / name
        if (folder / "state.pt").is_file() and (folder / "buffer").is_dir():
            return folder
    return None


def read_resume_state(folder: Path) -> dict:
    """Load and check ``folder/state.pt``; a clear error when it is corrupt."""
    try:
        state = torch.load(folder / "state.pt", map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise RuntimeError(f"the resume checkpoint {folder / 'state.pt'} is corrupt: {err}") from err
    if not isinstance(state, dict) or state.get("format") != "ceeus_torchrl/free_play_resume/1":
        raise RuntimeError(f"{folder / 'state.pt'} is not a ceeus_torchrl free-play checkpoint")
    return state


def load_resume_state(folder: Path, state: Mapping, *, model, trainer, env,
                      buffer) -> tuple[int, list[dict], dict | None, dict]:
    """Restore a run from its resume ``state`` (all but the planner, see below).

    Returns:
        The next iteration, the metric history, the logger state and the
        planner state. Restore the planner with ``load_planning_state`` only
        after building the collector: the collector runs the policy once when
        it is built, which would advance the restored generators.
    """
    model.load_state_dict(state["model"])
    trainer.load_state_dict(state["trainer"])
    _set_rng_state(state["rng"], env)
    buffer.loads(folder / "buffer")
    return state["iteration"], list(state["history"]), state["logger"], state["rng"]["planner"]


def truncate_csv_logs(log_dir: Path, start_iteration: int) -> None:
    """Drop CSV rows logged at or after ``start_iteration`` (work redone after a resume)."""
    for csv_file in Path(log_dir).rglob("*.csv"):
        rows = csv_file.read_text().splitlines()
        kept = [r for r in rows if r and int(float(r.split(",")[0])) < start_iteration]
        csv_file.write_text("".join(f"{r}\n" for r in kept))
