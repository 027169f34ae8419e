"""Each task's named choices import without its simulator, and are the ones its env checks."""

import subprocess
import sys
from pathlib import Path

import pytest

from replan_torch.checks import REPLAN_MODES, check_replan_mode

ROOT = Path(__file__).resolve().parents[1]
# Where a trainer finds each task's choices (envs.*.choices, envs.gym_choices).
LIGHT = {
    "envs.hole_reaching.choices": ("VARIANTS", "BOUNDS"),
    "envs.ball_catching": ("DOMAINS", "BOUNDS", "SHIFT_PARTS"),
    "envs.ball_catching.choices": ("DOMAINS", "BOUNDS", "SHIFT_PARTS"),
    "envs.gym_choices": ("VARIANTS", "ARM_TASK_IDS"),
    "replan_torch.checks": ("REPLAN_MODES",),
}


def test_the_choices_import_with_mujoco_and_gymnasium_blocked():
    imports = "\n".join(f"from {module} import {', '.join(names)}" for module, names in LIGHT.items())
    code = (
        "import sys\n"
        "sys.modules['mujoco'] = sys.modules['gymnasium'] = None  # an import of either raises ImportError\n"
        f"{imports}\n"
        "import envs.hole_reaching\n"  # the whole hole reaching task needs neither
        "print(DOMAINS[0], ARM_TASK_IDS[0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["pretrain", "Reacher-v5"]


def test_the_envs_check_their_own_choices():
    from envs import hole_reaching
    from envs.hole_reaching import choices, env

    assert env.VARIANTS is choices.VARIANTS is hole_reaching.VARIANTS
    assert env.BOUNDS is choices.BOUNDS is hole_reaching.BOUNDS
    pytest.importorskip("mujoco")
    from envs.ball_catching import choices as catch_choices
    from envs.ball_catching import env as catch_env

    assert catch_env.BOUNDS is catch_choices.BOUNDS
    assert [catch_env.make_domain(name) for name in catch_choices.DOMAINS]  # every domain is made
    assert set(catch_choices.SHIFT_PARTS) < set(catch_choices.DOMAINS)
    # The gymnasium arms' choices: tests/test_gym_replanning.py (importing gymnasium sets an
    # environment variable, which the isolation fixture would blame on this test).


def test_one_replan_mode_check():
    assert REPLAN_MODES == ("replace", "add") and all(check_replan_mode(mode) == mode for mode in REPLAN_MODES)
    with pytest.raises(ValueError, match=r"^replan_mode must be 'replace' or 'add', got 'swap'$"):
        check_replan_mode("swap")
