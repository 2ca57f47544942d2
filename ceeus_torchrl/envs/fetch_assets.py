"""Fetch robot assets and the generated CONSTRUCTION scene.

The Fetch robot (``robot.xml``, ``shared.xml``) and its 18 STL meshes are read
from the installed ``gymnasium-robotics`` wheel; nothing is copied into this
repository. The folder is located with :func:`importlib.util.find_spec`, which
does not import ``gymnasium_robotics`` (importing it would register its envs
and pull in gymnasium).

:func:`construction_scene_xml` writes the CEE-US construction scene as an MJCF
string that includes ``shared.xml`` and ``robot.xml`` by absolute path, with the
table as an infinite plane at z = 0.4 and ``N`` free 5 cm blocks.
:func:`apply_mujoco2_semantics` applies the MuJoCo 2.0 -> 4.x porting fixes to a
compiled model. :func:`simple_scene_xml` writes the same scene with a
dependency-free mocap gripper instead of the robot (``backend="simple"``).

Both scenes have the original's ``"fixed"`` and ``"top_cam"`` cameras and an
``"overview"`` camera (:func:`overview_camera`) that frames the blocks and the
robot; ``ConstructionEnv`` fits it to the set-up scene and renders with it.
"""

from __future__ import annotations

import colorsys
import importlib.util
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from ceeus_torchrl.envs._mujoco_base import OVERVIEW_CAMERA, CameraPose, framing_camera
from ceeus_torchrl.tasks.blocks import TARGET_RANGE

__all__ = [
    "BASE_BODIES_WITHOUT_CONTACT",
    "OVERVIEW_CAMERA",
    "FetchAssets",
    "apply_mujoco2_semantics",
    "block_area_points",
    "block_colors",
    "construction_scene_xml",
    "fetch_assets",
    "overview_camera",
    "simple_scene_xml",
]

TABLE_HEIGHT = 0.4
"""z of the table plane (m)."""

BLOCK_HALF_SIZE = 0.025
"""Half edge of a block (m): 5 cm cubes."""

BLOCK_MASS = 2.0
"""Mass of a block (kg), as in the original."""

_BASIC_COLORS = (
    (0.0, 1.0, 0.0),
    (1.0, 1.0, 0.0),
    (0.2, 0.8, 0.8),
    (0.8, 0.2, 0.8),
    (1.0, 0.0, 0.0),
    (0.0, 0.0, 0.0),
)

BASE_BODIES_WITHOUT_CONTACT = (
    "robot0:base_link",
    "robot0:estop_link",
    "robot0:laser_link",
    "robot0:torso_fixed_link",
)
"""Robot bodies below the plane table whose contacts are meaningless (disabled)."""

FINGER_JOINTS = ("robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint")


@dataclass(frozen=True)
class FetchAssets:
    """Absolute paths of the Fetch files inside the installed gymnasium-robotics.

    Attributes:
        root: ``gymnasium_robotics/envs/assets``.
        shared_xml: ``fetch/shared.xml`` (meshes, materials, weld, contact excludes).
        robot_xml: ``fetch/robot.xml`` (the robot bodies, joints and the mocap).
        meshdir: ``stls/fetch`` (18 STL files).
        texturedir: ``textures``.
    """

    root: Path
    shared_xml: Path
    robot_xml: Path
    meshdir: Path
    texturedir: Path


def fetch_assets() -> FetchAssets:
    """Locate the Fetch assets of the installed ``gymnasium-robotics`` package.

    Returns:
        The absolute asset paths.

    Raises:
        ModuleNotFoundError: if ``gymnasium-robotics`` is not installed.
        FileNotFoundError: if the wheel lacks one of the needed files.

    Examples:
        >>> assets = fetch_assets()
        >>> assets.robot_xml.name
        'robot.xml'
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            "ConstructionEnv(backend='fetch') reads the Fetch robot from the "
            "'gymnasium-robotics' package; install it with "
            "`pip install gymnasium-robotics>=1.4.2`"
        )
    root = Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets"
    assets = FetchAssets(
        root=root,
        shared_xml=root / "fetch" / "shared.xml",
        robot_xml=root / "fetch" / "robot.xml",
        meshdir=root / "stls" / "fetch",
        texturedir=root / "textures",
    )
    for path in (
        assets.shared_xml,
        assets.robot_xml,
        assets.meshdir,
        assets.texturedir,
    ):
        if not path.exists():
            raise FileNotFoundError(
                f"gymnasium-robotics is installed at {root.parent.parent} but {path} "
                "is missing; reinstall gymnasium-robotics"
            )
    return assets


def block_colors(num_blocks: int) -> list[tuple[float, float, float]]:
    """RGB colours of the blocks: the original's six, then an HSV sequence.

    Args:
        num_blocks: number of blocks.

    Returns:
        ``num_blocks`` RGB triples in [0, 1].
    """
    if num_blocks <= len(_BASIC_COLORS):
        return list(_BASIC_COLORS[:num_blocks])
    return [colorsys.hsv_to_rgb(i / num_blocks, 0.8, 0.9) for i in range(num_blocks)]


# Both backends: the floor, and the table as an infinite plane at TABLE_HEIGHT.
_FLOOR_AND_TABLE = f"""\
    <geom name="floor0" pos="0.8 0.75 0" size="0.85 0.7 1" type="plane" condim="3" material="floor_mat"/>
    <body name="floor0" pos="0.8 0.75 0">
      <geom name="table0" pos="0 0 {TABLE_HEIGHT}" size="2.6 2.6 1" type="plane" condim="3" material="ceeus_table_mat"/>
    </body>
