"""Free-play videos: the envs' overview cameras and recipes/video.py."""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from PIL import Image
from tensordict import TensorDictBase
from torchrl.envs import InitTracker, TransformedEnv

from ceeus_torchrl.envs import ConstructionEnv, PlaygroundEnv
from ceeus_torchrl.envs._mujoco_base import CameraPose

ROOT = Path(__file__).resolve().parents[2]
from ceeus_torchrl import video  # noqa: E402

needs_gl = pytest.mark.skipif(
    os.environ.get("MUJOCO_GL") in (None, "disable"),  # conftest sets it where libEGL exists
    reason="no headless GL backend for MuJoCo (MUJOCO_GL=disable)",
)


def _camera_pose(env, name: str) -> CameraPose:
    """The pose of a world camera as the renderer uses it (after kinematics)."""
    mujoco.mj_kinematics(env.model, env.data)
    cam = env.model.camera(name).id
    xmat = env.data.cam_xmat[cam].reshape(3, 3)
    axes = np.concatenate([xmat[:, 0], xmat[:, 1]])
    return CameraPose(env.data.cam_xpos[cam].copy(), axes, float(env.model.cam_fovy[cam]))


def _segmentation(env, camera, height: int = 120, width: int = 160) -> np.ndarray:
    """Geom id of every pixel (-1: no geom) seen from ``camera``."""
    with mujoco.Renderer(env.model, height, width) as renderer:
        renderer.enable_segmentation_rendering()
        mujoco.mj_kinematics(env.model, env.data)
        renderer.update_scene(env.data, camera=camera)
        seg = renderer.render()
    is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    return np.where(is_geom, seg[..., 0], -1)


class StubPlanner:
    """A policy with the planner's ``reset_plan``: random actions, counted calls."""

    def __init__(self, env) -> None:
        self.env = env
        self.calls = 0
        self.resets = 0

    def reset_plan(self) -> None:
        self.resets += 1

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        self.calls += 1
        return self.env.rand_action(td)


def _gif_frames(path: Path) -> tuple[int, int, tuple[int, int]]:
    """Frame count, total duration (ms) and size of a GIF."""
    with Image.open(path) as gif:
        durations = []
        for index in range(gif.n_frames):
            gif.seek(index)
            durations.append(gif.info["duration"])
        return gif.n_frames, sum(durations), gif.size


# ------------------------------------------------------------ overview cameras
@needs_gl
def test_default_render_is_640x480_from_the_overview_camera():
    env = PlaygroundEnv(seed=0)
    env.reset()
    try:
        image = env.render()
        assert image.shape == (480, 640, 3) and image.dtype == np.uint8
        np.testing.assert_array_equal(image, env.render(camera="overview"))
        assert env.render(height=48, width=64, camera="top").shape == (48, 64, 3)
    finally:
        env.close()


@needs_gl
@pytest.mark.parametrize("backend", ["fetch", "simple"])
def test_construction_overview_frames_the_robot_and_the_blocks(backend):
    """Gripper and blocks project well inside the frame and fill far more of it than
    MuJoCo's free camera (the old default) did."""
    env = ConstructionEnv(num_blocks=4, seed=1, backend=backend)
    env.reset()
    m = env.model
    try:
        pose = _camera_pose(env, "overview")
        blocks = env.data.site_xpos[env._object_sites]
        grip = env.data.site_xpos[env._grip_site]
        uv = pose.project(np.vstack([blocks, grip]), aspect=4 / 3)
        assert np.abs(uv).max() < 0.9, uv
        # Robot and block pixels at the default aspect, new camera and old one.
        robot = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith("robot0:")]
        block_geoms = [m.geom(f"object{i}").id for i in range(4)]
        fills = {}
        for camera in ("overview", -1):
            geom = _segmentation(env, camera)
            fills[camera] = (np.isin(geom, robot).mean(), np.isin(geom, block_geoms).mean())
        robot_fill, block_fill = fills["overview"]
        old_robot, old_block = fills[-1]
        assert block_fill > 4 * old_block and block_fill > (0.008 if backend == "fetch" else 0.02)
        if backend == "fetch":  # the arm fills a good part of the frame
            assert robot_fill > 0.15 and old_robot < 0.05
    finally:
        env.close()


@needs_gl
def test_construction_overview_shows_the_goal_markers():
    env = ConstructionEnv(num_blocks=4, task="throw", seed=0)
    env.reset()
    try:
        pads = env.model.site_pos[env._target_sites]
        uv = _camera_pose(env, "overview").project(pads, aspect=4 / 3)
        assert np.abs(uv).max() < 0.95, uv
    finally:
        env.close()


def test_construction_xml_holds_the_fitted_overview_camera():
    env = ConstructionEnv(num_blocks=2, task="stack", seed=0, backend="simple")
    compiled = mujoco.MjModel.from_xml_string(env.xml).camera("overview")
    fitted = env.model.camera("overview")
    np.testing.assert_allclose(compiled.pos, fitted.pos, atol=1e-4)
    np.testing.assert_allclose(compiled.quat, fitted.quat, atol=1e-4)
    env.close()


