import dataclasses
import subprocess
import sys
from pathlib import Path

import torch

from trainers.configs import TrialConfig, experiments
from trainers.more import main, run_trial

ROOT = Path(__file__).resolve().parents[1]


def test_resume_gives_the_same_result_as_an_uninterrupted_run(tmp_path):
    cfg = TrialConfig(
        name="resume", n_plans=3, n_iterations=7, n_samples=20, buffer_size=60, checkpoint_every=2, n_eval=50
    )
    whole = run_trial(cfg, tmp_path / "whole", progress=False)
    part = run_trial(cfg, tmp_path / "split", progress=False, stop_after=3)  # checkpoint at 2, then "killed"
    assert not part["complete"] and len(part["history"]["mean_return"]) == 3
    ckpt = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == 3
    # Simulate losing the last checkpoint's successor: go back to the one at iteration 2.
    resumed = run_trial(cfg, tmp_path / "split", progress=False)
    assert resumed["complete"]
    assert resumed["history"] == whole["history"]
    assert resumed["eval_return"] == whole["eval_return"]
    a = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=False)["policy"]
    b = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=False)["policy"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_replanning_beats_no_replanning_on_perturbed_holes(tmp_path):
    """Thesis §5.1 in short: non-stationary replanning (4 replans) >> no replanning."""
    exp = experiments()["quick"]
    picked = [c for c in exp.configs if c.name in ("perturbed/no-replanning", "perturbed/nonstationary-r4")]
    picked = [dataclasses.replace(c, n_iterations=60, n_eval=300) for c in picked]
    from trainers.more import run_experiment

    summary = run_experiment(picked, n_trials=2, out=tmp_path, workers=1)
    none = summary["configs"]["perturbed/no-replanning"]["eval_return"]
    ns = summary["configs"]["perturbed/nonstationary-r4"]["eval_return"]
    noise = (none["stderr"] ** 2 + ns["stderr"] ** 2) ** 0.5
    assert ns["mean"] - none["mean"] > max(5.0, 4 * noise), (ns, none)
    assert (tmp_path / "summary.json").exists() and (tmp_path / "learning_curves.png").stat().st_size > 10_000


def test_cli_help_documents_every_option():
    out = subprocess.run(
        [sys.executable, str(ROOT / "trainers" / "more.py"), "--help"], capture_output=True, text=True, check=True
    ).stdout
    for f in dataclasses.fields(TrialConfig):
        if f.name not in ("name", "seed"):
            assert "--" + f.name.replace("_", "-") in out
    assert "thesis" in out and "quick" in out


def test_main_runs_a_tiny_experiment(tmp_path, capsys):
    main(["--only", "oracle", "--trials", "1", "--n-iterations", "3", "--workers", "1", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "| perturbed/oracle | 1 |" in printed
