"""The one verdict rule of the results pages: SciPy's tests on the trials, a word only where its
test rejects after Holm's correction inside its family, the test named, and the rule calibrated."""

import math

import numpy as np
import pytest
from scipy import stats

from replan_torch.pages import verdict as v


def trials(values, seeds=True):
    return v.per_trial(values, range(len(values)) if seeds else None)


def judged(*verdicts):
    v.judge("a family", *verdicts)
    return verdicts[0] if len(verdicts) == 1 else verdicts


BASE = [0.1, -0.4, 0.3, 0.0, -0.2, 0.5, -0.1]


def test_two_configurations_of_one_run_are_paired_by_seed_and_others_by_welch():
    a, b = [x + 1.0 + 0.1 * i for i, x in enumerate(BASE)], BASE
    paired = judged(v.greater(trials(a), trials(b), "r4", "r9"))
    assert paired.word == v.HOLDS and paired.kind == "paired"
    assert paired.p == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert "paired t-test, 7 seeds" in paired.test and "95% CI [" in paired.test
    welch = judged(v.greater(trials(a), trials(b, seeds=False), "r4", "r9"))
    assert welch.kind == "welch" and welch.p == pytest.approx(stats.ttest_ind(a, b, equal_var=False).pvalue)
    assert "Welch's t-test, 7 and 7 trials" in welch.test
    # pairs only on the seeds both have, in seed order
    shuffled = v.per_trial(a[::-1], list(range(7))[::-1])
    assert judged(v.greater(shuffled, trials(b))).p == pytest.approx(paired.p)


def test_a_claim_holds_only_where_its_test_rejects():
    up = [x + 0.05 for x in BASE]  # a small shift with the pairs' noise: not shown at 7 pairs
    noisy = [x + d for x, d in zip(BASE, [0.3, -0.2, 0.1, -0.3, 0.25, -0.1, 0.0], strict=True)]
    unclear = judged(v.greater(trials(noisy), trials(BASE)))
    assert unclear.word == v.UNCLEAR and "with 80% power" in unclear.test
    fails = judged(v.greater(trials([x - 2 for x in noisy]), trials(BASE)))
    assert fails.word == v.FAILS and fails.test.endswith("the opposite holds")
    assert judged(v.greater(trials([1.0]), trials([0.0]))).word == v.UNTESTED  # one trial: no spread
    # Trials without spread in their differences: equal ones are not distinguishable, unequal ones differ.
    assert judged(v.greater(trials(BASE), trials(BASE))).word == v.UNCLEAR
    assert judged(v.greater(trials(up), trials(BASE))).word == v.HOLDS


def test_a_claim_of_no_difference_never_holds_on_a_difference_test():
    noisy = [x + d for x, d in zip(BASE, [0.3, -0.2, 0.1, -0.3, 0.25, -0.1, 0.0], strict=True)]
    assert judged(v.not_greater(trials(noisy), trials(BASE))).word == v.UNCLEAR
    assert judged(v.not_greater(trials([x + 5 for x in BASE]), trials(BASE))).word == v.FAILS
    assert judged(v.not_greater(trials([x - 5 for x in BASE]), trials(BASE))).word == v.UNCLEAR
    loss = judged(v.not_below(trials([x - 5 for x in noisy]), trials(BASE)))
    assert loss.word == v.MISSES
    assert judged(v.not_below(trials([x + 5 for x in noisy]), trials(BASE))).word == v.UNCLEAR  # not "met"


def test_parts_combine_to_the_weakest():
    holds, unclear, fails = v.Verdict(v.HOLDS, "a"), v.Verdict(v.UNCLEAR, "b"), v.Verdict(v.FAILS, "c")
    assert v.all_of([holds, holds]).word == v.HOLDS
    assert v.all_of([holds, unclear]).verdict() == v.Verdict(v.UNCLEAR, "b")
    assert v.all_of([holds, unclear, fails]).verdict() == v.Verdict(v.FAILS, "c")
    best = v.best({"a": trials([9.0, 9.2, 8.9]), "b": trials([0.0, 0.3, 0.1]), "c": trials([8.9, 9.3, 8.8])}, "a")
    assert judged(best).word == v.UNCLEAR  # a and c close


