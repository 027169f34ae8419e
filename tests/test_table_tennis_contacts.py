"""The table tennis ball's contacts: the measured contacts' bounce model, its figures and its
convergence, and the default contacts (the stored runs') left as they were."""

from dataclasses import replace

import numpy as np
import pytest

from benchmarks.table_tennis_contacts import (
    CANNON_POS,
    CANNON_VEL,
    DEFAULT,
    MEASURED,
    _world_spin,
    convergence,
    launches,
    racket_contact,
    reference,
    soft_against_model,
    spin_effect,
    touch_times,
)
from replan_torch.envs.table_tennis.physics import POS, QUAT, SPIN, VEL, BallFlight, rebound
from replan_torch.envs.table_tennis.scene import SceneConfig, table_tennis_mjcf

R, SHELL = 0.02, 0.4  # the ball's radius; a thin shell, I = 2/3 m r^2


def _nakashima(v, w, mu, e, r):
    """Nakashima et al. (ACC 2010) in their own matrix form, transcribed independently of
    :func:`rebound`: ``v' = diag(1 - a, 1 - a, -e) v + a r S w``, ``w' = -(3 a / 2 r) S v +
    diag(1 - 3a/2, 1 - 3a/2, 1) w`` with ``a = mu (1 + e) |vz| / |v_T|`` (``v_T`` the contact
    point's tangential velocity), rolling (``a = 2/5``) where ``1 - 5/2 mu (1 + e) |vz| / |v_T| <= 0``."""
    S = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    vt = np.array([v[0] - r * w[1], v[1] + r * w[0]])
    a = mu * (1 + e) * abs(v[2]) / np.linalg.norm(vt)
    if 1 - 2.5 * mu * (1 + e) * abs(v[2]) / np.linalg.norm(vt) <= 0:
        a = 0.4
    v2 = np.diag([1 - a, 1 - a, -e]) @ v + a * r * S @ w
    w2 = -(3 * a / (2 * r)) * S @ v + np.diag([1 - 1.5 * a, 1 - 1.5 * a, 1.0]) @ w
    return v2, w2


def test_rebound_is_nakashimas_model_and_keeps_its_invariants():
    rng = np.random.default_rng(0)
    v = rng.normal(0, 3, (400, 3))
    v[:, 2] = -np.abs(v[:, 2]) - 0.5
    w = rng.normal(0, 200, (400, 3))
    v2, w2 = rebound(v, w, 0.9, 0.25, R, SHELL)
    for i in range(0, 400, 7):
        ev, ew = _nakashima(v[i], w[i], 0.25, 0.9, R)
        np.testing.assert_allclose(v2[i], ev, atol=1e-12)
        np.testing.assert_allclose(w2[i], ew, atol=1e-9)
    # The impulse acts at the contact point: the angular momentum about it is kept (per unit mass:
    # r n x v + (I / m) w), and no energy is gained.
    n, inertia = np.array([0.0, 0.0, 1.0]), 2 / 3 * R**2
    momentum = lambda v_, w_: R * np.cross(n, v_) + inertia * w_  # noqa: E731
    np.testing.assert_allclose(momentum(v2, w2), momentum(v, w), atol=1e-12)
    energy = lambda v_, w_: (v_**2).sum(1) + inertia * (w_**2).sum(1)  # noqa: E731
    assert (energy(v2, w2) <= energy(v, w) + 1e-12).all()
    # Rolling: the contact point's slip ends at zero; sliding: the tangential change is mu (1 + e) |vz|.
    slip = np.stack([v2[:, 0] - R * w2[:, 1], v2[:, 1] + R * w2[:, 0]], 1)
    before = np.stack([v[:, 0] - R * w[:, 1], v[:, 1] + R * w[:, 0]], 1)
    rolling = 0.4 * np.linalg.norm(before, axis=1) <= 0.25 * 1.9 * np.abs(v[:, 2])
    assert 20 < rolling.sum() < 380  # both regimes drawn
    np.testing.assert_allclose(slip[rolling], 0.0, atol=1e-12)
    change = np.linalg.norm(v2[~rolling, :2] - v[~rolling, :2], axis=1)
    np.testing.assert_allclose(change, 0.25 * 1.9 * np.abs(v[~rolling, 2]), rtol=1e-12)
    with pytest.raises(ValueError, match="restitution"):
        rebound(v, w, 1.2, 0.25, R, SHELL)
    with pytest.raises(ValueError, match="shape"):
        rebound(v, w[:, :2], 0.9, 0.25, R, SHELL)


