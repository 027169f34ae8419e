"""What the trainer tells a user: missing extras before anything runs, a worker's failure, Ctrl-C,
a rerun, --seed, --help and errors, the one-trial table."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from replan_torch.trainers import extras, jobs
from replan_torch.trainers.checkpoints import load_checkpoint
from replan_torch.trainers.configs import TrialConfig
from replan_torch.trainers.more import main
from replan_torch.trainers.summary import results_table

ROOT = Path(__file__).resolve().parents[1]
TRAINER = [sys.executable, str(ROOT / "trainers" / "more.py")]
TINY = ["--trials", "2", "--n-iterations", "3", "--n-samples", "6", "--buffer-size", "12", "--n-eval", "6"]


def _missing(name):
    def installed(module: str) -> bool:
        return module != name

    return installed


def test_a_missing_extra_is_one_line_before_any_worker_starts(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(extras, "_installed", _missing("tensorboard"))
    with pytest.raises(SystemExit) as stop:
        main(["--only", "oracle", *TINY, "--workers", "2", "--logger", "tensorboard", "--out", str(tmp_path)])
    message = str(stop.value.code)
    assert "--logger tensorboard needs the tensorboard extra" in message
    assert "pip install -e '.[tensorboard]'" in message and "\n" not in message
    assert not any(tmp_path.rglob("seed*"))  # no trial was set up


def test_every_extra_the_trainer_names_is_one_of_the_package_by_its_normalised_name():
    """The install line a missing extra prints must install it: pip 23.2 ignores ``.[dm_control]``
    where the package provides ``dm-control`` (its metadata's normalised name), so each name must
    be one the installed package's metadata provides, as it spells it."""
    from importlib.metadata import metadata

    from replan_torch import tasks

    provided = set(metadata("replan-torch").get_all("Provides-Extra"))
    named = set(extras.EXTRA_PACKAGES) | {e for task in tasks.tasks().values() for e in task.extras}
    assert named <= provided and "dm-control" in named


@pytest.mark.parametrize(
    ("task", "extra", "module"),
    [("table_tennis", "robots", "mujoco"), ("gym", "gym", "gymnasium"), ("dm_control", "dm-control", "dm_control")],
)
def test_a_task_without_its_extra_is_named(task, extra, module, tmp_path, monkeypatch):
    monkeypatch.setattr(extras, "_installed", _missing(module))
    cfg = TrialConfig.make(task)
    with pytest.raises(extras.ExtraMissing, match=rf"needs the {extra} extra \({module} not installed\)"):
        extras.check_extras([cfg])
    with pytest.raises(extras.ExtraMissing, match="--backend ray needs the distributed extra"):
        monkeypatch.setattr(extras, "_installed", _missing("ray"))
        extras.check_extras([TrialConfig.make("hole_reaching")], backend="ray")


def exits_in_the_worker(job):
    """A job that fails the way a missing package used to, inside the worker process."""
    raise SystemExit("trainers/more.py: error: --logger tensorboard needs the tensorboard extra")


def test_a_failure_in_a_worker_ends_the_run_with_its_message(tmp_path):
    cfgs = [
        TrialConfig.make("hole_reaching", name="tiny/a", n_plans=2, n_iterations=2),
        TrialConfig.make("hole_reaching", name="tiny/b", n_plans=2, n_iterations=2),
    ]
    outcome = {}

    def run():
        try:
            jobs.run_experiment(cfgs, 1, tmp_path, exits_in_the_worker, workers=2, batch_trials="false")
        except Exception as err:  # noqa: BLE001 - the test looks at what came out
            outcome["error"] = err

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout=240)
    assert not thread.is_alive(), "the run hung after a worker failed"
    err = outcome["error"]
    assert isinstance(err, jobs.JobFailed)
    assert "SystemExit: trainers/more.py: error: --logger tensorboard needs the tensorboard extra" in str(err)
    assert "seed 0" in str(err)


