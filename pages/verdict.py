"""The one rule by which a results page calls a claim true or a target met.

A page says "holds" (a claim) or "met" (a target) only where a stated test rejects, and names
the test beside the word. The tests are SciPy's, on the trials' own values, two-sided at
:data:`ALPHA`:

- **Two configurations of one run** share their seeds (trial ``k`` of each starts from seed
  ``k`` and meets the same evaluation episodes): the **paired t-test** on their trials of one
  seed (``scipy.stats.ttest_rel``; :func:`greater`).
- **Independent samples**, among them a target that is itself a measured run's mean: **Welch's
  t-test** with both sets of trials (``scipy.stats.ttest_ind(equal_var=False)``; :func:`greater`,
  :func:`target`).
- **A fixed target** (a number without trials): the **one-sample t-test** (:func:`target`).
- **A share of a gap** (``(x - lo) / (hi - lo)`` against a goal): the paired t-test of the
  contrast ``x - lo - goal (hi - lo)`` per seed, its interval by inverting that test
  (:func:`share_target`).
- **A ratio of standard deviations** of paired trials: the Pitman-Morgan test, SciPy's
  ``pearsonr`` of the pairs' sums and differences (:func:`std_ratio_below`).
- **A single timing** (or speed-up) against its budget: met where it is within the budget
  (:func:`timing_target`). One timing on a shared machine has no spread, so the comparison is
  the whole test, and the verdict says it is a single timing.

A page's verdicts fall into **families**: its thesis claims, and separately its own comparisons
and targets. :func:`judge` applies Holm's correction inside a family; a verdict's word exists
only once its family is judged. Every verdict gives its estimate with the 95 % interval of its
test, the p-value and Holm's; every "not distinguishable" the difference its test detects with
80 % power at its n, its observed spread and the family's level ``ALPHA / m``. Where a stored
run keeps no per-trial values of a number, the number is reported and not tested; a page whose
trials are too few says how many its next run needs (:func:`next_run`). No bootstrap and no
exact sign-flip test is used: at 5 pairs the sign-flip test cannot reject at all (its smallest
p is ``2 / 2^5``), and the percentile bootstrap of a few pairs rejects true nulls far more often
than its level (``tests/test_verdict.py`` simulates both). :func:`false_positives` simulates each
test's calibration; :func:`rule_section` puts it on the page at the page's own n.

A test that cannot tell two things apart shows neither that they differ nor that they are the
same, so a claim of *no* difference (:func:`not_greater`) never "holds" on a difference test; it
"does not hold" when the difference is shown, and is "not distinguishable" otherwise. A claim
whose premise fails is reported as such (:func:`premise_fails`).

Examples:
    >>> a = per_trial([-11.0, -12.5, -12.0, -11.5, -13.0], seeds=range(5))
    >>> b = per_trial([-19.0, -21.0, -20.5, -18.5, -21.0], seeds=range(5))
    >>> claim = greater(a, b, "r4", "r9", 2)
    >>> family = judge("claims", claim)
    >>> str(claim)
    'holds (r4 - r9 = +8.00, 95% CI [+7.24, +8.76]; paired t-test, 5 seeds: p < 0.001, Holm p < 0.001)'
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, stats

from replan_torch.trainers.summary import trial_stats

# The words a page may use, and what each means. "holds"/"met" need the test to reject.
HOLDS, FAILS, UNCLEAR = "holds", "does not hold", "not distinguishable"
MET, MISSES = "met", "misses"
PREMISE, UNTESTED = "premise fails", "not tested"
ALPHA = 0.05  # each family's level: two-sided tests, Holm's correction inside the family
CONFIDENCE = 0.95  # of each estimate's interval (not corrected for the family)
POWER = 0.8  # of the difference a "not distinguishable" says its test would detect
REPS = 20_000  # simulated samples per row of the calibration
LOGNORMAL_SIGMA = 0.5  # the skewed data of the calibration
MAX_TRIALS = 100  # the most trials a power calculation proposes
RULE = (
    f"SciPy's t-tests on the trials, two-sided at α = {ALPHA:g} with Holm's correction inside each family "
    "(see [the verdict rule](#the-verdict-rule))"
)
REPORTED = "reported, untested until its run is made again: its stored run keeps no per-trial values"


@dataclass(frozen=True)
class Verdict:
    """A claim's (or a target's) word and the test behind it.

    Args:
        word: one of ``holds``, ``does not hold``, ``not distinguishable``, ``met``,
            ``misses``, ``premise fails``, ``not tested``.
        test: the test and its numbers, as the page prints them after the word.
    """

    word: str
    test: str

    def __str__(self) -> str:
        return f"{self.word} ({self.test})" if self.test else self.word

    @property
    def passed(self) -> bool:
        """Whether the claim holds or the target is met by the stated test."""
        return self.word in (HOLDS, MET)


def per_trial(values, seeds=None) -> dict:
    """A statistic over trials (:func:`replan_torch.trainers.summary.trial_stats`: mean, std,
    stderr, n) that carries its per-trial ``values`` and, where the trials have them, their
    ``seeds``, by which two statistics are paired."""
    values = [float(v) for v in values]
    seeds = list(seeds) if seeds is not None else None
    if seeds is not None and len(seeds) != len(values):
        seeds = None
    return trial_stats(values) | {"values": values, "seeds": seeds}


def with_trials(summary: dict) -> dict:
    """``summary`` with each statistic that it keeps per trial made again from the per-trial
    values (:func:`per_trial`), so that a page's means, errors and tests come from the trials.
    A statistic a summary keeps no per-trial values of (a run made before they were stored) is
    left as it is: it is reported, and a test on it says so."""
    out = dict(summary)
    out["configs"] = {}
    for name, s in summary["configs"].items():
        s, kept, seeds = dict(s), s.get("trials", {}), s.get("seeds")
        for key in ("final_return", "eval_return"):
            if key in kept:
                s[key] = per_trial(kept[key], seeds)
        if "eval" in kept:
            s["eval"] = dict(s.get("eval", {})) | {k: per_trial(v, seeds) for k, v in kept["eval"].items()}
        out["configs"][name] = s
    return out


def scaled(stat: dict, factor: float) -> dict:
    """``factor`` times a statistic over trials (its values too, where it has them)."""
    if "values" in stat:
        return per_trial([factor * v for v in stat["values"]], stat["seeds"])
    return {k: factor * stat[k] for k in ("mean", "stderr")} | {"n": stat["n"]}


def _values(stat: dict) -> np.ndarray | None:
    return np.asarray(stat["values"], dtype=np.float64) if "values" in stat else None


def _pairs(a: dict, b: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The values of ``a`` and ``b`` of the seeds both have, in seed order (``None``: not paired)."""
    if not a.get("seeds") or not b.get("seeds"):
        return None
    va, vb = dict(zip(a["seeds"], a["values"], strict=True)), dict(zip(b["seeds"], b["values"], strict=True))
    common = sorted(set(va) & set(vb))
    if len(common) < 2:
        return None
    return np.array([va[k] for k in common]), np.array([vb[k] for k in common])


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"= {p:.3f}"


