"""The MuJoCo scene of the ball catching task (thesis §5.4; SPEC §6.3), written as MJCF.

A floor-mounted WAM on a pedestal holds a round cup (a disc floor and a ring of
:data:`CUP_STAVES` thin staves) on its last link; a thrower stands about 3 m in front of it
(``+x``). The ball is the table tennis ball of :mod:`replan_torch.envs.ball_scene`, with the same air
model.

The cup's opening is round, of radius ``2 r`` (twice the ball's radius, as the thesis's
cup: 50 cm^2). Its contact with the ball is one of :data:`CUPS` (``CatchSceneConfig.cup_solref``;
the task's ``cup`` option), measured by :func:`replan_torch.envs.ball_catching.cup_restitution`
(a ball sent along the cup's axis onto its floor at the catch pose):

* ``"compliant"`` (the default), ``solref="0.015 0.08"``: ``e = 0.77-0.80`` at 1.5-5 m/s, the
  contact lasting 3.5-4 ms, the ball sinking 1.6-5.3 mm into the 1 cm wall. No measured
  restitution of a table tennis ball on a thin plastic or paper cup wall was found (searched:
  beer pong measurements, ball on thin plates and polymer walls; none gives a number). The most
  defensible cited figure is the ball's restitution on a *compliant* surface, the racket's
  rubber and sponge on its blade: 0.78 (Koç, ``RobotLearning/optimpoly``,
  ``include/player/constants.h``, ``CRR = 0.78``, fitted to the MPI Tübingen WAM's table tennis
  data; the same 0.78 is the racket contact of MPI-IS ``pam_mujoco``,
  ``src/recompute_state_after_contact.cpp``). A thin wall loses more than a thick plate (the
  restitution falls as the plate's thickness falls relative to the ball's diameter: "Prediction
  of Coefficient of Restitution for Impact Elastoplastic Spheres Considering Finite Plate
  Thickness", Chinese J. Mech. Eng., 2024), so a cup is no livelier than the hard block or the
  table (0.89, 0.88 below), and the compliant figure is the nearest cited one. The wall's
  compliance (its contact time) follows the one contact time published for this ball on a
  compliant surface, "about 3 ms" on a bat (Int. J. Advanced Robotic Systems,
  doi:10.5772/58526; unreferenced there): at ``e ~ 0.78`` this time constant gives 3.5-4 ms
  (``0.02 0.08``: 5 ms; ``0.002`` and below give erratic restitutions at this timestep).
* ``"hard"``, ``solref="0.02 0.04"``: ``e = 0.87-0.90`` at 1.5-6 m/s, contact 2.5 ms, the ball
  sinking 1-3 mm: the table tennis rules' figure for the ball on a steel block (dropped from
  305 mm it must bounce 240-260 mm, ``e ~ 0.89-0.92``; ITTF Technical Leaflet T3, B.7), the
  liveliest surface there is. The runs stored before the compliant cup became the default were
  made with it.

Softer time constants let the ball sink through the wall. A cup does not keep every ball it
receives: the ball may bounce out, as from a real one; the env reports how often
(``bounced_out``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from replan_torch.robots.wam import WAMParams, wam_actuators_xml, wam_body_xml

from ..ball_scene import ball_xml, scene_header
from .choices import CUPS

CUP_STAVES = 16

CUP_WALLS = ("cup_floor", *(f"cup_wall_{i:02d}" for i in range(CUP_STAVES)))


@dataclass(frozen=True)
class CatchSceneConfig:
    """Geometry and contact constants of the scene."""

    robot_base: tuple[float, float, float] = (0.0, 0.0, 0.6)  # on a pedestal
    thrower: tuple[float, float, float] = (3.0, 0.0, 1.3)
    ball_radius: float = 0.02
    ball_mass: float = 0.0027
    cup_half_width: float = 0.04  # the opening's inner radius: twice the ball's radius
    cup_depth: float = 0.08
    cup_wall: float = 0.005  # half-thickness of the plates
    cup_offset: float = 0.03  # the cup's floor along the end-effector's z axis
    cup_solref: str = CUPS["compliant"]  # e ~ 0.78, the cited figure nearest a cup's (module docstring; CUPS)
    cup_solimp: str = "0.9 0.95 0.001"  # MuJoCo's default
    timestep: float = 0.0005
    # The joint stops at the WAM's own ranges (the +-10 degree box has none: the servo brakes
    # there): stiff, critically damped, time constant 4 simulation steps.
    stop_solref: str = "0.002 1"

    @property
    def opening_offset(self) -> float:
        """The centre of the cup's opening along the end-effector's z axis."""
        return self.cup_offset + self.cup_wall + self.cup_depth


def cup_xml(cfg: CatchSceneConfig) -> str:
    """The cup in the end-effector frame, opening along ``+z``; sites at its floor and opening."""
    a, h, t, c = cfg.cup_half_width, cfg.cup_depth, cfg.cup_wall, cfg.cup_offset
    wall_z = c + t + h / 2
    rgba = 'rgba="0.85 0.85 0.9 0.8"'
    parts = [
        f'<geom name="cup_floor" type="cylinder" size="{a + 2 * t:.4g} {t:.4g}" pos="0 0 {c:.4g}" mass="0.05" {rgba}/>'
    ]
    half = (a + 2 * t) * math.tan(math.pi / CUP_STAVES) + 0.0005  # the staves overlap at their edges
    for i in range(CUP_STAVES):
        phi = 2 * math.pi * i / CUP_STAVES
        x, y = (a + t) * math.cos(phi), (a + t) * math.sin(phi)
        parts.append(
            f'<geom name="cup_wall_{i:02d}" type="box" size="{t:.4g} {half:.4g} {h / 2:.4g}" '
            f'pos="{x:.5g} {y:.5g} {wall_z:.4g}" euler="0 0 {phi:.6g}" mass="{0.08 / CUP_STAVES:.4g}" {rgba}/>'
        )
    parts += [
        f'<site name="cup_floor" pos="0 0 {c + t:.4g}" size="0.004"/>',
        f'<site name="cup_opening" pos="0 0 {cfg.opening_offset:.4g}" size="0.004"/>',
    ]
    return "".join(parts)


def ball_catching_mjcf(cfg: CatchSceneConfig | None = None, wam: WAMParams | None = None, part: str = "full") -> str:
    """``"full"``: the WAM with its cup, the ball and a (visual) thrower; ``"ball"``: the
    ball alone (its flight before the arm moves; nothing to touch there)."""
    if part not in ("full", "ball"):
        raise ValueError(f"part must be 'full' or 'ball', got {part!r}")
    cfg = cfg or CatchSceneConfig()
    wam = wam or WAMParams()
    robot = actuators = sensors = pairs = ""
    if part == "full":
        bx, by, bz = cfg.robot_base
        robot = wam_body_xml(
            wam,
            mount="floor",
            tool=cup_xml(cfg),
            pos=cfg.robot_base,
            gravcomp=True,
            limit_solref=cfg.stop_solref,
            gravity_in_limits=True,
        )
        robot += f'\n<geom name="pedestal" type="cylinder" size="0.12 {bz / 2:.4g}" pos="{bx} {by} {bz / 2:.4g}"/>'
        actuators = f"<actuator>\n{wam_actuators_xml(wam, ctrl_limited=False)}\n</actuator>"
        # Each joint's motor torque (servo plus gravity compensation, bounded by the torque limit)
        # and its joint-limit constraint torque: what the joint's structure carries.
        torques = "".join(f'<jointactuatorfrc name="torque{i + 1}" joint="j{i + 1}"/>' for i in range(7))
        torques += "".join(f'<jointlimitfrc name="stop{i + 1}" joint="j{i + 1}"/>' for i in range(7))
        sensors = (
            '<sensor><framepos name="opening_pos" objtype="site" objname="cup_opening"/>'
            '<framezaxis name="cup_axis" objtype="site" objname="cup_opening"/>'
            f'<framepos name="floor_pos" objtype="site" objname="cup_floor"/>{torques}'
            # Whether the ball touches the cup (its only contacts are the cup's pairs): sensor 23.
            '<contact name="ball_contact" geom1="ball" data="found" num="1"/></sensor>'
        )
        pairs = "".join(
            f'<pair geom1="ball" geom2="{g}" solref="{cfg.cup_solref}" solimp="{cfg.cup_solimp}"/>' for g in CUP_WALLS
        )
    tx, ty, tz = cfg.thrower
    return f"""{scene_header(f"ball_catching_{part}", cfg.timestep)}
<default><geom contype="0" conaffinity="0" rgba="0.45 0.45 0.5 1"/></default>
<worldbody>
<light pos="1.5 0 4" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
<geom name="floor" type="plane" size="4 3 0.1" rgba="0.85 0.85 0.8 1"/>
<geom name="thrower" type="capsule" fromto="{tx + 0.1} {ty} 0 {tx + 0.1} {ty} {tz - 0.1}" size="0.12"
 rgba="0.2 0.6 0.2 1"/>
{robot}
{ball_xml(cfg.ball_radius, cfg.ball_mass)}
</worldbody>
<contact>{pairs}</contact>
{actuators}
{sensors}
</mujoco>"""