def test_holm_inside_a_family_and_a_verdict_only_once_judged():
    rng = np.random.default_rng(3)
    samples = [rng.normal(shift, 1.0, 10) for shift in (0.0, 0.9, 1.2, 2.0)]
    tests = [v.greater(trials(s.tolist()), trials(np.zeros(10).tolist()), f"c{i}") for i, s in enumerate(samples)]
    with pytest.raises(RuntimeError, match="judge"):
        _ = tests[0].word
    family = v.judge("claims", *tests, v.all_of(tests[:2]))  # the same comparison twice counts once
    assert family.m == 4 and family.level == v.ALPHA / 4
    raw = [t.p for t in tests]
    order = np.argsort(raw)
    holm = np.maximum.accumulate([min(1.0, (4 - k) * raw[i]) for k, i in enumerate(order)])
    assert [tests[i].holm for i in order] == pytest.approx(holm.tolist())
    assert all(t.holm >= t.p for t in tests)
    with pytest.raises(ValueError, match="two families"):
        v.judge("another", tests[0])


def test_a_not_distinguishable_gives_the_difference_its_test_detects_with_80_percent_power():
    noisy = [x + d for x, d in zip(BASE, [0.3, -0.2, 0.1, -0.3, 0.25, -0.1, 0.0], strict=True)]
    c = judged(v.greater(trials(noisy), trials(BASE), digits=4))
    detect = float(c.test.split("it detects ±")[1].split(" ")[0])
    d = np.array(noisy) - np.array(BASE)
    se = d.std(ddof=1) / math.sqrt(len(d))
    assert v._power(1 / se, len(d) - 1, v.ALPHA, detect) == pytest.approx(v.POWER, abs=1e-3)


def test_a_number_without_per_trial_values_is_reported_not_tested():
    reported = {"mean": 0.02, "stderr": 0.004, "n": 5}
    c = judged(v.greater(reported, {"mean": 0.01, "stderr": 0.003, "n": 5}, "box", "goal"))
    assert c.word == v.UNTESTED and "reported, untested until its run is made again" in c.test
    assert c.family.m == 0 and c.family.planned == [c]
    text = "\n".join(v.rule_section([c.family]))
    assert "1 of the page's comparisons is of a number whose stored run keeps no per-trial values: it is" in text
    other = {"mean": 0.0, "stderr": 0.003, "n": 5}
    two = judged(v.greater(reported, other, "box", "goal"), v.greater(reported, other, "box", "none"))
    assert "2 of the page's comparisons are of numbers" in "\n".join(v.rule_section([two[0].family]))


def test_a_summary_keeps_its_statistics_per_trial():
    summary = {"configs": {"a": {"seeds": [0, 1, 2], "final_return": {"mean": 9.0, "stderr": 9.0, "n": 3},
               "eval_return": {"mean": 1.0, "stderr": 0.1, "n": 3}, "eval": {"rate": {"mean": 0.5}},
               "trials": {"final_return": [1.0, 2.0, 4.0], "eval_return": [1.0, 1.0, 1.0]}}}}  # fmt: skip
    s = v.with_trials(summary)["configs"]["a"]
    assert s["final_return"]["mean"] == pytest.approx(7 / 3) and s["final_return"]["seeds"] == [0, 1, 2]
    assert s["eval"]["rate"] == {"mean": 0.5}  # kept, but reported: no per-trial values
    assert summary["configs"]["a"]["final_return"]["mean"] == 9.0  # the summary itself is left as it was