def _signed(x: float, digits: int) -> str:
    return f"{x:+.{digits}f}"


# The tests, by kind: how a page names each, and how its calibration simulates a null of it.
TESTS = {
    "paired": "paired t-test",
    "welch": "Welch's t-test",
    "one-sample": "one-sample t-test",
    "contrast": "paired t-test of a contrast",
    "std ratio": "Pitman-Morgan test",
}


def _power(ncp_per_effect: float, df: float, level: float, effect: float) -> float:
    """Power of a two-sided t-test at ``level`` for ``effect`` (noncentral t)."""
    tc = stats.t.ppf(1 - level / 2, df)
    lam = abs(effect * ncp_per_effect)
    # far out in its tails SciPy's noncentral t gives NaN: there the far tail is 0 and the near one 1
    return float(np.nan_to_num(stats.nct.sf(tc, df, lam), nan=1.0) + np.nan_to_num(stats.nct.cdf(-tc, df, lam)))


def _t_detectable(se: float, df: float, level: float, power: float = POWER) -> float:
    """The smallest difference a two-sided t-test with standard error ``se`` and ``df`` degrees
    of freedom rejects at ``level`` with probability ``power``."""
    if se == 0 or not math.isfinite(se):
        return 0.0 if se == 0 else math.inf
    hi = 1.0
    while _power(1.0, df, level, hi) < power:  # bracket it: the noncentral t is lost far out in its tail
        hi *= 2
    return optimize.brentq(lambda x: _power(1.0, df, level, x) - power, 0.0, hi) * se


@dataclass(eq=False)
class Comparison:
    """One test of the rule, judged with the others of its family (:func:`judge`, Holm).

    ``estimate``: the effect (a difference, a share, a ratio; ``text`` gives it with its 95 %
    interval and the test); ``p``: the test's p-value (``None``: not tested, ``untested`` says why);
    ``claimed``: whether the estimate lies on the claim's side; ``words``: the words for a claim
    (``holds``/``does not hold``) or a target (``met``/``misses``); ``detect``: the difference the
    test detects with 80 % power at a level, for a "not distinguishable"; ``plan``: the trials a
    next run needs to detect an effect at a level (ball catching, safe replanning); ``key``: the
    same comparison made twice in a family counts once.
    """

    label: str
    kind: str
    n: tuple[int, ...]
    estimate: float
    text: str
    p: float | None = None
    claimed: bool = True
    words: tuple[str, str] = (HOLDS, FAILS)
    detect: object = None
    plan: object = None
    untested: str = ""
    key: tuple = ()
    digits: int = 3
    holm: float | None = field(default=None, init=False)
    family: Family | None = field(default=None, init=False, repr=False)

    def _judged(self) -> float:
        if self.family is None:
            raise RuntimeError(f"the comparison {self.label} is not judged: judge() its family before its verdict")
        return self.holm

    @property
    def word(self) -> str:
        if self.p is None:
            return UNTESTED
        if self._judged() <= ALPHA:
            return self.words[0] if self.claimed else self.words[1]
        return UNCLEAR

    @property
    def test(self) -> str:
        if self.p is None:
            return f"{self.text}; {self.untested}"
        holm = self._judged()
        out = f"{self.text}: p {_p(self.p)}, Holm p {_p(holm)}"
        if self.word == self.words[1] and self.words[1] == FAILS:
            out += "; the opposite holds"
        if self.word == UNCLEAR and self.detect is not None:
            out += f"; it detects {self.detect(self.family.level)} with {POWER:.0%} power"
        return out

    @property
    def passed(self) -> bool:
        return self.word in (HOLDS, MET)

    def __str__(self) -> str:
        return f"{self.word} ({self.test})"

    def leaves(self) -> list[Comparison]:
        return [self]


