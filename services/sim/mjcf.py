"""MJCF text fragments shared by the task builders: table, objects, tools, grasps.

Every fragment takes explicit sizes in metres; randomisation happens in ``services.sim.tasks``.
Objects get textures (checker or gradient) because flat colours defeat stereo matching.
"""

from __future__ import annotations

import numpy as np

from services.sim.render import stereo_cameras_xml
from services.sim.world import TABLE_CENTER, TABLE_HALF, TIMESTEP


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def header(solver: str = "Newton", integrator: str = "discrete", extra_assets: str = "") -> str:
    """Opening of a model: options, defaults, textures and the table plane."""
    cx, cy = TABLE_CENTER
    hx, hy = TABLE_HALF
    return f"""<mujoco model="pf">
 <compiler autolimits="true" angle="radian"/>
 <option timestep="{TIMESTEP}" integrator="{integrator}" solver="{solver}" cone="pyramidal" iterations="50">
  <flag refsafe="disable"/>
 </option>
 <size memory="64M"/>
 <visual><global offwidth="1280" offheight="720"/><quality shadowsize="2048"/></visual>
 <default>
  <geom solref="0.008 1" friction="0.6 0.005 0.0001"/>
  <equality solref="0.008 1"/>
 </default>
 <asset>
  <texture name="wood" type="2d" builtin="flat" rgb1=".62 .46 .32" rgb2=".35 .24 .15" mark="random" random="0.35"
   width="512" height="512"/>
  <material name="table" texture="wood" texrepeat="6 6"/>
  <texture name="checker" type="2d" builtin="checker" rgb1=".85 .2 .15" rgb2=".95 .8 .2" width="256" height="256"/>
  <material name="box" texture="checker" texrepeat="40 40" texuniform="true"/>
  <texture name="cloth" type="2d" builtin="checker" rgb1=".15 .35 .85" rgb2=".9 .9 .95" width="256" height="256"/>
  <material name="cloth" texture="cloth" texrepeat="4 4"/>
  <material name="tool" rgba=".25 .25 .28 1"/>
  {extra_assets}
 </asset>
 <worldbody>
  <light pos="{cx} 0 1.5" dir="0 0 -1" diffuse=".7 .7 .7" castshadow="false"/>
  <light pos="{cx + 0.8} {cy - 0.6} 1.0" dir="-0.6 0.5 -0.8" diffuse=".35 .35 .35" castshadow="false"/>
  <geom name="table" type="plane" pos="{cx} {cy} 0" size="{hx} {hy} 0.05" material="table" friction="0.6 0.005 0.0001"/>
{stereo_cameras_xml()}"""


FOOTER = " </worldbody>\n{equality}</mujoco>\n"


def box_body(name: str, pos, yaw: float, half, mass: float, friction: float) -> str:
    """A rigid box with a free joint; ``half`` are half-sizes."""
    return (f'  <body name="{name}" pos="{_f(pos)}" euler="0 0 {yaw:.6g}">\n'
            f'   <freejoint/>\n'
            f'   <geom name="{name}" type="box" size="{_f(half)}" mass="{mass:.6g}" material="box" '
            f'friction="{friction:.4g} 0.005 0.0001"/>\n  </body>\n')


def rope_flex(name: str, pos, yaw: float, n: int, spacing: float, radius: float, mass: float, young: float,
              friction: float, rgba: str = "0.1 0.95 0.95 1") -> str:
    """A 1D flexcomp rope along its local x axis: discrete elastic rod, box section (a circular section
    rolls freely on the table), stiff edge equality for inextensibility."""
    return (f'  <flexcomp name="{name}" type="grid" count="{n} 1 1" spacing="{spacing:.6g} 1 1" pos="{_f(pos)}" '
            f'euler="0 0 {yaw:.6g}" radius="{radius:.6g}" dim="1" mass="{mass:.6g}" rgba="{rgba}">\n'
            f'   <edge equality="true" solref="0.001 1"/>\n'
            f'   <elasticity young="{young:.6g}" poisson="0.3" section="box" sectionsize="{radius:.6g} {radius:.6g}"/>\n'
            f'   <contact condim="3" solref="0.008 1" selfcollide="none" friction="{friction:.4g}"/>\n'
            f'  </flexcomp>\n')


def cloth_flex(name: str, pos, yaw: float, n: int, spacing: float, mass: float, young: float,
               friction: float, thickness: float = 0.002) -> str:
    """A 2D flexcomp cloth (n x n vertices) with membrane and bending elasticity."""
    return (f'  <flexcomp name="{name}" type="grid" count="{n} {n} 1" spacing="{spacing:.6g} {spacing:.6g} 1" '
            f'pos="{_f(pos)}" euler="0 0 {yaw:.6g}" radius="{thickness / 2:.6g}" dim="2" mass="{mass:.6g}" '
            f'material="cloth">\n'
            f'   <edge equality="false"/>\n'
            f'   <elasticity young="{young:.6g}" poisson="0.2" thickness="{thickness:.6g}" damping="0.002" '
            f'elastic2d="both"/>\n'
            f'   <contact condim="3" solref="0.008 1" selfcollide="none" friction="{friction:.4g}"/>\n'
            f'  </flexcomp>\n')


