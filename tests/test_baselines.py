"""The baselines against MORE (benchmarks/baselines): each learns on a small seeded case, starts
from MORE's initial policy on MORE's episodes, and the page is made from stored runs only."""

from __future__ import annotations

import copy
import json

import pytest
import torch

from benchmarks import baselines
from benchmarks.baselines import page as baselines_page
from benchmarks.baselines.__main__ import main

try:  # imported when the tests are collected: it sets PYGAME_HIDE_SUPPORT_PROMPT, which a test may not
    import gymnasium  # noqa: F401
except ImportError:
    pass

SETTING = {"lr": 1e-3, "clip": 0.2, "width": 32}


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread, as the benchmark runs (its small networks are several times slower on
    two threads of a busy machine); the caller's number restored."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _improvement(record: dict) -> float:
    """The mean return of the last 3 iterations over the first iteration's."""
    curve = record["return"]
    return sum(curve[-3:]) / 3 - curve[0]


@pytest.mark.parametrize(
    "method, task, iterations, n_samples, gain",
    [
        ("bbrl-ppo", "hole-perturbed", 15, 50, 15.0),
        ("mp3-ppo", "hole-perturbed", 15, 50, 15.0),
        ("cmaes", "hole-perturbed", 15, 50, 15.0),
        ("step-ppo", "reacher", 6, 10, 2.0),
    ],
)
def test_each_baseline_improves_on_a_small_seeded_case(method, task, iterations, n_samples, gain):
    setting = SETTING if baselines.METHODS[method].deep else baselines.CMAES_SETTING
    record = baselines.run(method, task, setting, 0, iterations=iterations, n_samples=n_samples, n_eval=16)
    assert len(record["return"]) == iterations and not record["complete"]
    assert _improvement(record) > gain, record["return"]
    assert all(0.0 <= s <= 1.0 for s in record["success"]) and 0.0 <= record["eval_success"] <= 1.0
    # the same seed gives the same run
    again = baselines.run(method, task, setting, 0, iterations=2, n_samples=n_samples, n_eval=16)
    assert again["return"] == record["return"][:2]


IMPROVING = {("bbrl-ppo", "hole-perturbed"), ("mp3-ppo", "hole-perturbed"), ("cmaes", "hole-perturbed"),
             ("step-ppo", "reacher")}  # fmt: skip


@pytest.mark.parametrize(
    "method, task",
    [(m, t) for m, method in baselines.METHODS.items() for t in method.tasks if (m, t) not in IMPROVING],
)
def test_every_method_runs_on_its_other_tasks(method, task):
    setting = SETTING if baselines.METHODS[method].deep else baselines.CMAES_SETTING
    record = baselines.run(method, task, setting, 1, iterations=2, n_samples=4, n_eval=4)
    assert len(record["return"]) == 2 and all(map(torch.isfinite, torch.tensor(record["return"])))
    assert record["eval_episodes"] == 4 and record["episodes"] == 8