class Combined:
    """A verdict made of others (:func:`all_of`, :func:`not_greater`, ...): its word and test
    come from theirs once their family is judged."""

    def __init__(self, parts, rule) -> None:
        self.parts, self._rule = list(parts), rule

    def verdict(self) -> Verdict:
        return self._rule(self.parts)

    word = property(lambda self: self.verdict().word)
    test = property(lambda self: self.verdict().test)
    passed = property(lambda self: self.verdict().passed)

    def __str__(self) -> str:
        return str(self.verdict())

    def leaves(self) -> list[Comparison]:
        return [leaf for p in self.parts for leaf in _leaves(p)]


def _leaves(v) -> list[Comparison]:
    return v.leaves() if hasattr(v, "leaves") else []


@dataclass
class Family:
    """The tests of one family, judged together: ``tests`` (one per comparison, in the page's
    order), ``planned`` (every comparison, the untested ones too), ``level`` (``ALPHA / m``, the
    strictest of Holm's steps: the level of a power calculation)."""

    name: str
    tests: list[Comparison]
    planned: list[Comparison]

    @property
    def m(self) -> int:
        return len(self.tests)

    @property
    def level(self) -> float:
        return ALPHA / max(1, self.m)


def judge(name: str, *verdicts) -> Family:
    """Judge one family (a page's thesis claims, or its own comparisons) by Holm's correction
    at :data:`ALPHA`: every test of ``verdicts`` (made of several: each part) gets its Holm p.
    The same comparison twice counts once. Returns the family, which :func:`rule_section` shows."""
    unique: dict[tuple, Comparison] = {}
    for leaf in (leaf for v in verdicts for leaf in _leaves(v)):
        unique.setdefault(leaf.key or (id(leaf),), leaf)
    tested = [c for c in unique.values() if c.p is not None]
    family = Family(name, tested, list(unique.values()))
    order = sorted(range(len(tested)), key=lambda i: tested[i].p)
    adjusted, running = {}, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(tested) - rank) * tested[i].p))
        adjusted[tested[i].key or (id(tested[i]),)] = running
    for leaf in (leaf for v in verdicts for leaf in _leaves(v)):
        if leaf.family is not None and leaf.family is not family:
            raise ValueError(f"the comparison {leaf.label} is in two families ({leaf.family.name}, {name})")
        leaf.family = family
        leaf.holm = adjusted.get(leaf.key or (id(leaf),))
    return family


def _difference(
    a: dict, b: dict, label: str, digits: int, words: tuple[str, str], what: str = "", against: str = ""
) -> Comparison:
    """``a - b`` by the paired t-test where both have trials of common seeds, else by Welch's
    (``against``: what ``b``'s trials are, e.g. "the target run's")."""
    diff = a["mean"] - b["mean"]
    head = f"{what + ' ' if what else ''}{label} = {_signed(diff, digits)}"
    key = (label, tuple(a.get("values", [a["mean"]])), tuple(b.get("values", [b["mean"]])), words)
    if "values" not in a or "values" not in b:
        # a statistic that can have no per-trial values says why
        why = "; ".join(dict.fromkeys(x.get("why", REPORTED) for x in (a, b) if "values" not in x))
        return Comparison(label, "reported", (a["n"], b["n"]), diff, head, untested=why, key=key, words=words,
                          plan=_plan_reported(a, b), digits=digits)  # fmt: skip
    pairs = _pairs(a, b)
    va, vb = pairs if pairs is not None else (_values(a), _values(b))
    if min(len(va), len(vb)) < 2 or not (np.isfinite(va).all() and np.isfinite(vb).all()):
        why = "one trial has no spread" if min(len(va), len(vb)) < 2 else "a trial has no value"
        return Comparison(label, "reported", (len(va), len(vb)), diff, head, untested=why, key=key, words=words,
                          digits=digits)  # fmt: skip
    if pairs is not None:
        d = va - vb
        n, sd = len(d), float(d.std(ddof=1))
        diff = float(d.mean())
        if np.allclose(d, d[0], rtol=1e-12, atol=0):  # no spread: equal ones do not differ, unequal ones surely do
            p, (lo, hi) = (1.0 if diff == 0 else 0.0), (diff, diff)
        else:
            r = stats.ttest_rel(va, vb)
            p, (lo, hi) = float(r.pvalue), r.confidence_interval(CONFIDENCE)
        kind, method, ns = "paired", f"paired t-test, {n} seeds", (n,)
        se, df = sd / math.sqrt(n), n - 1

        def plan(effect, level, sd=sd):
            return _trials_for(effect, level, lambda k: (sd / math.sqrt(k), k - 1))
    else:
        sa, sb = float(va.std(ddof=1)), float(vb.std(ddof=1))
        if sa == 0 and sb == 0:
            p, (lo, hi) = (1.0 if diff == 0 else 0.0), (diff, diff)
            se, df = 0.0, len(va) + len(vb) - 2
        else:
            r = stats.ttest_ind(va, vb, equal_var=False)
            p, (lo, hi), df = float(r.pvalue), r.confidence_interval(CONFIDENCE), float(r.df)
            se = math.sqrt(sa**2 / len(va) + sb**2 / len(vb))
        kind, ns = "welch", (len(va), len(vb))
        method = f"Welch's t-test, {len(va)} {f'trials and {against}' if against else 'and'} {len(vb)} trials"

        def plan(effect, level, sa=sa, sb=sb):
            return _trials_for(effect, level, lambda k: _welch(sa, sb, k, k))

    head = f"{what + ' ' if what else ''}{label} = {_signed(diff, digits)}"
    text = f"{head}, {CONFIDENCE:.0%} CI [{_signed(lo, digits)}, {_signed(hi, digits)}]; {method}"
    return Comparison(
        label, kind, ns, diff, text, p=p, claimed=diff > 0, words=words, key=key, plan=plan, digits=digits,
        detect=lambda level, se=se, df=df: f"±{_t_detectable(se, df, level):.{digits}f}",
    )  # fmt: skip


