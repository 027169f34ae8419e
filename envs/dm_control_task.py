"""dm_control's reacher as a task of the registry (:mod:`replan_torch.tasks`): a step-based env.

The env (:class:`~replan_torch.envs.dm_control_reacher.ReacherSteps`, TorchRL's ``DMControlEnv``)
takes one TorchRL step per control step; the trainer runs the policy through the env's
action-chunk actor and makes the collected steps into MORE's planning segments. The
``dm-control`` extra installs dm_control.
"""

from __future__ import annotations

from replan_torch.tasks import Experiment, Task

from .dm_control_choices import EPISODE_STEPS


class DMControlReacherTask(Task):
    """dm_control's reacher: a planar 2-joint arm reaching a random target."""

    name = "dm_control"
    extras = {"dm-control": ("dm_control",)}  # the extra by its normalised name: pip 23.2 ignores ".[dm_control]"

    def label(self, options) -> str:
        return "dm_control reacher"

    def check(self, cfg) -> None:
        if EPISODE_STEPS % cfg.n_plans:
            raise ValueError(
                f"n_plans must divide dm_control's {EPISODE_STEPS} control steps an episode, got {cfg.n_plans}"
            )

    def make_env(self, cfg, n_envs, seed, trial_seeds=None, threads=None):
        from .dm_control_reacher import ReacherSteps

        return ReacherSteps(n_envs, cfg.n_plans, seed=seed)

    def outcomes(self, last) -> dict[str, float]:
        from .outcomes import distance_outcomes

        return distance_outcomes(last)

    def experiments(self) -> dict[str, Experiment]:
        return {
            "dm_control": Experiment(
                _dm_control(4, n_iterations=50, n_samples=30, buffer_size=300, gamma=0.99, n_eval=100),
                n_trials=6,  # enough pairs by seed for the paired t-test (replan_torch.pages.verdict)
                description="dm_control's reacher (the policy an action-chunk actor on TorchRL's DMControlEnv, one "
                "TorchRL step per control step): no replanning vs stationary (replacement) and non-stationary "
                "(addition) with 4 replans; 6 trials x 50 iterations x 30 episodes (last 300 kept)",
            ),
        }


def _dm_control(replans: int, **common) -> list[dict]:
    """No replanning against stationary replanning (by replacement) and non-stationary
    replanning (by addition)."""
    base = {"task": "dm_control", "init_std": 0.5, **common}
    r = replans
    return [
        dict(base, name="no-replanning", n_plans=1),
        dict(base, name=f"stationary-r{r}", n_plans=r + 1, stationary=True),
        dict(base, name=f"nonstationary-r{r}-add", n_plans=r + 1, replan_mode="add"),
    ]


TASK = DMControlReacherTask()
