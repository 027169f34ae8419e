"""The plan-time sweep's benchmark (``benchmarks/table_tennis_plan_time.py``) on a tiny case: it runs
a single plan at the asked time against the stored protocol run, stores what its page needs, and
the page is its stored data rendered (the same bytes again from ``--page``)."""

import json

import pytest

pytest.importorskip("mujoco")


def test_the_plan_time_sweep_runs_stores_and_renders_its_page(tmp_path):
    from benchmarks import table_tennis_plan_time as sweep
    from replan_torch.envs.table_tennis.env import plan_lead_at
    from replan_torch.envs.table_tennis.task import table_tennis_config
    from replan_torch.trainers.configs import configurations

    data, page = tmp_path / "data.json", tmp_path / "page.md"
    args = ["--leads", "0.36", "--trials", "1", "--iterations", "4", "--n-eval", "10"]
    sweep.main([*args, "--runs", str(tmp_path / "runs"), "--data", str(data), "--out", str(page)])
    stored = json.loads(data.read_text())
    (lead,) = stored["leads"].values()
    late = next(c for c in configurations(sweep.EXPERIMENT) if c.name == sweep.LATE)
    tt = table_tennis_config(late.task_config)
    assert lead["plan_at"] == pytest.approx(plan_lead_at(tt, 0.36), abs=1e-12)
    assert abs(lead["plan_at"] - 0.36) <= tt.camera_dt / 2 + 1e-9 and len(lead["trials"]) == 1
    assert len(lead["trials"][0]["mean_return"]) == 4
    t = stored["timing"]
    assert t["time_optimal"] < t["late_plan"] < t["first_plan"]
    text = page.read_text()
    assert f"| {lead['plan_at']:.3f} |" in text and f"- one plan at {lead['plan_at']:.3f} s:" in text
    sweep.main(["--page", "--data", str(data), "--out", str(page)])
    assert page.read_text() == text


def test_a_plan_time_without_the_single_plan_is_refused():
    from replan_torch.trainers.configs import TrialConfig

    with pytest.raises(ValueError, match="plan_lead sets the late single plan's time: it needs late_start true"):
        TrialConfig.make("table_tennis", name="x", n_plans=1, plan_lead=0.3)
    assert TrialConfig.make("table_tennis", name="x", n_plans=1, late_start=True, plan_lead=0.3).plan_lead == 0.3


def test_two_plan_times_at_one_camera_frame_are_refused(tmp_path):
    from benchmarks import table_tennis_plan_time as sweep

    with pytest.raises(SystemExit, match="put two plans at the same camera frame"):
        sweep.main(
            ["--leads", "0.45", "0.44", "--trials", "1", "--iterations", "4", "--data", str(tmp_path / "d.json")]
        )
    assert not (tmp_path / "d.json").exists()