"""


def _fmt(values: tuple[float, ...] | list[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def _sites_and_blocks(num_blocks: int, targets: str) -> tuple[list[str], list[str]]:
    if int(num_blocks) < 1:
        raise ValueError(f"num_blocks must be >= 1, got {num_blocks}")
    if targets not in ("sphere", "pad", "none"):
        raise ValueError(f"targets must be 'sphere', 'pad' or 'none', got {targets!r}")
    h = BLOCK_HALF_SIZE
    sites = []
    blocks = []
    for i, rgb in enumerate(block_colors(int(num_blocks))):
        if targets == "sphere":
            sites.append(
                f'<site name="target{i}" pos="0 0 -1" size="0.02" type="sphere" '
                f'rgba="{_fmt(rgb)} 0.3"/>'
            )
        elif targets == "pad":
            sites.append(
                f'<site name="target{i}" pos="0 0 -1" size="0.1 0.1 0.0005" type="box" '
                f'rgba="{_fmt(rgb)} 0.4"/>'
            )
        blocks.append(
            f'<body name="object{i}" pos="1.25 0.53 {TABLE_HEIGHT + 0.06 * i + h:.4f}">'
            f'<joint name="object{i}:joint" type="free" damping="0.01"/>'
            f'<geom name="object{i}" type="box" size="{h} {h} {h}" condim="3" '
            f'mass="{BLOCK_MASS}" rgba="{_fmt(rgb)} 1"/>'
            f'<site name="object{i}" pos="0 0 0" size="0.002" type="sphere" rgba="0 0 0 0"/>'
            "</body>"
        )
    return sites, blocks


_COMMON_WORLD = """<camera name="fixed" pos="2.25 0.749 0.532" xyaxes="0 1 0 -0.15 0 1" fovy="45"/>
    <camera name="top_cam" pos="1.3 0.75 2.2" xyaxes="0 1 0 -1 0 0" fovy="30"/>
    {overview}
    {sites}
    {blocks}
    <light directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3" castshadow="false" pos="0 0 4" dir="0 0 -1" name="light0"/>"""

def _world_xml(sites: list[str], blocks: list[str], overview: CameraPose | None) -> str:
    overview = overview_camera() if overview is None else overview
    nl = "\n    "
    return _COMMON_WORLD.format(
        overview=overview.mjcf(OVERVIEW_CAMERA), sites=nl.join(sites), blocks=nl.join(blocks)
    )


_FINGER_ACTUATORS = """<actuator>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:l_gripper_finger_joint" kp="30000" name="robot0:l_gripper_finger_joint" user="1"/>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:r_gripper_finger_joint" kp="30000" name="robot0:r_gripper_finger_joint" user="1"/>
  </actuator>"""


OVERVIEW_AZIMUTH = 135.0
"""Heading of the overview camera's view (deg, ``MjvCamera`` convention): from in front
of the robot and to its right (+x, -y), halfway between the front and the side view,
so the arm spreads across the frame and hides few blocks behind the gripper."""

OVERVIEW_ELEVATION = -30.0
"""Pitch of the overview camera (deg): enough to see the gaps between the blocks; a
steeper view lets the arm hide more of them, a flatter one the blocks each other."""


def block_area_points(center_xy: tuple[float, float] | np.ndarray | None = None) -> np.ndarray:
    """Corners of the box that the blocks start in and the goals are drawn in.

    Blocks are placed (and most goals drawn) within ``TARGET_RANGE`` of the
    gripper's reset position in x and y; the box adds a block's half size and
    spans one block height above the table.

    Args:
        center_xy: the gripper's reset x-y; ``None``: :data:`SIMPLE_GRIPPER_START`
            (the Fetch reset pose's to within millimetres).

    Returns:
        ``[8, 3]`` world points.

    Examples:
        >>> block_area_points().shape
        (8, 3)
    """
    cx, cy = SIMPLE_GRIPPER_START[:2] if center_xy is None else center_xy
    r = TARGET_RANGE + BLOCK_HALF_SIZE
    top = TABLE_HEIGHT + 2.0 * BLOCK_HALF_SIZE
    return np.array(
        [[cx + sx * r, cy + sy * r, z] for sx in (-1, 1) for sy in (-1, 1) for z in (TABLE_HEIGHT, top)]
    )