@pytest.mark.skipif(not hasattr(os, "killpg"), reason="needs process groups to send Ctrl-C to the workers too")
@pytest.mark.parametrize("stop", ["ctrl-c", "kill"])
def test_a_stop_is_one_line_keeps_every_iteration_and_the_rerun_says_it_resumes(tmp_path, stop):
    """Ctrl-C reaches the trainer and its workers (a terminal's process group); ``kill <pid>``
    (SIGTERM) reaches the trainer alone, the only way to stop a run in the background."""
    args = ["--only", "no-replanning", "--trials", "2", "--workers", "2", "--n-iterations", "400"]
    args += ["--checkpoint-every", "5", "--n-samples", "10", "--buffer-size", "20", "--n-eval", "10"]
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*TRAINER, *args, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a group of its own, so that SIGINT reaches it and its workers as a terminal's would
    )
    trial = out / "perturbed" / "no-replanning" / "seed0" / "checkpoint.pt"
    deadline = time.monotonic() + 180
    while not trial.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    if stop == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "Traceback" not in err
    last = [line for line in err.replace("\r", "\n").splitlines() if line.strip()][-1]
    assert last.startswith("trainers/more.py: interrupted at ") and "rerun the same command to resume" in last
    # The workers stopped between iterations and checkpointed there: every iteration logged is in a checkpoint.
    for seed in trial.parents[1].glob("seed*"):
        csv = seed / "metrics" / "scalars" / "mean_return.csv"
        if not csv.exists():  # a trial that had not begun
            continue
        rows = csv.read_text().splitlines()[1:]  # after the header
        assert load_checkpoint(seed)["iteration"] == len(rows), seed.name
    # --n-iterations is not part of a trial's identity: a shorter rerun resumes the same trials and finishes them.
    reached = max(
        load_checkpoint(d)["iteration"] for d in trial.parents[1].glob("seed*") if (d / "checkpoint.pt").exists()
    )
    rerun = subprocess.run(
        [*TRAINER, *args, "--n-iterations", str(reached + 2), "--out", str(out)], capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert rerun.returncode == 0, rerun.stderr
    assert f"resuming {out}: " in rerun.stdout


def test_seed_sets_the_first_trials_seed(tmp_path):
    summary = main(["--only", "oracle", *TINY, "--workers", "1", "--seed", "7", "--out", str(tmp_path)])
    assert summary["configs"]["perturbed/oracle"]["seeds"] == [7, 8]
    assert (tmp_path / "perturbed" / "oracle" / "seed8").is_dir()
    assert json.loads((tmp_path / "summary.json").read_text())["experiment"] == "quick"


def test_a_finished_rerun_says_so(tmp_path, capsys):
    argv = ["--only", "oracle", *TINY, "--workers", "1", "--out", str(tmp_path)]
    main(argv)
    capsys.readouterr()
    main(argv)
    assert f"{tmp_path} is complete (2 trials at their last iteration)" in capsys.readouterr().out


def test_help_speaks_to_users_and_has_examples():
    text = subprocess.run([*TRAINER, "--help"], capture_output=True, text=True, check=True).stdout
    assert "examples:" in text and "--seed" in text
    for shorthand in ("SPEC", "issue", " rho", "trainers/batched.py"):
        assert shorthand not in text


def test_an_error_is_one_usage_line_with_a_suggestion():
    run = subprocess.run([*TRAINER, "--n-iteratons", "3"], capture_output=True, text=True)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("usage:")
    assert "did you mean --n-iterations?" in lines[1]


def test_a_one_trial_table_has_no_spread_and_no_nan():
    stat = {"mean": -1.5, "std": 0.0, "stderr": 0.0, "n": 1}
    none = {"mean": float("nan"), "std": 0.0, "stderr": 0.0, "n": 1}
    summary = {
        "configs": {
            "tt/a": {
                "config": {"n_plans": 1},
                "final_return": stat,
                "eval_return": stat,
                "eval": {"hit_rate": stat, "landing_error": none},
                "trial_wall_seconds": stat,
            }
        }
    }
    table = results_table(summary)
    assert "±" not in table and "nan" not in table
    assert "| tt/a | 1 | -1.500 | -1.500 | -1.500 | – |" in table


@pytest.mark.parametrize(
    ("experiment", "blocked", "extra"), [("table_tennis", "mujoco", "robots"), ("gym", "gymnasium", "gym")]
)
def test_without_mujoco_or_gymnasium_the_run_names_the_extra(experiment, blocked, extra, tmp_path):
    code = (
        f"import sys; sys.modules[{blocked!r}] = None\n"  # as if the package were not installed
        "from replan_torch.trainers.more import main\n"
        f"main(['--experiment', {experiment!r}, '--workers', '2', '--out', {str(tmp_path)!r}])\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1
    assert "Traceback" not in run.stderr
    assert f"needs the {extra} extra ({blocked}" in run.stderr and f"pip install -e '.[{extra}]'" in run.stderr
    assert not any(tmp_path.rglob("seed*"))


def test_a_ctrl_c_while_the_trainer_starts_is_one_line(tmp_path):
    """A Ctrl-C during the imports, before the run begins, ends in one line and status 130."""
    proc = subprocess.Popen([*TRAINER, "--out", str(tmp_path / "run")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    time.sleep(1.5)  # the arguments read, torch being imported
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert "Traceback" not in err
    assert proc.returncode == 130 and err.strip().splitlines()[-1].startswith("trainers/more.py: interrupted")


def test_a_resume_says_how_many_iterations_it_computes_again(tmp_path):
    from replan_torch.trainers.checkpoints import logged_iterations

    args = ["--only", "oracle", "--trials", "1", "--workers", "1", "--n-samples", "10", "--buffer-size", "20"]
    args += ["--n-eval", "10", "--checkpoint-every", "4", "--out", str(tmp_path / "run")]
    main([*args, "--n-iterations", "6"])
    trial = tmp_path / "run" / "perturbed" / "oracle" / "seed0"
    (trial / "checkpoint.pt").unlink()  # as if killed before the last checkpoint: the previous one is at 4
    (trial / "checkpoint.prev.pt").rename(trial / "checkpoint.pt")
    assert logged_iterations(trial) == 6 and load_checkpoint(trial)["iteration"] == 4
    from replan_torch.trainers import jobs

    cfgs = [TrialConfig.make("hole_reaching", name="perturbed/oracle", n_plans=1, oracle=True, n_iterations=6,
                             n_samples=10, buffer_size=20)]  # fmt: skip
    plan = jobs.plan_jobs(cfgs, 1, tmp_path / "run", 1, "false")
    said = jobs.describe_resume(tmp_path / "run", plan, jobs.resume_points(plan))
    assert said.endswith("4 of 6 trial-iterations done; 2 logged after the last checkpoints are computed again")