def test_the_flight_bounces_by_the_model_whatever_the_spin_and_orientation():
    """The env's flight (:class:`BallFlight`) against the reference (the model applied at the touch,
    found and flown independently), just after the bounce, for back, top and side spin given in
    rotated body frames (MuJoCo keeps a free body's spin in its own frame); and the model's physics
    at the launcher's speeds: the bounce slides, so the spin barely moves the outgoing vx."""
    sc = MEASURED
    spins = np.array([[0, -150, 0], [0, -60, 0], [0, 0, 0], [0, 60, 0], [0, 150, 0], [80, 0, 0], [0, 0, 120]], float)
    start = np.repeat(launches(1, spin_std=0.0), len(spins), axis=0)
    start[:, POS], start[:, VEL] = CANNON_POS, CANNON_VEL
    rng = np.random.default_rng(2)
    quat = rng.standard_normal((len(spins), 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    start[:, QUAT] = quat
    for i, q in enumerate(quat):  # the world's spins, in each ball's own frame
        w, u = q[0], -q[1:]
        t = 2 * np.cross(u, spins[i])
        start[i, SPIN] = spins[i] + w * t + np.cross(u, t)
    flight = BallFlight(table_tennis_mjcf(sc, part="ball"), 0.002, 0.01, margin=0.02, nthread=1)
    path, bad, windows = flight.run(start, 50)
    assert not bad.any() and (windows == 1).all()
    k = touch_times(path)
    ours = path[np.arange(len(spins)), k]
    ref, touch = reference(sc, start, ours[:, 0])
    assert ((ours[:, 0] - touch > 0) & (ours[:, 0] - touch <= 0.002 + 1e-12)).all()  # the first sample after
    np.testing.assert_allclose(ours[:, VEL], ref[:, VEL], atol=2e-4)
    # The spins in the world's frame (the flight's orientation is interpolated, a sphere's acts on nothing).
    world = lambda states: np.array([_world_spin(x) for x in states])  # noqa: E731
    np.testing.assert_allclose(world(ours), world(ref), atol=0.15)  # frames 10 ms apart: spin linear
    np.testing.assert_allclose(ours[:, POS], ref[:, POS], atol=2e-6)
    vx = ours[:5, 8]
    assert np.ptp(vx) < 0.05  # (the Magnus force before it too); the earlier contact: 0.39 m/s for +-60 rad/s
    assert ours[2, 8] < CANNON_VEL[0] - 1.0  # sliding friction took ~mu (1 + e) |vz| ~ 1.4 m/s
    assert np.ptp(spin_effect(DEFAULT)) > 0.2  # what the default MuJoCo contact makes of +-60 rad/s


def test_the_bounce_is_converged():
    """Launcher balls 150 ms after their table bounce, flown by the env (RK4 at 40 ms, the touch a
    root of the interpolant, the impulse) against a reference at 0.025 ms: within 1 mm median and
    3 mm max (the brief), in fact within a tenth of a millimetre."""
    d = convergence(MEASURED, 16)
    assert np.median(d) < 1e-3 and d.max() < 3e-3
    assert d.max() < 1e-4


def test_mujoco_soft_contact_trades_restitution_for_friction():
    """Why the bounce is an impulse: with MuJoCo's soft contact (elliptic cone, 0.68 ms, Coulomb
    0.25) a friction weak enough to leave the restitution alone misses the model's outgoing
    velocity by ~1 m/s, and one stiff enough to meet it lowers the restitution with the spin."""
    lo, hi, dv, _ = soft_against_model(0.01, n=12)
    assert hi - lo < 0.01 and dv > 0.8
    lo, hi, dv, _ = soft_against_model(0.0005, n=12)
    assert dv < 0.2 and hi < 0.85 and hi - lo > 0.02


def test_the_whole_scenes_table_contact_stands_in_for_the_impulse():
    """Where the scene of the measured contacts is stepped as a whole at 0.5 ms, its MuJoCo table
    contact approximates the impulse's bounce: 150 ms after it within 25 mm of it for the nominal
    ball, 35 mm with spin up to 90 rad/s (the default contact: 45 mm)."""
    import mujoco

    from replan_torch.envs.mujoco_batch import BatchedMuJoCo

    sc = MEASURED
    flight = BallFlight(table_tennis_mjcf(sc, part="ball"), 0.002, 0.01, nthread=1)
    start = np.repeat(launches(1, spin_std=0.0), 7, axis=0)
    start[:, POS], start[:, VEL] = CANNON_POS, CANNON_VEL
    start[:, 12] = np.linspace(-90, 90, 7)
    path, _, _ = flight.run(start, 60)
    k = int(touch_times(path)[3]) + 75
    gaps = []
    for cfg in (sc, DEFAULT):
        sim = BatchedMuJoCo(mujoco.MjModel.from_xml_string(table_tennis_mjcf(cfg, part="ball")), nthread=1)
        gaps.append(np.linalg.norm(sim.run(start, nstep=k * 4).final[:, POS] - path[:, k, POS], axis=1))
    assert gaps[0][3] < 0.025 and gaps[0].max() < 0.035 < gaps[1].max()


@pytest.mark.parametrize("speed", [5.0, 10.0, 20.0])
def test_the_racket_contact_lasts_about_3_ms_and_stops_the_ball(speed):
    """The racket's contact at the full scene's 0.5 ms: ~3 ms at every speed (the only figure
    found), a rigidly held paddle's restitution 0.8-0.9, no ball through it even at 20 m/s."""
    e, duration, depth = racket_contact(SceneConfig().racket_solref, speed, 0.0005)
    assert 2.8 <= duration <= 3.4
    assert 0.8 < e < 0.9
    assert depth < 1000 * (SceneConfig().paddle_half_thickness + SceneConfig().ball_radius)  # back in front (mm)


def test_impulse_figures_are_read_from_the_scene_and_checked():
    sc = SceneConfig.measured(table_restitution=0.8, table_friction=0.1)
    flight = BallFlight(table_tennis_mjcf(sc, part="ball"), 0.002, 0.01, nthread=1)
    assert list(flight.impulse.values()) == [(0.8, 0.1)] and abs(flight.shell - 0.4) < 1e-12
    assert not BallFlight(table_tennis_mjcf(DEFAULT, part="ball"), 0.002, 0.01, nthread=1).impulse
    bad = table_tennis_mjcf(replace(sc, table_restitution=1.5), part="ball")
    with pytest.raises(ValueError, match="restitution"):
        BallFlight(bad, 0.002, 0.01, nthread=1)


def test_the_default_contacts_are_the_stored_runs_and_measured_ones_a_choice():
    """The default scene is the stored runs' (MuJoCo's contact, SPEC §6.2's, no impulse, the
    pair's friction MuJoCo's default and left out of the MJCF); :meth:`SceneConfig.measured` gives
    the measured contacts, whose fields a change overrides."""
    import mujoco

    assert not DEFAULT.table_impulse and DEFAULT == SceneConfig()
    assert (DEFAULT.table_solref, DEFAULT.table_solreffriction) == ("0.064 0.02", "0.01 1")
    ball = table_tennis_mjcf(DEFAULT, part="ball")
    assert "<custom>" not in ball and "friction=" not in ball.replace("solreffriction=", "")
    model = mujoco.MjModel.from_xml_string(ball)
    np.testing.assert_array_equal(model.pair_friction[0], [1.0, 1.0, 0.005, 0.0001, 0.0001])  # MuJoCo's default
    assert (MEASURED.table_impulse, MEASURED.table_restitution, MEASURED.table_friction) == (True, 0.907, 0.25)
    assert (MEASURED.table_solref, MEASURED.table_solreffriction) == ("0.064 0.022", "0.008 1")
    assert SceneConfig.measured(table_friction=0.3) == replace(MEASURED, table_friction=0.3)
    friction = mujoco.MjModel.from_xml_string(table_tennis_mjcf(MEASURED, part="full")).pair_friction
    assert friction[0, 0] == 0.25  # the ball-table pair, first in the contact list


def test_the_contacts_option_reaches_the_scene():
    """``contacts="measured"`` of a trial gives the env's configuration the measured contacts' scene
    (whose MJCF, as ``prepare`` writes it, bounces the flights on the table by the impulse; an env
    built from it is ~20 s of planning; the task's default), ``"mujoco"`` ``TableTennisConfig``'s own;
    the option is checked."""
    from replan_torch.envs.table_tennis import TableTennisConfig
    from replan_torch.envs.table_tennis.task import table_tennis_config
    from replan_torch.trainers.configs import TrialConfig

    assert TrialConfig.make("table_tennis", n_plans=1).task_config.contacts == "measured"
    base = TrialConfig.make("table_tennis", n_plans=1, sim_threads=1, contacts="mujoco", camera="drawn")
    assert table_tennis_config(base.task_config) == TableTennisConfig()
    measured = base.replace(contacts="measured")
    assert table_tennis_config(measured.task_config) == TableTennisConfig(scene=MEASURED)
    camera = table_tennis_config(measured.replace(camera="lab").task_config)
    assert camera.scene == MEASURED and camera.camera == "lab"
    cfg = table_tennis_config(measured.task_config)
    flight = BallFlight(table_tennis_mjcf(cfg.scene, cfg.wam, part="ball"), 0.002, 0.01, nthread=1)
    assert list(flight.impulse.values()) == [(0.907, 0.25)]
    with pytest.raises(ValueError, match="contacts must be one of 'mujoco', 'measured'"):
        base.replace(contacts="soft")