def _welch(sa: float, sb: float, na: int, nb: int) -> tuple[float, float]:
    """The standard error and Welch-Satterthwaite degrees of freedom of a difference of means."""
    va, vb = sa**2 / na, sb**2 / nb
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (na - 1) + vb**2 / (nb - 1)) if va + vb > 0 else na + nb - 2
    return se, df


def _trials_for(effect: float, level: float, se_df) -> int | None:
    """The fewest trials (per configuration) for which a t-test with ``se_df(k)`` detects
    ``effect`` at ``level`` with 80 % power; ``None`` beyond :data:`MAX_TRIALS`."""
    if effect <= 0:
        return None
    for k in range(2, MAX_TRIALS + 1):
        se, df = se_df(k)
        if se == 0 or _power(1 / se, df, level, effect) >= POWER:
            return k
    return None


def _plan_reported(a: dict, b: dict):
    """A next run's trials for a difference of two reported statistics (mean, stderr, n): their
    trials' standard deviations, as if unpaired (pairing by seed can only lower what it needs
    where the pairs correlate positively)."""
    sa, sb = a["stderr"] * math.sqrt(a["n"]), b["stderr"] * math.sqrt(b["n"])
    if not (math.isfinite(sa) and math.isfinite(sb)) or min(a["n"], b["n"]) < 2:
        return None
    return lambda effect, level: _trials_for(effect, level, lambda k: _welch(sa, sb, k, k))


def greater(a: dict, b: dict, name_a: str = "a", name_b: str = "b", digits: int = 3) -> Comparison:
    """The claim "``a`` is greater than ``b``" on two statistics over trials (:func:`per_trial`):
    the paired t-test on their trials of common seeds, else Welch's t-test; not tested where
    either keeps no per-trial values. Its word once its family is judged (:func:`judge`)."""
    return _difference(a, b, f"{name_a} - {name_b}", digits, (HOLDS, FAILS))


def not_greater(a: dict, b: dict, name_a: str = "a", name_b: str = "b", digits: int = 3) -> Combined:
    """The claim "``a`` is no better than ``b``": it does not hold where ``a > b`` is shown;
    otherwise not distinguishable (a difference test cannot show that there is none)."""

    def rule(parts) -> Verdict:
        (v,) = parts
        if v.word == HOLDS:
            return Verdict(FAILS, v.test)
        if v.word == UNTESTED:
            return Verdict(v.word, v.test)
        return Verdict(UNCLEAR, v.test + ("; no gain shown" if v.word == UNCLEAR else "; a loss shown"))

    return Combined([greater(a, b, name_a, name_b, digits)], rule)


def similar(a: dict, b: dict, name_a: str = "a", name_b: str = "b", digits: int = 3) -> Combined:
    """The claim "``a`` is like ``b``": it does not hold where a difference either way is shown;
    otherwise not distinguishable (a difference test cannot show that there is none)."""

    def rule(parts) -> Verdict:
        (v,) = parts
        if v.word in (HOLDS, FAILS):
            return Verdict(FAILS, v.test.replace("; the opposite holds", "") + "; a difference shown")
        if v.word == UNTESTED:
            return Verdict(v.word, v.test)
        return Verdict(UNCLEAR, v.test + "; no difference shown")

    return Combined([greater(a, b, name_a, name_b, digits)], rule)


def not_below(a: dict, b: dict, name_a: str = "a", name_b: str = "b", digits: int = 3) -> Combined:
    """The target "``a`` as good as ``b``": it misses where ``b > a`` is shown; otherwise not
    distinguishable (a difference test cannot show that there is no loss)."""

    def rule(parts) -> Verdict:
        (v,) = parts
        if v.word == UNTESTED:
            return Verdict(v.word, v.test)
        return Verdict(MISSES, v.test) if v.passed else Verdict(UNCLEAR, v.test + "; no loss shown")

    return Combined([greater(b, a, name_b, name_a, digits)], rule)


def as_target(claim) -> Combined:
    """A claim "``a`` above ``b``" read as a target: met where it holds, missed where the
    opposite holds, otherwise its word."""

    def rule(parts) -> Verdict:
        (v,) = parts
        return Verdict({HOLDS: MET, FAILS: MISSES}.get(v.word, v.word), v.test)

    return Combined([claim], rule)


def best(stats_: dict[str, dict], claimed: str, digits: int = 3) -> Combined:
    """The claim "``claimed`` is the best of ``stats_``": it holds where ``claimed`` is greater
    than every other by the rule; it does not hold where another is greater than it."""
    others = {k: v for k, v in stats_.items() if k != claimed}
    return all_of(greater(stats_[claimed], v, claimed, k, digits) for k, v in others.items())