def test_targets_fixed_measured_a_share_and_a_ratio():
    x = [10.0, 11.0, 9.5, 10.5, 10.2]
    met = judged(v.target(trials(x), 5.0))
    assert met.word == v.MET and met.kind == "one-sample" and met.p == pytest.approx(stats.ttest_1samp(x, 5.0).pvalue)
    assert judged(v.target(trials(x), 20.0)).word == v.MISSES
    assert judged(v.target(trials(x), 9.0, higher_is_better=False)).word == v.MISSES
    goal = trials([10.4, 10.1, 10.6, 9.9, 10.3, 10.2, 10.0], seeds=False)
    measured = judged(v.target(trials(x, seeds=False), goal, what="return"))
    assert measured.kind == "welch" and "the target run's 7 trials" in measured.test
    assert measured.p == pytest.approx(stats.ttest_ind(x, goal["values"], equal_var=False).pvalue)
    # a share of a gap: the contrast's paired t-test, its interval around the share
    lo, hi = trials([0.0, 1.0, 0.5, 0.2, 0.8]), trials([10.0, 11.2, 10.4, 10.1, 11.0])
    learned = trials([9.7, 10.9, 10.1, 9.9, 10.6])
    share = judged(v.share_target(learned, lo, hi, 0.9, "share", ("learned", "none", "hand-made")))
    low, high = (float(t.rstrip("%]")) / 100 for t in share.test.split("CI [")[1].split("]")[0].split(", "))
    assert low < share.estimate < high and share.word == v.MET
    # a ratio of standard deviations: Pitman-Morgan, its interval around the ratio
    a, b = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], [10.0, 30.0, 20.0, 50.0, 40.0, 70.0, 60.0]
    ratio = judged(v.std_ratio_below(trials(a), trials(b), "a", "b"))
    assert ratio.estimate == pytest.approx(0.1) and ratio.word == v.HOLDS
    assert ratio.p == pytest.approx(stats.pearsonr(np.add(a, b), np.subtract(a, b)).pvalue)
    low, high = (float(t) for t in ratio.test.split("CI [")[1].split("]")[0].split(", "))
    assert low < 0.1 < high < 1
    same = judged(v.std_ratio_below(trials(a), trials([2.5, 1.2, 6.3, 3.9, 7.1, 4.4, 5.0]), "a", "b"))
    assert same.word == v.UNCLEAR and "ratio of" in same.test


def test_the_claims_section_quotes_the_thesis_and_names_each_test():
    claim = v.Claim("More replanning steps are not better by default.", "§5.1, Table 1", "r4 above r9.")
    verdict = judged(v.greater(trials([x + 3 for x in BASE]), trials(BASE), "r4", "r9"))
    text = "\n".join(v.claims_section([(claim, verdict)], "final returns"))
    assert '1. "More replanning steps are not better by default." (§5.1, Table 1)' in text
    assert "Test: r4 above r9. Verdict: **holds** (r4 - r9 = +3.000" in text and "paired t-test, 7 seeds" in text
    assert v.RULE in text


def test_the_rule_section_shows_each_tests_calibration_at_the_pages_n():
    family = v.judge("claims", v.greater(trials(BASE), trials([x - 1 for x in BASE[::-1]])))
    text = "\n".join(v.rule_section([family]))
    assert "## The verdict rule" in text and "claims (1 test)" in text and "α = 0.05" in text
    rate = v.false_positives("paired", (7,))
    assert f"| paired t-test | 7 seeds | {rate:.1%} |" in text


def test_the_next_run_gets_the_trials_its_power_calculation_needs():
    box, goal = {"mean": 0.020, "stderr": 0.004, "n": 5}, {"mean": 0.010, "stderr": 0.003, "n": 5}
    c = v.greater(box, goal, "box", "goal")
    v.judge("claims", c)
    lines = v.next_run([("box above goal", c)], 5)
    need = int(lines[2].split("|")[4])
    sa, sb = (s["stderr"] * math.sqrt(5) for s in (box, goal))
    for k, enough in ((need, True), (need - 1, False)):
        se, df = v._welch(sa, sb, k, k)
        assert (v._power(1 / se, df, v.ALPHA, 0.01) >= v.POWER) is enough
    assert f"**{need} trials**" in "\n".join(lines) and need > 5