def overview_camera(points: np.ndarray | None = None, radii: np.ndarray | float = 0.0) -> CameraPose:
    """The overview camera's pose: the CONSTRUCTION view that keeps ``points`` in a 4:3 frame.

    Args:
        points: ``[K, 3]`` world points to keep in view; ``None``: the block
            area (:func:`block_area_points`) and the gripper's start position.
            ``ConstructionEnv`` passes the robot's links and the task's goals
            too, measured on the set-up scene.
        radii: radius of the ball around each point to keep in view.

    Returns:
        The pose (see :func:`~ceeus_torchrl.envs._mujoco_base.framing_camera`).
    """
    if points is None:
        points = np.vstack([block_area_points(), SIMPLE_GRIPPER_START])
    return framing_camera(
        points, radii, azimuth=OVERVIEW_AZIMUTH, elevation=OVERVIEW_ELEVATION
    )


def construction_scene_xml(
    num_blocks: int,
    *,
    targets: str = "sphere",
    assets: FetchAssets | None = None,
    overview: CameraPose | None = None,
) -> str:
    """Generate the CONSTRUCTION scene (CEE-US ``xml_gen.py`` layout) as MJCF.

    Args:
        num_blocks: number of 5 cm blocks ``object{i}`` (free joints).
        targets: rendering-only goal markers: ``"sphere"`` (``target{i}`` spheres
            of radius 0.02, the stacking / pick-and-place scenes), ``"pad"``
            (flat 0.2 x 0.2 squares, throwing) or ``"none"`` (flipping).
        assets: the Fetch asset paths; located with :func:`fetch_assets` if omitted.
        overview: pose of the :data:`OVERVIEW_CAMERA` camera; ``None``:
            :func:`overview_camera` of the block area.

    Returns:
        The MJCF string; compile it with ``mujoco.MjModel.from_xml_string``.

    Raises:
        ValueError: for a bad ``num_blocks`` or ``targets``.
    """
    sites, blocks = _sites_and_blocks(num_blocks, targets)
    assets = fetch_assets() if assets is None else assets
    world = _world_xml(sites, blocks, overview)
    return f"""<mujoco model="ceeus_construction">
  <compiler angle="radian" meshdir="{assets.meshdir}" texturedir="{assets.texturedir}"/>
  <option timestep="0.002">
    <flag warmstart="enable"/>
  </option>
  <include file="{assets.shared_xml}"/>
  <asset>
    <material name="ceeus_table_mat" specular="0" shininess="0.5" reflectance="0" rgba="0.6 0.6 0.6 1"/>
  </asset>
  <visual>
    <headlight ambient="0.3 0.3 0.3"/>
  </visual>
  <worldbody>
{_FLOOR_AND_TABLE}    <include file="{assets.robot_xml}"/>
    {world}
  </worldbody>
  {_FINGER_ACTUATORS}
</mujoco>
"""


SIMPLE_GRIPPER_START = (1.3419, 0.7491, 0.5548)
"""Initial ``gripper_link`` position of the simple backend: the Fetch setup's with the
robot-base contacts removed (2.3 mm from the default Fetch setup, which keeps them)."""