def _all_of(verdicts) -> Verdict:
    words = [v.word for v in verdicts]
    test = "; ".join(v.test for v in verdicts)
    if all(w == HOLDS for w in words):
        return Verdict(HOLDS, test)
    if any(w in (FAILS, PREMISE) for w in words):
        return Verdict(FAILS, "; ".join(v.test for v in verdicts if v.word in (FAILS, PREMISE)))
    if any(w == UNTESTED for w in words):
        return Verdict(UNTESTED, test)
    return Verdict(UNCLEAR, "; ".join(v.test for v in verdicts if v.word == UNCLEAR))


def all_of(verdicts) -> Combined:
    """A claim made of several: it holds where every part holds, does not hold where a part
    does not; otherwise not distinguishable (or not tested). The test lists the parts."""
    return Combined(verdicts, _all_of)


def target(
    value: dict, goal, higher_is_better: bool = True, what: str = "", digits: int = 3, claim: bool = False
) -> Comparison:
    """A target on a statistic over trials: met where the trials are shown beyond ``goal`` in
    the good direction, missed where they are shown short of it; otherwise not distinguishable.
    ``goal`` is a number (the one-sample t-test) or a measured run's statistic over trials
    (Welch's t-test with its trials); ``claim``: a claim's words (holds, does not hold)."""
    sign = 1.0 if higher_is_better else -1.0
    side = ">" if higher_is_better else "<"
    words = (HOLDS, FAILS) if claim else (MET, MISSES)
    if isinstance(goal, dict):  # a measured run's mean: Welch's test with its trials
        goal = {k: v for k, v in goal.items() if k != "seeds"} | {"seeds": None}
        a, b = (value, goal) if higher_is_better else (goal, value)
        head = f"{what + ' ' if what else ''}{value['mean']:.{digits}f} vs the target {side} {goal['mean']:.{digits}f}"
        c = _difference(a, b, "difference", digits, words, what=head + ",", against="the target run's")
        c.label = head
        return c
    label = f"{what + ' ' if what else ''}{value['mean']:.{digits}f} vs the target {side} {goal:.{digits}f}"
    if "values" not in value:
        return Comparison(label, "reported", (value["n"],), value["mean"] - goal, label, untested=REPORTED, words=words,
                          digits=digits)  # fmt: skip
    x = _values(value)
    if len(x) < 2 or not np.isfinite(x).all():
        return Comparison(label, "reported", (len(x),), value["mean"] - goal, label, words=words, digits=digits,
                          untested="one trial has no spread" if len(x) < 2 else "a trial has no value")  # fmt: skip
    diff, sd, n = float(x.mean() - goal), float(x.std(ddof=1)), len(x)
    if sd == 0:
        p, (lo, hi) = (1.0 if diff == 0 else 0.0), (diff, diff)
    else:
        r = stats.ttest_1samp(x, goal)
        ci = r.confidence_interval(CONFIDENCE)
        p, (lo, hi) = float(r.pvalue), (ci.low - goal, ci.high - goal)
    text = (
        f"{label}, difference {_signed(diff, digits)}, {CONFIDENCE:.0%} CI [{_signed(lo, digits)}, "
        f"{_signed(hi, digits)}]; one-sample t-test, {n} trials"
    )
    se = sd / math.sqrt(n)
    return Comparison(
        label, "one-sample", (n,), diff, text, p=p, claimed=sign * diff > 0, words=words, digits=digits,
        key=(label, tuple(x), goal), detect=lambda level: f"±{_t_detectable(se, n - 1, level):.{digits}f}",
    )  # fmt: skip


def share_target(x: dict, lo: dict, hi: dict, goal: float, what: str, labels: tuple[str, str, str]) -> Comparison:
    """The target "``x`` closes at least ``goal`` of the gap from ``lo`` to ``hi``", i.e. the
    share ``(x - lo) / (hi - lo) >= goal``, on trials of common seeds: the paired t-test of the
    contrast ``x - lo - goal (hi - lo)`` per seed; the share's 95 % interval inverts that test
    (Fieller's). ``labels`` name ``x``, ``lo``, ``hi`` in the test."""
    name = f"{what} = {(x['mean'] - lo['mean']) / (hi['mean'] - lo['mean']):.0%}"
    words = (MET, MISSES)
    seeds = [set(s.get("seeds") or ()) for s in (x, lo, hi)]
    common = sorted(seeds[0] & seeds[1] & seeds[2]) if all("values" in s for s in (x, lo, hi)) else []
    if len(common) < 2:
        why = REPORTED if not all("values" in s for s in (x, lo, hi)) else "fewer than two seeds in all three"
        return Comparison(name, "reported", (len(common),), 0.0, name, untested=why, words=words)
    by = [dict(zip(s["seeds"], s["values"], strict=True)) for s in (x, lo, hi)]
    xs, ls, hs = (np.array([d[k] for k in common]) for d in by)
    u, v = xs - ls, hs - ls
    n, share = len(common), float(u.mean() / v.mean())
    contrast = u - goal * v
    p = float(stats.ttest_1samp(contrast, 0.0).pvalue) if contrast.std() > 0 else float(contrast.mean() == 0)

    def p_at(theta: float) -> float:
        c = u - theta * v
        return float(stats.ttest_1samp(c, 0.0).pvalue) - (1 - CONFIDENCE) if c.std() > 0 else 1.0

    ends = []
    for step in (-1.0, 1.0):  # the share's interval: where the test of u - theta v stops rejecting
        far = share + step * max(1.0, abs(share))
        while p_at(far) > 0 and abs(far - share) < 1e3:
            far = share + 2 * (far - share)
        ends.append(optimize.brentq(p_at, share, far) if p_at(far) <= 0 else step * math.inf)
    text = (
        f"{name}, {CONFIDENCE:.0%} CI [{ends[0]:.0%}, {ends[1]:.0%}], target >= {goal:.0%}; paired t-test of "
        f"{labels[0]} - {labels[1]} - {goal:g} ({labels[2]} - {labels[1]}), {n} seeds"
    )
    se, gap = float(contrast.std(ddof=1) / math.sqrt(n)), float(v.mean())
    return Comparison(
        name, "contrast", (n,), share, text, p=p, claimed=float(contrast.mean()) > 0, words=words,
        key=(name, tuple(xs), tuple(ls), tuple(hs), goal),
        detect=lambda level: f"a share ±{_t_detectable(se, n - 1, level) / abs(gap):.0%} from {goal:.0%}",
    )  # fmt: skip