def grain_bodies(prefix: str, centres: np.ndarray, radius: float, mass: float, friction: float,
                 rgba: str = "0.2 0.75 0.25 1") -> str:
    """Spherical grains with three slide joints each (no rotation: no spinning or spreading).

    Args:
        centres: (G, 3) initial centres.
    """
    out = []
    for i, c in enumerate(centres):
        out.append(f'  <body name="{prefix}{i}" pos="{_f(c)}"><joint type="slide" axis="1 0 0" damping="0.002"/>'
                   f'<joint type="slide" axis="0 1 0" damping="0.002"/><joint type="slide" axis="0 0 1"/>'
                   f'<geom type="sphere" size="{radius:.6g}" mass="{mass:.6g}" rgba="{rgba}" '
                   f'friction="{friction:.4g} 0.005 0.0001"/></body>\n')
    return "".join(out)


# Tools are kinematic (mocap): against light flex vertices and grains a contact as soft as the objects'
# (time constant 2 dt) lets them sink in by 3-4 mm, so tool contacts take priority with a stiffer one.
TOOL_CONTACT = 'priority="1" solref="0.004 1"'


def cylinder_pusher(name: str, radius: float, half_height: float) -> str:
    """Mocap cylinder whose body origin is the tip (bottom centre)."""
    return (f'  <body name="{name}" mocap="true" pos="0.3 0 0.25">\n'
            f'   <geom type="cylinder" size="{radius:.6g} {half_height:.6g}" pos="0 0 {half_height:.6g}" '
            f'material="tool" {TOOL_CONTACT}/>\n  </body>\n')


def flat_pusher(name: str, half_width: float, half_thick: float, half_height: float) -> str:
    """Mocap flat plate (thin along local x) whose body origin is the bottom edge centre."""
    return (f'  <body name="{name}" mocap="true" pos="0.3 0 0.25">\n'
            f'   <geom type="box" size="{half_thick:.6g} {half_width:.6g} {half_height:.6g}" '
            f'pos="0 0 {half_height:.6g}" material="tool" {TOOL_CONTACT}/>\n  </body>\n')


def gripper(name: str, opening: float = 0.012) -> str:
    """Mocap two-finger gripper, visual only (the grasp is a constraint); origin at the grasp point."""
    return (f'  <body name="{name}" mocap="true" pos="0.3 0 0.25">\n'
            f'   <geom type="box" size="0.004 0.01 0.02" pos="0 {opening:.6g} 0.018" material="tool" '
            f'contype="0" conaffinity="0"/>\n'
            f'   <geom type="box" size="0.004 0.01 0.02" pos="0 {-opening:.6g} 0.018" material="tool" '
            f'contype="0" conaffinity="0"/>\n'
            f'   <geom type="box" size="0.006 0.022 0.006" pos="0 0 0.044" material="tool" '
            f'contype="0" conaffinity="0"/>\n  </body>\n')


def connect(name: str, gripper_body: str, vertex_body: str) -> str:
    """Inactive `connect` equality between a gripper and a flex vertex body; `World.grasp` activates it."""
    return f'  <connect name="{name}" body1="{gripper_body}" body2="{vertex_body}" anchor="0 0 0" active="false" solref="0.004 1"/>\n'


def finish(equalities: list[str]) -> str:
    eq = f" <equality>\n{''.join(equalities)} </equality>\n" if equalities else ""
    return FOOTER.format(equality=eq)


# -- tool point sets (local frame of the tool's mocap body) -------------------------------------------------------

def cylinder_points(radius: float, n_around: int = 8, heights=(0.005, 0.02)) -> np.ndarray:
    """(2 * n_around, 3) points on the cylinder's side at two heights above the tip."""
    a = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], 1)
    return np.concatenate([ring + [0, 0, h] for h in heights])


def flat_points(half_width: float, n_along: int = 8, heights=(0.005, 0.02)) -> np.ndarray:
    """(2 * n_along, 3) points along the plate's width at two heights."""
    y = np.linspace(-half_width, half_width, n_along)
    row = np.stack([np.zeros_like(y), y, np.zeros_like(y)], 1)
    return np.concatenate([row + [0, 0, h] for h in heights])


def gripper_points(opening: float = 0.012) -> np.ndarray:
    """(6, 3) points on the two fingers' pads and the grasp point's column."""
    return np.array([[0, opening, 0.005], [0, -opening, 0.005], [0, opening, 0.025], [0, -opening, 0.025],
                     [0, 0, 0.0], [0, 0, 0.04]])


def box_surface_points(half, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points sampled uniformly (by area) on a box's surface, box frame."""
    half = np.asarray(half, float)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, (n, 3)) * half
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    pts[np.arange(n), axis] = sign * half[axis]
    return pts


def with_board(xml: str, tool_body: str, texture_png: str, size_m: tuple[float, float],
               offset: tuple[float, float, float] = (0.025, 0.0, 0.07)) -> str:
    """``xml`` with a calibration board on ``tool_body``: a thin plate facing +x (the camera), its
    texture ``texture_png`` (`services.common.charuco.board_image`), ``offset`` from the tool's origin,
    without contacts (it touches nothing)."""
    w, h = size_m
    asset = (f'  <texture name="calibration_board" type="2d" file="{texture_png}"/>\n'
             f'  <material name="calibration_board" texture="calibration_board" specular="0" shininess="0"/>\n')
    geom = (f'   <geom name="calibration_board" type="box" size="0.001 {w / 2:.6g} {h / 2:.6g}" pos="{_f(offset)}" '
            f'material="calibration_board" contype="0" conaffinity="0" mass="0"/>\n')
    opening = f'<body name="{tool_body}" mocap="true"'
    start = xml.find(opening)
    if start < 0 or "</asset>" not in xml:
        raise ValueError(f"no mocap body {tool_body!r} (or no <asset>) in the model")
    line_end = xml.index("\n", start) + 1
    xml = xml[:line_end] + geom + xml[line_end:]
    return xml.replace(" </asset>", asset + " </asset>", 1)
