"""The BBOB benchmark's runs: each algorithm spends the budget it is given, counted in true evaluations."""

import pytest

from benchmarks import bbob


@pytest.mark.parametrize("alg", ["CMA-ES", "lq-CMA-ES"])
def test_cma_runs_spend_the_budget_in_true_evaluations(alg):
    # Rastrigin (F15) is not solved in 400 evaluations, so a run ends at the budget. lq-CMA-ES evaluates only part
    # of each population; if CMA-ES's own count (a whole population per tell) stopped it, the run would end after
    # about a third of its budget.
    budget = 400
    run = bbob.one_run(alg, 15, 5, 1, budget, 0.0)
    evaluations = run["trace"][-1][0]
    assert budget <= evaluations < budget + 10, evaluations
    assert bbob.best_precision(run["trace"]) > bbob.FINAL
