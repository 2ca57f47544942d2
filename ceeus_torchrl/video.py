"""Videos of a policy acting in a real env (the recipes' ``video=true``).

:func:`record_video` plays a policy (the free-play planner) in one env and
writes what the env's :meth:`render` shows, frame for frame, as a video file;
:func:`save_video` writes frames that were rendered elsewhere (the zero-shot
recipe renders its first episode itself).

Formats: MP4 through TorchRL's own writer (``CSVLogger(video_format="mp4")``,
which encodes with ``torchcodec``) where that can be imported, else an animated
GIF written with Pillow (which matplotlib already depends on). The PyPI wheels
of ``torchcodec`` are CUDA builds that need a CUDA build of torch and FFmpeg's
shared libraries, so with a CPU torch the GIF is what gets written.

Rendering needs a GL backend: ``MUJOCO_GL=egl`` (what importing
:mod:`ceeus_torchrl` picks where libEGL exists) or ``osmesa``;
:func:`require_rendering` checks it up front.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ceeus_torchrl.errors import ConfigError

if TYPE_CHECKING:
    from torchrl.envs import EnvBase
    from torchrl.record.loggers import Logger

__all__ = ["VIDEO_FORMATS", "mp4_available", "record_video", "require_rendering", "save_gif",
           "save_video"]

VIDEO_FORMATS = ("mp4", "gif")
"""The file formats :func:`save_video` writes."""

DEFAULT_FPS = 25
"""Frames per second where the env does not say: real time for dt = 0.04 s (both envs)."""


@functools.cache
def require_rendering(what: str) -> None:
    """Fail at start-up, not at the end of a run, when no GL backend is available."""
    if os.environ.get("MUJOCO_GL") == "disable":
        raise ConfigError(
            f"{what} needs MuJoCo rendering, but no GL backend is available: install "
            "Mesa's EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri) or set MUJOCO_GL=osmesa"
        )


def mp4_available() -> bool:
    """Whether TorchRL can write MP4 here (``torchcodec`` imports, with its libraries).

    Returns:
        ``True`` if :func:`save_video` writes MP4 by default.
    """
    if importlib.util.find_spec("torchcodec") is None:
        return False
    try:  # what torchrl.record.loggers.common imports to encode
        from torchcodec.encoders import VideoEncoder  # noqa: F401
    except (ImportError, OSError, RuntimeError):  # e.g. a CUDA build without CUDA, no FFmpeg
        return False
    return True


def save_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float = DEFAULT_FPS) -> Path:
    """Write RGB frames as a looping animated GIF (Pillow).

    Pillow stores a frame identical to the one before as a longer display of
    that frame: the playing time is ``len(frames) / fps`` either way.

    Args:
        frames: ``[H, W, 3]`` ``uint8`` images, at least one, all of one size.
        path: the file to write.
        fps: frames per second (GIF delays are whole milliseconds).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    from PIL import Image

    frames = _checked_frames(frames)
    path = Path(path)
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:],
                   duration=round(1000 / fps), loop=0)
    return path


def _save_mp4(frames: np.ndarray, path: Path, fps: float) -> Path:
    """Write frames as MP4 with TorchRL's writer (``CSVLogger``, ``video_format="mp4"``)."""
    from torchrl.record.loggers import CSVLogger

    video = torch.from_numpy(frames).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W]
    # CSVLogger names its files itself: write into a scratch folder beside the
    # target (same file system) and move the file into place.
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.stem}.") as tmp:
        logger = CSVLogger("video", log_dir=tmp, video_format="mp4", video_fps=fps)
        logger.log_video(path.stem, video, step=0)
        os.replace(Path(tmp, "video", "videos", f"{path.stem}_0.mp4"), path)
    return path


def save_video(
    frames: Sequence[np.ndarray],
    path: str | os.PathLike,
    fps: float = DEFAULT_FPS,
    video_format: str | None = None,
) -> Path:
    """Write frames as MP4 where TorchRL can (:func:`mp4_available`), else as GIF.

    Args:
        frames: ``[H, W, 3]`` ``uint8`` images, at least one, all of one size
            (MP4: even height and width).
        path: the file to write; its suffix is replaced by the format's.
        fps: frames per second.
        video_format: ``"mp4"``, ``"gif"`` or ``None`` (MP4 where available).

    Returns:
        The path written (``.mp4`` or ``.gif``).

    Raises:
        ValueError: for an unknown format or no frames.
        ModuleNotFoundError: ``"mp4"`` asked for where TorchRL cannot write it.
    """
    if video_format is None:
        video_format = "mp4" if mp4_available() else "gif"
    if video_format not in VIDEO_FORMATS:
        raise ValueError(f"video_format must be one of {', '.join(VIDEO_FORMATS)}, got {video_format!r}")
    frames = _checked_frames(frames)
    path = Path(path).with_suffix(f".{video_format}")
    if video_format == "gif":
        return save_gif(frames, path, fps)
    if not mp4_available():
        raise ModuleNotFoundError(
            "MP4 videos are written by TorchRL with torchcodec, which is not importable here "
            "(pip install torchcodec needs a matching torch build and FFmpeg's libraries); "
            "use video_format='gif'"
        )
    return _save_mp4(frames, path, fps)