def simple_scene_xml(
    num_blocks: int, *, targets: str = "sphere", overview: CameraPose | None = None
) -> str:
    """The CONSTRUCTION scene with the dependency-free "simple" gripper (docs/deviations.md D26).

    A mocap body welded (Fetch's solref / solimp, identity relative pose) to a
    free ``robot0:gripper_link`` (1.5 kg, a 4 x 7 x 4 cm box palm) carrying two
    slide fingers with Fetch's exact parameters, and the same site, joint and
    actuator names as the Fetch scene. Bodies use ``gravcomp="1"``. There is no
    arm: the env clips the mocap target to a reach envelope instead.

    Args:
        num_blocks: number of 5 cm blocks.
        targets: goal markers, as in :func:`construction_scene_xml`.
        overview: pose of the :data:`OVERVIEW_CAMERA` camera, as in
            :func:`construction_scene_xml`.

    Returns:
        The MJCF string (needs no asset files).
    """
    sites, blocks = _sites_and_blocks(num_blocks, targets)
    world = _world_xml(sites, blocks, overview)
    start = _fmt(SIMPLE_GRIPPER_START)
    down = "0.70710678 0 0.70710678 0"
    return f"""<mujoco model="ceeus_construction_simple">
  <compiler angle="radian"/>
  <option timestep="0.002">
    <flag warmstart="enable"/>
  </option>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.95 0.95 0.95" rgb2="0.9 0.9 0.9" width="32" height="32"/>
    <material name="floor_mat" specular="0" shininess="0.5" reflectance="0" rgba="0.2 0.2 0.2 1"/>
    <material name="ceeus_table_mat" specular="0" shininess="0.5" reflectance="0" rgba="0.6 0.6 0.6 1"/>
  </asset>
  <default>
    <default class="simple_gripper">
      <geom margin="0.001" solimp="0.99 0.99 0.01" solref="0.01 1" type="box" rgba="0.356 0.361 0.376 1"/>
      <default class="simple_finger">
        <geom condim="4" friction="1 0.05 0.01"/>
        <joint type="slide" limited="true" range="0 0.05" armature="100" damping="1000" solimplimit="0.99 0.999 0.01" solreflimit="0.01 1"/>
      </default>
    </default>
  </default>
  <equality>
    <weld body1="robot0:mocap" body2="robot0:gripper_link" solimp="0.9 0.95 0.001" solref="0.02 1" relpose="0 0 0 1 0 0 0"/>
  </equality>
  <contact>
    <exclude body1="robot0:r_gripper_finger_link" body2="robot0:l_gripper_finger_link"/>
  </contact>
  <visual>
    <headlight ambient="0.3 0.3 0.3"/>
  </visual>
  <worldbody>
{_FLOOR_AND_TABLE}    <body mocap="true" name="robot0:mocap" pos="{start}" quat="{down}"/>
    <body name="robot0:gripper_link" pos="{start}" quat="{down}" childclass="simple_gripper" gravcomp="1">
      <freejoint name="robot0:gripper_free"/>
      <inertial pos="-0.0585 0 0" mass="1.5" diaginertia="0.0024 0.0019 0.0013"/>
      <geom name="robot0:gripper_link" pos="-0.0585 0 0" size="0.02 0.035 0.02"/>
      <body name="robot0:r_gripper_finger_link" pos="0 0.0159 0" childclass="simple_finger" gravcomp="1">
        <inertial diaginertia="0.1 0.1 0.1" mass="4" pos="-0.01 0 0"/>
        <joint name="robot0:r_gripper_finger_joint" axis="0 1 0"/>
        <geom name="robot0:r_gripper_finger_link" pos="0 -0.008 0" size="0.0385 0.007 0.0135"/>
      </body>
      <body name="robot0:l_gripper_finger_link" pos="0 -0.0159 0" childclass="simple_finger" gravcomp="1">
        <inertial diaginertia="0.1 0.1 0.1" mass="4" pos="-0.01 0 0"/>
        <joint name="robot0:l_gripper_finger_joint" axis="0 -1 0"/>
        <geom name="robot0:l_gripper_finger_link" pos="0 0.008 0" size="0.0385 0.007 0.0135"/>
      </body>
      <site name="robot0:grip" pos="0.02 0 0" size="0.005" rgba="0 0 0 0"/>
    </body>
    {world}
  </worldbody>
  {_FINGER_ACTUATORS}
</mujoco>
"""


def apply_mujoco2_semantics(
    model: mujoco.MjModel, *, disable_base_contacts: bool = False
) -> None:
    """Apply the MuJoCo 2.0 -> 4.x porting fixes to a compiled Fetch model, in place.

    1. Joint limits: MuJoCo 2.0 left ``range``-without-``limited`` joints
       unlimited, so the limits of every robot joint except the two fingers are
       cleared (the finger class sets ``limited="true"`` explicitly).
    2. Weld layout: the mocap weld's relative pose ``eq_data[3:10]`` (and anchor
       ``eq_data[0:3]``) is set to identity, what gym's ``reset_mocap_welds``
       meant by writing ``(0, 0, 0, 1, 0, 0, 0)``.
    3. With ``disable_base_contacts``, the meaningless contacts of the robot
       base, estop, laser and torso_fixed bodies with the plane table are removed
       (``contype = conaffinity = 0``).

    Args:
        model: the compiled scene model.
        disable_base_contacts: remove the below-table robot contacts (default:
            kept, as in the original).
    """
    for j in range(model.njnt):
        name = model.joint(j).name
        if name.startswith("robot0:") and name not in FINGER_JOINTS:
            model.jnt_limited[j] = 0
    for e in range(model.neq):
        if int(model.eq_type[e]) == int(mujoco.mjtEq.mjEQ_WELD):
            model.eq_data[e, 0:3] = 0.0
            model.eq_data[e, 3:10] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    if disable_base_contacts:
        for name in BASE_BODIES_WITHOUT_CONTACT:
            body = model.body(name).id
            geoms = np.flatnonzero(model.geom_bodyid == body)
            model.geom_contype[geoms] = 0
            model.geom_conaffinity[geoms] = 0