def std_ratio_below(a: dict, b: dict, name_a: str, name_b: str) -> Comparison:
    """The claim "``a`` varies less over trials than ``b``" on paired trials (common seeds): the
    Pitman-Morgan test (SciPy's ``pearsonr`` of the pairs' sums and differences, whose
    correlation is zero exactly where the two variances are equal); the ratio of standard
    deviations with the 95 % interval that inverts the same test."""
    label = f"std ratio {name_a} / {name_b}"
    pairs = _pairs(a, b) if "values" in a and "values" in b else None
    if pairs is None or len(pairs[0]) < 4:
        why = REPORTED if pairs is None and not ("values" in a and "values" in b) else "fewer than 4 paired trials"
        return Comparison(label, "reported", (0,), 1.0, label, untested=why)
    x, y = pairs
    n = len(x)
    ratio = float(x.std(ddof=1) / y.std(ddof=1))

    def p_at(rho: float) -> float:
        with warnings.catch_warnings():  # far out, the sums or the differences are nearly constant
            warnings.simplefilter("ignore", stats.NearConstantInputWarning)
            return float(stats.pearsonr(x + rho * y, x - rho * y).pvalue) - (1 - CONFIDENCE)

    lo, hi = optimize.brentq(p_at, ratio * 1e-6, ratio), optimize.brentq(p_at, ratio, ratio * 1e6)
    p = float(stats.pearsonr(x + y, x - y).pvalue)
    r_ab = float(stats.pearsonr(x, y).statistic)

    def detect(level: float) -> str:  # Fisher's z of the sums' and differences' correlation
        k = (stats.norm.ppf(1 - level / 2) + stats.norm.ppf(POWER)) / math.sqrt(n - 3)

        def corr(lam: float) -> float:
            return (lam**2 - 1) / math.sqrt((lam**2 + 1) ** 2 - 4 * r_ab**2 * lam**2)

        return f"a ratio of {optimize.brentq(lambda lam: corr(lam) + math.tanh(k), 1e-9, 1.0):.2f} (Fisher's z)"

    text = (
        f"{label} = {ratio:.2f}, {CONFIDENCE:.0%} CI [{lo:.2f}, {hi:.2f}]; Pitman-Morgan test (SciPy's pearsonr "
        f"of the pairs' sums and differences), {n} seeds"
    )
    return Comparison(label, "std ratio", (n,), ratio, text, p=p, claimed=ratio < 1, key=(label, tuple(x), tuple(y)),
                      detect=detect)  # fmt: skip


@functools.cache
def false_positives(kind: str, n: tuple[int, ...], lognormal: bool = False, reps: int = REPS, seed: int = 0) -> float:
    """The share of ``reps`` simulated samples without any difference in which the test ``kind``
    (:data:`TESTS`) at ``n`` trials (pairs; for Welch's test, trials on each side) rejects at
    :data:`ALPHA`; normal data, or lognormal with sigma :data:`LOGNORMAL_SIGMA` (skewed)."""
    rng = np.random.default_rng([seed, list(TESTS).index(kind), *n, int(lognormal)])

    def draw(k: int) -> np.ndarray:
        if lognormal:
            return rng.lognormal(0.0, LOGNORMAL_SIGMA, (reps, k))
        return rng.standard_normal((reps, k))

    if kind == "paired":
        p = stats.ttest_rel(draw(n[0]), draw(n[0]), axis=1).pvalue
    elif kind == "welch":
        p = stats.ttest_ind(draw(n[0]), draw(n[-1]), axis=1, equal_var=False).pvalue
    elif kind == "one-sample":  # against the distribution's own mean
        p = stats.ttest_1samp(draw(n[0]), math.exp(LOGNORMAL_SIGMA**2 / 2) if lognormal else 0.0, axis=1).pvalue
    elif kind == "contrast":  # x - lo - 0.9 (hi - lo) of three configurations alike
        x, lo, hi = draw(n[0]), draw(n[0]), draw(n[0])
        p = stats.ttest_1samp(x - lo - 0.9 * (hi - lo), 0.0, axis=1).pvalue
    elif kind == "std ratio":
        a, b = draw(n[0]), draw(n[0])
        p = stats.pearsonr(a + b, a - b, axis=1).pvalue
    else:
        raise ValueError(f"no calibration for the test {kind!r}")
    return float(np.mean(p <= ALPHA))


