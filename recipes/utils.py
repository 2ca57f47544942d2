"""Factories and helpers shared by the two recipes (``cee_us.py`` and ``zero_shot.py``).

Everything here composes library pieces; nothing of the library imports it.
"""

from __future__ import annotations

import ctypes.util
import dataclasses
import math
import os
import shutil
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

# Headless MuJoCo rendering (videos only): EGL where the library exists. mujoco
# imports the named backend at import time, so never name a missing one.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "disable")
matplotlib.use("Agg")
import configs  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ceeus_torchrl.tasks import get_task  # noqa: E402

if TYPE_CHECKING:
    from torchrl.envs import EnvBase, TransformedEnv

    from ceeus_torchrl.models import EnsembleTrainer, EnsembleWorldModel
    from ceeus_torchrl.planners import ICEMConfig, ICEMPlanner
    from ceeus_torchrl.rewards import EnsembleDisagreementReward


class ConfigError(SystemExit):
    """A run that cannot start (a resume conflict, no CUDA, no rendering, a bad checkpoint).

    A ``SystemExit``: the recipe stops with this one line and exit status 1,
    without a traceback.
    """


def hparams(cfg: configs.RecipeConfig) -> dict[str, object]:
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


def make_logger(cfg: configs.FreePlayConfig, run_dir: Path, state_dict: dict | None = None):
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


# ------------------------------------------------------------------ factories
def make_env(env: str, task: str, *, device: torch.device, seed: int, max_episode_steps: int,
             **env_kwargs) -> TransformedEnv:
    """The real env ``env`` for ``task``, with ``InitTracker`` for the planner.

    ``env_kwargs``: the env's own arguments (``objects=`` or ``num_blocks=``,
    ``reward_form=``, ...).
    """
    from torchrl.envs import InitTracker, TransformedEnv

    from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv

    env_class = {"playground": PlaygroundEnv, "construction": ConstructionEnv}[env]
    base = env_class(task=task, seed=seed, max_episode_steps=max_episode_steps, device=device,
                     **env_kwargs)
    return TransformedEnv(base, InitTracker())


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


def make_world_model(section: configs.ModelSection, env: EnvBase) -> EnsembleWorldModel:
    """The GNN ensemble, or the MLP baseline for the env's object count, of the model section."""
    from ceeus_torchrl.models import GNNEnsemble, MLPEnsemble

    kwargs = {k: v for k, v in dataclasses.asdict(section).items() if k not in ("name", "train")}
    if section.name == "gnn":
        return GNNEnsemble(**env_dims(env), **kwargs)
    num_objects = env.observation_spec["objects", "observation"].shape[-2]
    return MLPEnsemble(**env_dims(env), num_objects=num_objects, **kwargs)


def make_planner(config: ICEMConfig, env: EnvBase, model: EnsembleWorldModel, reward: torch.nn.Module,
                 *, seed: int, compile: bool, matmul_dtype: str) -> ICEMPlanner:
    """iCEM with ``config`` over the model env of ``env``'s specs and ``WorldModelWrapper(model, reward)``."""
    from torchrl.modules import WorldModelWrapper

    from ceeus_torchrl.envs import ObjectCentricModelEnv
    from ceeus_torchrl.planners import ICEMPlanner

    model_env = ObjectCentricModelEnv.from_env(env, WorldModelWrapper(model, reward))
    return ICEMPlanner(model_env, config, seed=seed, compile=compile, matmul_dtype=matmul_dtype)


def make_disagreement_reward(section: configs.IntrinsicRewardSection,
                             model: EnsembleWorldModel) -> EnsembleDisagreementReward:
    """The intrinsic reward; normalised units read the model's target normaliser scales."""
    from ceeus_torchrl.rewards import EnsembleDisagreementReward

    scales = {}
    if section.space == "normalized":
        # The model's output (delta) normaliser scales, updated in place by training.
        scales = {"agent_scale": model.module.agent_delta_norm.scale,
                  "object_scale": model.module.object_delta_norm.scale}
    return EnsembleDisagreementReward(section.disagreement, section.space, **scales)


def make_trainer(train: configs.TrainSection, model: EnsembleWorldModel, *,
                 seed: int) -> EnsembleTrainer:
    """The ensemble trainer with the model section's training settings."""
    from ceeus_torchrl.models import EnsembleTrainer

    return EnsembleTrainer(model, **dataclasses.asdict(train), seed=seed)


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


def save_checkpoint(run_dir: Path, iteration: int, *, config: configs.FreePlayConfig, history, model,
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
        "config": dataclasses.asdict(config),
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


def flat_config(cfg: object) -> dict[str, object]:
    """A config (dataclasses, DictConfig or dict) as ``{"a.b.c": value}`` (lists and ``None`` kept)."""
    if dataclasses.is_dataclass(cfg):
        cfg = dataclasses.asdict(cfg)
    elif isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    return _flatten(cfg)


def new_run_config(cfg: DictConfig, overrides: Iterable[str]) -> configs.FreePlayConfig:
    """The config of a new run, checked, its planner resolved once (``planner.profile``).

    ``overrides``: the command line's (Hydra's ``overrides.task``); the planner
    keys it names keep their values (:func:`configs.resolve_planner`). The run
    saves this config (``config.yaml``, hparams, resume state), so it says what ran.
    """
    new = configs.load(cfg)
    return configs.resolve_planner(new, get_task(new.env.name, "free_play"), overrides)


def resumed_config(cfg: DictConfig, saved: Mapping, overrides: Iterable[str]) -> configs.FreePlayConfig:
    """The saved config of a run, with this command line's resumable keys applied.

    A resumed run keeps its own settings, its planner as resolved when the run
    started, so they need not be typed again. The command line may change only
    ``RESUMABLE_KEYS``: each other key it names (``seed=3``) must keep the run's
    value, and with a group option (``env=``, ``model=``, ``model_preset=``,
    ``budget=``: it names no single key but sets many) the whole config it
    composes, checked and resolved as a new run's, must be the run's, as when
    re-running the run's own command line. Otherwise raises
    :class:`ConfigError` listing the keys that differ.
    """
    overrides = list(overrides)
    current, old = flat_config(cfg), flat_config(dict(saved))
    named = configs.named_keys(overrides)
    if not named <= current.keys():  # a group option: every key, the planner resolved
        current = flat_config(new_run_config(cfg, overrides))
        named = current.keys() | old.keys()
    conflicts = [
        f"{key}: the run has {old.get(key)!r}, the command line gives {current.get(key)!r}"
        for key in sorted(named)
        if key.split(".")[0] not in RESUMABLE_KEYS and current.get(key) != old.get(key)
    ]
    if conflicts:
        raise ConfigError(
            "cannot resume the run in output_dir with different settings (start a new "
            "output_dir instead):\n  " + "\n  ".join(conflicts)
        )
    try:
        merged = configs.free_play_node(saved)
    except Exception as err:  # noqa: BLE001 - any mismatch means an older recipe's run
        raise ConfigError(f"the run's saved config does not fit this recipe: {err}") from err
    for key in RESUMABLE_KEYS:
        merged[key] = cfg[key]
    return configs.load(merged)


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
        raise ConfigError(f"the resume checkpoint {folder / 'state.pt'} is corrupt "
                          f"({type(err).__name__})") from err
    if not isinstance(state, dict) or state.get("format") != "ceeus_torchrl/free_play_resume/1":
        raise ConfigError(f"{folder / 'state.pt'} is not a ceeus_torchrl free-play checkpoint")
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
