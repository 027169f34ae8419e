"""What the MuJoCo ball scenes share: the physics header, the ball, and the sentinel that
makes MuJoCo's silent reset of an unstable simulation visible."""

from __future__ import annotations

# Far below the world: MuJoCo resets an unstable simulation to the model's default pose,
# so a ball found near here was reset, not simulated (see envs/mujoco_batch.py).
BALL_SENTINEL_Z = -100.0
# MuJoCo's ellipsoid fluid model (blunt drag, slender drag, angular drag, Kutta lift,
# Magnus lift). Its blunt drag is rho C A v^2 without the usual 1/2, so a sphere's
# C_d = 0.47 is 0.235 here (the default 0.5 decelerates a 6 m/s ball twice as fast as air
# does), and its Magnus force rho C V (w x v) with C = 3/8 matches the lift of a spinning
# ball, 1/2 rho A C_L v^2 with C_L ~ r w / v.
BALL_FLUIDCOEF = "0.235 0.25 1.5 1.0 0.375"


def scene_header(name: str, timestep: float, integrator: str = "implicitfast") -> str:
    """The opening of a ball scene: SPEC §6.2's physics (implicitfast, elliptic cones, air)
    and the look of the pictures."""
    return f"""<mujoco model="{name}">
<compiler angle="radian" inertiafromgeom="true"/>
<option timestep="{timestep}" integrator="{integrator}" cone="elliptic" density="1.2" viscosity="1.8e-5"
 gravity="0 0 -9.81"/>
<visual><global offwidth="1280" offheight="960"/><headlight ambient="0.35 0.35 0.35"/></visual>
<asset><texture type="skybox" builtin="gradient" rgb1="0.75 0.8 0.88" rgb2="0.3 0.32 0.38" width="64"
 height="64"/></asset>"""


def ball_xml(radius: float, mass: float) -> str:
    """The ball: a free body whose default position is the sentinel far below the world."""
    return f"""<body name="ball" pos="0 0 {BALL_SENTINEL_Z}">
<freejoint name="ball"/>
<geom name="ball" type="sphere" size="{radius}" mass="{mass}" shellinertia="true"
 fluidshape="ellipsoid" fluidcoef="{BALL_FLUIDCOEF}" rgba="1 0.55 0 1"/>
</body>"""