def monte_carlo_error(reps: int = REPS) -> float:
    """Two standard errors of a simulated false-positive rate of :data:`ALPHA`."""
    return 2 * math.sqrt(ALPHA * (1 - ALPHA) / reps)


def _trials(kind: str, n: tuple[int, ...]) -> str:
    if kind == "welch":
        return f"{n[0]} and {n[-1]} trials"
    return f"{n[0]} {'trials' if kind == 'one-sample' else 'seeds'}"


def rule_section(families: list[Family], level: str = "##") -> list[str]:
    """The page's "The verdict rule" section: the tests its verdicts used, its families and
    their sizes, what is paired, what stays untested, and each test's calibration at the
    page's n (:func:`false_positives`), with a warning where skewed data exceed the level."""
    tests = [c for f in families for c in f.tests]
    kinds = dict.fromkeys((c.kind, c.n) for c in tests)
    used = {k for k, _ in kinds}
    sizes = ", ".join(f"{f.name} ({f.m} test{'s' if f.m != 1 else ''})" for f in families)
    lines = [
        f"{level} The verdict rule",
        "",
        f"Every verdict on this page is a two-sided test at α = {ALPHA:g} on the trials' own values (SciPy's tests), "
        f"with Holm's correction inside each family: {sizes}.",
    ]
    how = []
    if "paired" in used or "contrast" in used or "std ratio" in used:
        how.append(
            "Configurations of one run share their seeds (trial k of each starts from seed k and meets the same "
            "evaluation episodes), so two of them are compared by the paired t-test (`scipy.stats.ttest_rel`) on "
            "their trials of one seed"
        )
    if "welch" in used:
        how.append(
            "samples without common seeds, a target that is a measured run's mean among them, by Welch's t-test "
            "(`scipy.stats.ttest_ind`, unequal variances) with both sets of trials"
        )
    if "one-sample" in used:
        how.append("a fixed target (a number without trials) by the one-sample t-test (`scipy.stats.ttest_1samp`)")
    if "contrast" in used:
        how.append(
            "a share of a gap by the paired t-test of its contrast per seed, its interval by inverting that test "
            "(Fieller's)"
        )
    if "std ratio" in used:
        how.append(
            "a ratio of standard deviations by the Pitman-Morgan test (`scipy.stats.pearsonr` of the pairs' sums "
            "and differences), its interval by inverting it"
        )
    if how:
        lines[-1] += " " + "; ".join(how)[0].upper() + "; ".join(how)[1:] + "."
    lines[-1] += (
        f" Each verdict gives its estimate with the {CONFIDENCE:.0%} interval of its test (not corrected for the "
        f"family), the test's p and Holm's; each \"not distinguishable\" the difference its test detects with "
        f"{POWER:.0%} power at its n, its observed spread and the family's level α/m."
    )
    untested = [c for f in families for c in f.planned if c.p is None]
    reported = [c for c in untested if c.untested == REPORTED]
    if reported:
        lines[-1] += (
            " 1 of the page's comparisons is of a number whose stored run keeps no per-trial values: it is"
            if len(reported) == 1
            else f" {len(reported)} of the page's comparisons are of numbers whose stored run keeps no per-trial "
            "values: they are"
        ) + " reported (mean ± s.e.), untested until the run is made again."
    if len(untested) > len(reported):
        lines[-1] += f" {len(untested) - len(reported)} more are not tested, each saying why."
    if not kinds:
        return lines + ["", "No verdict on this page ran a test.", ""]
    err = monte_carlo_error()
    lines += [
        "",
        f"Calibration at this page's n: the share of {REPS} simulated samples without any difference in which each "
        f"test rejects at α = {ALPHA:g} (Monte Carlo error ±{err:.1%} at two standard errors; "
        "`replan_torch.pages.verdict.false_positives`):",
        "",
        f"| test | trials | normal data | lognormal data (σ {LOGNORMAL_SIGMA:g}) |",
        "|---|---|---|---|",
    ]
    above: dict[str, list[str]] = {"normal": [], "skewed": []}
    for kind, n in kinds:
        rates = {"normal": false_positives(kind, n), "skewed": false_positives(kind, n, lognormal=True)}
        lines.append(f"| {TESTS[kind]} | {_trials(kind, n)} | {rates['normal']:.1%} | {rates['skewed']:.1%} |")
        names = list(dict.fromkeys(c.label for c in tests if (c.kind, c.n) == (kind, n)))
        which = "; ".join(names) if len(names) <= 3 else f"its {len(names)} verdicts here"
        test = TESTS[kind] if kind == "welch" else f"the {TESTS[kind]}"
        for data, rate in rates.items():
            if rate > ALPHA + err:
                above[data].append(f"{test} at {_trials(kind, n)} rejects {rate:.1%} of true nulls ({which})")
    if above["normal"]:
        lines += [
            "",
            "On normal data " + "; ".join(above["normal"]) + f": more than α = {ALPHA:g} plus the Monte Carlo error, "
            "so these verdicts are less certain than α says.",
        ]
    if above["skewed"]:
        lines += [
            "",
            "On skewed data " + "; ".join(above["skewed"]) + f": where such a measure is skewed over the trials, its "
            f"verdict is less certain than α = {ALPHA:g} says.",
        ]
    return lines + [""]