@pytest.mark.parametrize("method", ["bbrl-ppo", "mp3-ppo"])
def test_the_deep_methods_start_from_mores_initial_policy(method):
    """Before any update the policy's mean is MORE's initial one: on MORE's evaluation episodes
    it returns what MORE's initial policy returns there."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from benchmarks.baselines import learners
    from replan_torch import ReplanningPolicy
    from replan_torch.trainers.build import evaluation_config, make_env
    from replan_torch.trainers.trial import EVAL_SEED

    task = baselines.TASKS["hole-perturbed"]
    out = learners.ppo_segments(task, method, SETTING, 0, 0, n_samples=8, n_eval=64)
    cfg = task.more_config()
    env = make_env(evaluation_config(cfg), 64, EVAL_SEED)
    policy = ReplanningPolicy(env.context_dim, env.param_dim, cfg.n_plans, cfg.stationary, env.config.initial_params(),
                              cfg.init_std, cfg.replan_mode)  # fmt: skip
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(cfg.n_plans, policy, break_when_any_done=False)
    assert out["eval_return"] == pytest.approx(float(td["next", "reward"].sum((1, 2)).mean()), rel=1e-5)


def test_bbrls_whole_episode_plays_the_segments_of_the_segment_env():
    from benchmarks.baselines.learners import WholeEpisode
    from replan_torch.trainers.build import make_env

    task = baselines.TASKS["hole-perturbed"]
    cfg = task.env_config()
    n, k = 6, cfg.n_plans
    segment = make_env(cfg, n, 3)
    actions = segment.config.initial_params().float() + 0.3 * torch.randn(n, k, segment.param_dim)
    td = segment.reset()
    rewards = []
    for i in range(k):
        td = segment.step(td.set("action", actions[:, i]))
        rewards.append(td["next", "reward"])
        td = td["next"]
    whole = WholeEpisode(make_env(cfg, n, 3), k, segment.param_dim)
    out = whole.step(whole.reset().set("action", actions.reshape(n, -1)))["next"]
    assert torch.allclose(out["reward"], sum(rewards))
    assert bool(out["done"].all()) and torch.equal(out["final_distance"], td["final_distance"])


def _complete(record: dict, seed: int, final: float, **changes) -> dict:
    """A record of a complete run made of a tiny run's: MORE's number of iterations, a curve
    rising to ``final``."""
    r = copy.deepcopy(record) | changes
    task = baselines.TASKS[r["task"]]
    cfg = task.more_config()
    iterations = r["budget"] * cfg.n_iterations
    start = -100.0 - seed
    r["return"] = [start + (final - start) * min(1.0, 2 * i / iterations) for i in range(iterations)]
    r["success"] = [0.5] * iterations
    r |= {
        "seed": seed, "iterations": iterations, "complete": True, "episodes_per_iteration": cfg.n_samples,
        "episodes": iterations * cfg.n_samples, "final_return": final, "eval_return": final + 0.5,
        "final_success": 0.5, "eval_success": 0.25,
    }  # fmt: skip
    return r


def test_the_page_is_made_of_the_stored_runs_and_names_the_missing_ones(tmp_path, capsys):
    results = tmp_path / "results"
    tiny = baselines.run("cmaes", "hole-perturbed", baselines.CMAES_SETTING, 0, iterations=2, n_samples=8, n_eval=8)
    baselines.store(tiny, baselines.record_path(results, "cmaes", "hole-partial", 0))  # incomplete: not counted
    for seed in baselines.SEEDS:
        run = _complete(tiny, seed, -20.0 - seed)
        baselines.store(run, baselines.record_path(results, "cmaes", "hole-perturbed", seed))
    grid = baselines.settings("bbrl-ppo")
    for i, setting in enumerate(grid):
        for seed in baselines.SWEEP_SEEDS:
            run = _complete(tiny, seed, -30.0 + (5.0 if i == 3 else 0.0), method="bbrl-ppo", setting=setting)
            baselines.store(run, baselines.record_path(results, "bbrl-ppo", "hole-perturbed", seed, setting=setting))
    for seed in (0, 1, 2):
        run = _complete(tiny, seed, -10.0, method="bbrl-ppo", setting=grid[3])
        baselines.store(run, baselines.record_path(results, "bbrl-ppo", "hole-perturbed", seed, budget=1))
    assert baselines.best_setting(baselines.load(results), "bbrl-ppo", "hole-perturbed") == grid[3]

    text = baselines_page.render(results)
    assert text == baselines_page.render(results)  # the same files give the same bytes
    assert "| CMA-ES (one plan) | 50,000 | `default` | 0, 1, 2, 3, 4 | -22.000 ± 0.707 |" in text
    assert f"| BBRL-PPO | 50,000 | `{baselines.setting_id(grid[3])}` | 0, 1, 2 (of 5) | -10.000 ± 0.000 |" in text
    assert f"| **{baselines.setting_id(grid[3])}** | -25.000, -25.000 |" in text
    assert "- CMA-ES (one plan) (1x): final return, MORE greater: holds (MORE - CMA-ES (one plan) (1x)" in text
    assert "paired t-test, 5 seeds" in text and "## The verdict rule" in text
    # what is not stored is named, with its command, and shows no number
    assert "BBRL-PPO on hole reaching, perturbed (4 replans) at 1x: seeds 3, 4" in text
    assert "`python -m benchmarks.baselines --run cmaes hole-partial --seeds 0 1 2 3 4 --budget 1`" in text
    assert "| MP3-PPO | 50,000 | – | 0 | missing: the sweep is not complete | | | | | |" in text
    # the command line writes the same page, and --plan prints the missing runs' commands
    main(["--page", "--results", str(results), "--out", str(tmp_path / "page.md")])
    assert (tmp_path / "page.md").read_text() == text
    capsys.readouterr()
    main(["--plan", "--results", str(results)])
    plan = capsys.readouterr().out
    assert "python -m benchmarks.baselines --run bbrl-ppo hole-perturbed --seeds 3 4 --budget 1" in plan
    assert json.loads(baselines.record_path(results, "cmaes", "hole-perturbed", 0).read_text())["complete"]


def test_the_committed_page_is_its_stored_runs_rendered():
    if not baselines.PAGE.is_file():
        pytest.skip("docs/results/baselines.md is not made yet (python -m benchmarks.baselines --page)")
    assert baselines_page.render(baselines.RESULTS) == baselines.PAGE.read_text()


def test_the_command_line_stores_each_run_once_and_runs_the_sweeps_best(tmp_path, monkeypatch, capsys):
    import benchmarks.baselines.__main__ as cli

    calls = []

    def fake_run(method, task, setting, seed, budget=1, log=None, command=""):
        calls.append((method, task, baselines.setting_id(setting), seed, budget))
        score = -1.0 if setting.get("width") == 128 and setting.get("lr") == 1e-3 else -2.0
        return {"method": method, "task": task, "setting": setting, "seed": seed, "budget": budget, "complete": True,
                "final_return": score - seed / 100, "eval_return": score, "seconds_per_episode": 0.001}  # fmt: skip

    monkeypatch.setattr(cli, "run", fake_run)
    results = ["--results", str(tmp_path)]
    with pytest.raises(SystemExit):  # a deep method's runs need its sweep first
        main(["--run", "bbrl-ppo", "reacher", *results])
    main(["--sweep", "--methods", "bbrl-ppo", "cmaes", "--tasks", "reacher", *results])
    assert len(calls) == len(baselines.settings("bbrl-ppo")) * len(baselines.SWEEP_SEEDS)
    assert {c[0] for c in calls} == {"bbrl-ppo"}  # CMA-ES is not swept
    calls.clear()
    main(["--run", "bbrl-ppo", "reacher", "--seeds", "0", "1", *results])
    assert calls == [("bbrl-ppo", "reacher", "lr0.001-clip0.1-w128", s, 1) for s in (0, 1)]
    calls.clear()
    main(["--run", "bbrl-ppo", "reacher", "--seeds", "0", "1", "2", *results])  # the stored seeds are skipped
    assert calls == [("bbrl-ppo", "reacher", "lr0.001-clip0.1-w128", 2, 1)]
    assert "stored, skipped" in capsys.readouterr().out


def test_cma_es_is_evaluated_at_its_mean_as_a_candidate_not_in_pycmas_coordinates():
    # After pycma rescales its coordinates (alleviate_conditioning, which long runs trigger), es.mean
    # is no longer a candidate; the evaluation must use the mean in the candidates' coordinates.
    import cma
    import numpy as np

    from benchmarks._pycma import distribution_mean

    es = cma.CMAEvolutionStrategy(np.ones(3), 0.5, {"seed": 1, "verbose": -9, "popsize": 8})
    for _ in range(30):
        x = es.ask()
        es.tell(x, [float(v[0] ** 2 + 1e6 * v[1] ** 2 + v[2] ** 2) for v in x])
    es.alleviate_conditioning(condition=1.0)
    assert not es.gp.isidentity
    candidates = np.asarray(es.ask())
    mean = distribution_mean(es)
    assert np.allclose(mean, es.gp.pheno(es.mean))
    assert not np.allclose(mean, es.mean)  # the internal mean is elsewhere
    # the candidates scatter about it (within a few of their own standard deviations)
    assert np.all(np.abs(candidates.mean(0) - mean) < 3 * candidates.std(0) + 1e-12)