def _checked_frames(frames: Sequence[np.ndarray]) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[0] == 0 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"expected a non-empty list of [H, W, 3] uint8 frames, got {frames.dtype} "
                         f"{tuple(frames.shape)}")
    return frames


def _reset_plan(policy: Any) -> None:
    """Forget a planner's warm start, so the video starts planning afresh."""
    reset = getattr(policy, "reset_plan", None)  # ICEMPlanner's; other policies keep no plan
    if callable(reset):
        reset()


def _log_video(logger: Logger, name: str, frames: np.ndarray, fps: float) -> None:
    """Hand the frames to a TorchRL logger that stores videos itself (not ``CSVLogger``)."""
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    if isinstance(logger, CSVLogger):  # the written file is the CSV logger's video
        return
    if isinstance(logger, TensorboardLogger) and importlib.util.find_spec("moviepy") is None:
        # TensorBoard encodes videos with moviepy; without it log_video raises.
        warnings.warn(f"video {name!r} not logged to TensorBoard: moviepy is not installed",
                      stacklevel=3)
        return
    video = torch.from_numpy(frames).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W]
    logger.log_video(name, video, fps=fps)


def record_video(
    env: EnvBase,
    policy: Callable | None,
    steps: int,
    path: str | os.PathLike,
    logger: Logger | None = None,
    *,
    fps: float | None = None,
    video_format: str | None = None,
) -> Path:
    """Play ``policy`` in ``env`` and write exactly ``steps`` rendered frames as a video.

    Frame convention: the frames are the states the policy acts on, in order.
    Frame 0 is the state after ``env.reset()``; frame ``k`` the state after
    ``k`` actions, so ``steps`` frames take ``steps - 1`` env steps. An episode
    that ends on the way is reset (``step_and_maybe_reset``), and the next frame
    is the new episode's first state.

    Before playing, a planner's warm start is dropped: ``policy.reset_plan()``
    where the policy has it.

    Args:
        env: an env with batch size ``()`` whose base env has ``render()``
            returning an ``[H, W, 3]`` ``uint8`` image (a ``TransformedEnv`` is
            rendered through its ``base_env``).
        policy: maps the env's TensorDict to one with ``"action"``; ``None``
            samples random actions from the action spec.
        steps: number of frames, at least 1.
        path: the video file; its suffix is replaced by the format's.
        logger: a TorchRL logger that also gets the frames (``log_video``);
            a ``CSVLogger`` gets nothing: the file is its video.
        fps: frames per second; ``None``: real time, ``1 / env.dt`` where the
            base env has ``dt``, else :data:`DEFAULT_FPS`.
        video_format: ``"mp4"``, ``"gif"`` or ``None`` (MP4 where TorchRL can
            write it, see :func:`mp4_available`).

    Returns:
        The path written (``.mp4`` or ``.gif``).

    Raises:
        ValueError: for ``steps < 1`` or a batched env.
    """
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if tuple(env.batch_size) != ():
        raise ValueError(f"record_video needs one env (batch size ()), got {tuple(env.batch_size)}")
    base = getattr(env, "base_env", env)
    if fps is None:
        dt = getattr(base, "dt", None)
        fps = 1.0 / dt if dt else DEFAULT_FPS
    if policy is not None:
        _reset_plan(policy)
    frames = []
    # The collector also plans without autograd; so does this.
    with torch.no_grad():
        td = env.reset()
        frames.append(base.render())
        for _ in range(int(steps) - 1):
            td = policy(td) if policy is not None else env.rand_action(td)
            _, td = env.step_and_maybe_reset(td)
            frames.append(base.render())
    frames = _checked_frames(frames)
    out = save_video(frames, path, fps, video_format)
    if logger is not None:
        _log_video(logger, out.stem, frames, fps)
    return out
