"""Configurations stored flat: written by to_dict, read back by from_dict, also in the format of earlier versions.

Runs and checkpoints of earlier versions stored every task's options side by side (those of
other tasks at their defaults, the MuJoCo tasks' ``variant`` their own name): they still read,
resume and make their pages.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from replan_torch.trainers.checkpoints import load_checkpoint, save_checkpoint
from replan_torch.trainers.configs import TrialConfig, task_of
from replan_torch.trainers.more import run_trial

ROOT = Path(__file__).resolve().parents[1]
# What an earlier version stored of every configuration beside its own task's options.
OLD_FIELDS = {
    "task": "hole_reaching", "variant": "perturbed", "oracle": False, "domain": "pretrain", "trace": "auto",
    "late_start": False, "filter_accel_std": 0.0, "limits": "default", "bound": "auto", "env_id": "Reacher-v5",
    "features": "default", "scan_points": 48, "feature_dim": 3, "encoder_every": 20, "predictor_flights": 6000,
    "predictor_steps": 3000,
}  # fmt: skip


def _stored_configs():
    for path in sorted((ROOT / "results").rglob("summary.json")):
        for name, s in json.loads(path.read_text())["configs"].items():
            yield f"{path.parent.relative_to(ROOT)}:{name}", s["config"]


@pytest.mark.parametrize("where, config", list(_stored_configs()), ids=[w for w, _ in _stored_configs()])
def test_every_stored_configuration_reads_back(where, config):
    cfg = TrialConfig.from_dict(config, strict=False)
    flat, defaults = cfg.to_dict(), TrialConfig.make(config["task"]).to_dict()
    # Every option with the value stored; one the run predates, at the value it had then (the task's
    # stored_defaults: a default changed since) or else at its default.
    then = defaults | dict(task_of(config["task"]).stored_defaults)
    assert flat == {k: config.get(k, then[k]) for k in flat}, where
    assert TrialConfig.from_dict(flat) == cfg  # and its own form reads back strictly


def test_a_flat_dict_round_trips_and_a_foreign_option_is_refused():
    cfg = TrialConfig.make("table_tennis", name="tt", n_plans=3, trace="off", limits="strict")
    assert TrialConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.trace == "off" and cfg.task_config.limits == "strict"
    with pytest.raises(ValueError, match="oracle is an option of the hole_reaching task, not of table_tennis"):
        TrialConfig.from_dict(cfg.to_dict() | {"oracle": True})
    old = OLD_FIELDS | cfg.to_dict() | {"variant": "table_tennis"}  # an earlier version's record of it
    assert TrialConfig.from_dict(old, strict=False) == cfg


def test_a_checkpoint_of_the_earlier_flat_format_resumes(tmp_path):
    cfg = TrialConfig.make("hole_reaching", name="old", n_plans=2, n_iterations=5, n_samples=10, buffer_size=30,
                           checkpoint_every=3, n_eval=10)  # fmt: skip
    whole = run_trial(cfg, tmp_path / "whole", progress=False)
    run_trial(cfg, tmp_path / "old", progress=False, stop_after=3)
    state = load_checkpoint(tmp_path / "old")
    assert state["iteration"] == 3
    state["config"] = OLD_FIELDS | cfg.to_dict()  # as an earlier version wrote it
    save_checkpoint(state, tmp_path / "old")
    resumed = run_trial(cfg, tmp_path / "old", progress=False)
    assert resumed["history"] == whole["history"] and resumed["eval_return"] == whole["eval_return"]
    assert torch.equal(
        torch.load(tmp_path / "old" / "checkpoint.pt", weights_only=False)["policy"]["module.bias"],
        torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=False)["policy"]["module.bias"],
    )