def test_the_rule_is_calibrated(capsys):
    """Each test's false-positive rate without any difference, at n = 3, 5, 7, 10: at most α plus
    the Monte Carlo error on normal data; printed on lognormal data (sigma 0.5), where the pages
    say it exceeds α. The old rule (|z| > 2 on the standard errors of the trials' means) and an
    exact sign-flip test at 5 pairs, for comparison."""
    err = v.monte_carlo_error()
    rows = []
    for kind in v.TESTS:
        for n in (3, 5, 7, 10):
            if kind == "std ratio" and n < 4:
                continue  # the rule does not test a ratio of fewer than 4 pairs
            normal, skewed = v.false_positives(kind, (n,)), v.false_positives(kind, (n,), lognormal=True)
            rows.append((kind, n, normal, skewed))
            assert normal <= v.ALPHA + err, (kind, n, normal)
    for n in ((3, 10), (3, 7)):  # the options pages' Welch tests (a set's trials against the target run's)
        rows.append(("welch", n, v.false_positives("welch", n), v.false_positives("welch", n, lognormal=True)))
    rng = np.random.default_rng(0)
    for n in (3, 5, 7, 10):  # the old rule, for comparison
        a, b = rng.standard_normal((v.REPS, n)), rng.standard_normal((v.REPS, n))
        se = np.hypot(a.std(1, ddof=1), b.std(1, ddof=1)) / math.sqrt(n)
        rows.append(("old |z| > 2", n, float(np.mean(abs(a.mean(1) - b.mean(1)) / se > 2)), math.nan))
        assert rows[-1][2] > v.ALPHA + err  # anti-conservative at these n
    for n in (6, 7):  # the paired percentile bootstrap the rule no longer uses, for comparison
        d = rng.standard_normal((2000, n))
        means = np.stack([d[np.arange(2000)[:, None], rng.integers(0, n, (2000, n))].mean(1) for _ in range(2000)], 1)
        lo, hi = np.quantile(means, [0.025, 0.975], axis=1)
        rows.append(("old bootstrap", n, float(np.mean((lo > 0) | (hi < 0))), math.nan))
        assert rows[-1][2] > v.ALPHA + 2 * math.sqrt(v.ALPHA * (1 - v.ALPHA) / 2000)
    sign_flip = stats.permutation_test(
        (np.ones(5), np.zeros(5)), lambda x, y: np.mean(x - y), permutation_type="samples", n_resamples=math.inf
    )
    assert sign_flip.pvalue == pytest.approx(2 / 2**5) and sign_flip.pvalue > v.ALPHA  # it cannot reject at 5 pairs
    with capsys.disabled():
        print(f"\nfalse positives at α = {v.ALPHA} ({v.REPS} samples each, Monte Carlo error ±{err:.2%})")
        for kind, n, normal, skewed in rows:
            print(f"  {kind:>14} n={str(n):>7}: normal {normal:.2%}, lognormal {skewed:.2%}")


def test_a_claim_of_alike_fails_on_a_difference_either_way_and_is_never_shown():
    a = v.per_trial([1.0, 1.1, 0.9, 1.05, 0.95], seeds=range(5))
    up = v.per_trial([2.0, 2.2, 1.9, 2.1, 2.05], seeds=range(5))
    near = v.per_trial([1.02, 1.0, 0.97, 1.1, 0.9], seeds=range(5))
    claims = [v.similar(a, up, "a", "up"), v.similar(up, a, "up", "a"), v.similar(a, near, "a", "near")]
    v.judge("claims", *claims)
    assert [c.word for c in claims] == [v.FAILS, v.FAILS, v.UNCLEAR]
    assert "the opposite holds" not in claims[0].test and claims[0].test.endswith("a difference shown")


def test_the_curve_noise_is_the_noise_of_one_iteration_about_a_slow_trend():
    from replan_torch.trainers.summary import curve_noise

    rng = np.random.default_rng(0)
    curve = (np.linspace(-10, -1, 2000) + rng.normal(0, 0.5, 2000)).tolist()
    assert curve_noise(curve) == pytest.approx(0.5, rel=0.05)
    assert curve_noise([1.0, 2.0]) is None  # too short: no spread of changes
