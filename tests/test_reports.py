"""The results pages build from tiny runs (numbers meaningless, every code path taken)."""

import dataclasses

from trainers.configs import experiments
from trainers.more import run_experiment


def _tiny(name: str, **changes):
    exp = experiments()[name]
    return [
        dataclasses.replace(c, n_samples=12, buffer_size=48, n_eval=12, sim_threads=1, **changes) for c in exp.configs
    ]


def test_table_tennis_page(tmp_path):
    from trainers import report_table_tennis

    run = tmp_path / "run"
    summary = run_experiment(_tiny("table_tennis", n_iterations=2), n_trials=1, out=run, workers=1)
    text = report_table_tennis.page(run, summary, "python trainers/more.py ...", "a tiny run", tmp_path)
    assert "| table_tennis/nonstationary-r2 | 3 |" in text and "claims, checked" in text
    assert (tmp_path / "table_tennis_curves.png").stat().st_size > 10_000
    assert (tmp_path / "table_tennis_paths_no-replanning.png").exists()


def test_ball_catching_page(tmp_path):
    from trainers import report_ball_catching

    run = tmp_path / "run"
    configs = [dataclasses.replace(c, n_iterations=2) for c in _tiny("ball_catching")]
    summary = run_experiment(configs, n_trials=1, out=run, workers=1)
    text = report_ball_catching.page(run, summary, "python trainers/more.py ...", "a tiny run", tmp_path)
    assert "| ball_catching/transfer-r2 | deploy | 3 |" in text and "step 3: most sensitive" in text
    assert (tmp_path / "ball_catching_policy.png").stat().st_size > 10_000