def next_run(rows: list[tuple[str, object]], n_trials: int) -> list[str]:
    """For a run whose trials are too few to detect the effects its comparisons are about: for
    each test of ``rows`` (``(what, verdict)``, judged; a claim made of several: each part) that
    the run does not decide (not distinguishable, or untested), the effect it is about (this run's
    difference, on either side: the tests are two-sided) and the trials per configuration for
    which its test detects it with 80 % power at the level α/m of its family, m counting every
    comparison of the family (the next run tests them all), from this run's spread (a reported
    number's as if unpaired). Returns a table and a sentence: the trials the next run needs."""
    lines = [
        f"| comparison | verdict | the effect (this run's difference) | trials for {POWER:.0%} power |",
        "|---|---|---|---|",
    ]
    needs: dict[str, list[int]] = {}
    more: dict[str, list[str]] = {}
    for what, verdict in rows:
        if verdict.word in (HOLDS, FAILS, MET, MISSES, PREMISE):  # decided, as a whole
            continue
        leaves = _leaves(verdict)
        for c in leaves:
            if c.word in (HOLDS, FAILS, MET, MISSES) or c.plan is None:
                continue
            name = what if len(leaves) == 1 else f"{what}: {c.label}"
            effect = abs(c.estimate)
            need = c.plan(effect, ALPHA / max(1, len(c.family.planned))) if effect > 0 else None
            side = "" if c.claimed or effect == 0 else " (against the claim)"
            needs.setdefault(c.family.name, [])
            if effect == 0:
                cell = "none: no difference to detect"
            elif need is None:
                cell = f"more than {MAX_TRIALS}"
                more.setdefault(c.family.name, []).append(name)
            else:
                cell = str(need)
                needs[c.family.name].append(need)
            lines.append(f"| {name} | {c.word} | {c.estimate:+.{c.digits}f}{side} | {cell} |")
    if len(lines) == 2:
        return []
    lines.append("")
    for family, found in needs.items():
        if not found:
            continue
        short = sum(k > n_trials for k in found)
        beyond = more.get(family, [])
        lines.append(
            f"For {family}: detecting each effect that {MAX_TRIALS} trials can detect with {POWER:.0%} power takes "
            f"**{max(found)} trials** per configuration (this run: {n_trials}; effects that need more than "
            f"{n_trials}: {short} of {len(found)})."
            + (f" Beyond {MAX_TRIALS} trials: {'; '.join(beyond)}." if beyond else "")
        )
        lines.append("")
    return lines


def timing_target(
    measured: float, budget: float, unit: str = "", higher_is_better: bool = False, digits: int = 1
) -> Verdict:
    """A single timing against its budget (``higher_is_better`` for a speed-up against its
    least): met where it is within it, missed otherwise, with the ratio to the budget.

    Examples:
        >>> str(timing_target(45.1, 25, " ms"))
        'misses (45.1 ms against 25 ms, a single timing: 1.80x the budget)'
        >>> str(timing_target(4.44, 4, "x", higher_is_better=True, digits=2))
        'met (4.44x against at least 4x, a single timing)'
    """
    within = measured >= budget if higher_is_better else measured <= budget
    least = "at least " if higher_is_better else ""
    test = f"{measured:.{digits}f}{unit} against {least}{budget:g}{unit}, a single timing"
    if within:
        return Verdict(MET, test)
    return Verdict(MISSES, test + f": {measured / budget:.2f}x the budget")


def timing_cell(measured: float, budget: float, higher_is_better: bool = False) -> str:
    """:func:`timing_target`'s word in a table's cell, with the ratio to the budget when missed."""
    word = timing_target(measured, budget, higher_is_better=higher_is_better).word
    return word if word == MET else f"{word}: {measured / budget:.2f}x the budget"


def premise_fails(why: str) -> Verdict:
    """A claim or a target whose premise did not happen in the run (``why`` says what)."""
    return Verdict(PREMISE, why)


def untested(why: str) -> Verdict:
    """A claim the run cannot test (``why`` says why, e.g. the configuration was not run)."""
    return Verdict(UNTESTED, why)


def hypothesis(text: str) -> str:
    """An explanation no run of the page tests, marked as such."""
    return f"*Hypothesis, not tested by these runs:* {text}"


@dataclass(frozen=True)
class Claim:
    """A claim of the thesis for an experiment, in its own words.

    Args:
        quote: the thesis's sentence(s), verbatim.
        where: its section and figure or table, e.g. ``"§5.1, Table 1"``.
        test: how the page tests it, in a sentence.
    """

    quote: str
    where: str
    test: str


def claims_section(checked: list, measure: str, level: str = "##") -> list[str]:
    """The lines of a page's "The thesis's claims" section (a heading of ``level``): each claim
    quoted with where it stands, the page's test and its verdict (judged: :func:`judge`);
    ``measure`` says what the tests compare."""
    lines = [
        f"{level} The thesis's claims",
        "",
        f"Each claim in the thesis's words, how this page tests it, and the verdict. The tests compare {measure}; "
        f"{RULE}.",
        "",
    ]
    for i, (claim, verdict) in enumerate(checked, 1):
        lines += [
            f'{i}. "{claim.quote}" ({claim.where})',
            f"   Test: {claim.test} Verdict: **{verdict.word}** ({verdict.test}).",
            "",
        ]
    return lines