@needs_gl
def test_playground_overview_frames_the_arena():
    env = PlaygroundEnv(seed=0)
    env.reset()
    m = env.model
    try:
        arena = [m.geom("floor").id] + [m.geom(f"wall_{i}").id for i in range(4)]
        new = np.isin(_segmentation(env, "overview"), arena).mean()
        old = np.isin(_segmentation(env, -1), arena).mean()
        assert new > 0.6 and old < 0.2
        corners = np.array([[x, y, 0.0] for x in (-2.1, 2.1) for y in (-2.1, 2.1)])
        assert np.abs(_camera_pose(env, "overview").project(corners, aspect=4 / 3)).max() <= 0.96
    finally:
        env.close()


# ---------------------------------------------------------------- record_video
@needs_gl
@pytest.mark.parametrize("steps", [1, 3, 7])
def test_record_video_writes_exactly_steps_frames(tmp_path, capsys, steps):
    base = PlaygroundEnv(seed=0)
    base.render_size = (60, 80)  # small frames: quick
    env = TransformedEnv(base, InitTracker())  # as the recipe builds it
    planner = StubPlanner(env)
    out = video.record_video(env, planner, steps, tmp_path / "free_play.gif", video_format="gif")
    env.close()
    assert out == tmp_path / "free_play.gif" and out.is_file()
    n_frames, duration, size = _gif_frames(out)
    assert n_frames == steps and duration == steps * 40  # dt = 0.04 s: 25 fps, real time
    assert size == (80, 60)
    assert planner.resets == 1 and planner.calls == steps - 1  # the reset state is frame 0
    assert capsys.readouterr().out == ""


@needs_gl
def test_record_video_resets_the_plan_and_runs_past_episode_ends(tmp_path):
    env = ConstructionEnv(num_blocks=1, seed=0, backend="simple", max_episode_steps=2)
    env.render_size = (48, 64)
    planner = StubPlanner(env)
    out = video.record_video(env, planner, 5, tmp_path / "v", video_format="gif")
    env.close()
    assert out.suffix == ".gif" and _gif_frames(out)[0] == 5  # ran past two episode ends
    assert planner.resets == 1


@needs_gl
def test_record_video_logs_the_frames(tmp_path):
    from torchrl.record.loggers import CSVLogger

    class Recorder:
        def __init__(self):
            self.videos = []

        def log_video(self, name, video_tensor, **kwargs):
            self.videos.append((name, video_tensor, kwargs))

    env = PlaygroundEnv(seed=0)
    env.render_size = (48, 64)
    logger = Recorder()
    video.record_video(env, None, 4, tmp_path / "clip.gif", logger, video_format="gif")
    [(name, tensor, kwargs)] = logger.videos
    assert name == "clip" and tensor.shape == (1, 4, 3, 48, 64) and tensor.dtype == torch.uint8
    assert kwargs == {"fps": 25.0}
    csv = CSVLogger("logs", log_dir=str(tmp_path / "csv"))
    video.record_video(env, None, 2, tmp_path / "clip2.gif", csv, video_format="gif")
    env.close()
    assert not any((tmp_path / "csv" / "logs" / "videos").iterdir())  # the GIF is its video


def test_record_video_rejects_bad_steps(tmp_path):
    env = PlaygroundEnv(seed=0)
    for steps in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="steps"):
            video.record_video(env, None, steps, tmp_path / "v.gif")
    env.close()


# ------------------------------------------------------------------ save_video
def _frames(n: int, height: int = 32, width: int = 48) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(n)]


def test_save_video_gif_and_errors(tmp_path):
    out = video.save_video(_frames(3), tmp_path / "a.mp4", fps=10, video_format="gif")
    assert out == tmp_path / "a.gif" and _gif_frames(out) == (3, 300, (48, 32))
    with pytest.raises(ValueError, match="video_format"):
        video.save_video(_frames(1), tmp_path / "a", video_format="avi")
    with pytest.raises(ValueError, match="frames"):
        video.save_video([], tmp_path / "a", video_format="gif")


def test_save_video_mp4_goes_through_torchrl(tmp_path, monkeypatch):
    """The MP4 path hands all frames to TorchRL's writer and moves its file into place
    (the writer itself, torchcodec, is faked: its PyPI wheels need a CUDA torch)."""
    import torchrl.record.loggers.csv as csv_logger

    written = {}

    def fake_write_video(filename, video_array, **kwargs):
        written.update(shape=tuple(video_array.shape), fps=kwargs.get("fps"))
        Path(filename).write_bytes(b"mp4")

    monkeypatch.setattr(csv_logger, "_write_video", fake_write_video)
    monkeypatch.setattr(video, "mp4_available", lambda: True)
    out = video.save_video(_frames(5), tmp_path / "free_play.gif", fps=25)
    assert out == tmp_path / "free_play.mp4" and out.read_bytes() == b"mp4"
    assert written == {"shape": (5, 32, 48, 3), "fps": 25}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["free_play.mp4"]  # no scratch left


def test_mp4_unavailable_falls_back_to_gif(tmp_path, monkeypatch):
    monkeypatch.setattr(video, "mp4_available", lambda: False)
    assert video.save_video(_frames(2), tmp_path / "v.mp4").suffix == ".gif"
    with pytest.raises(ModuleNotFoundError, match="torchcodec"):
        video.save_video(_frames(2), tmp_path / "v", video_format="mp4")


@pytest.mark.skipif(not video.mp4_available(), reason="torchcodec cannot be imported here")
def test_save_video_real_mp4(tmp_path):
    from torchcodec.decoders import VideoDecoder

    out = video.save_video(_frames(7, 48, 64), tmp_path / "v", fps=25, video_format="mp4")
    assert len(VideoDecoder(str(out))) == 7
