"""The command line of ``trainers/more.py``: one option per :class:`TrialConfig` field.

Every value is checked while parsing, before anything runs, by the same checks as the
dataclass, so an error names the option and the allowed range. ``--help`` gives each
option one default and, for the chosen ``--experiment``, the values it really uses.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib

from trainers.configs import TrialConfig
from trainers.experiments import Experiment, experiments
from trainers.layout import folder

TRUE, FALSE = ("true", "yes", "1"), ("false", "no", "0")
DESCRIPTION = (
    "Learn replanning policies with contextual MORE on the thesis's tasks: hole reaching (perturbed and "
    "partially observable, §5.1-5.2), table tennis (§5.3) and ball catching with transfer (§5.4), and on "
    "gymnasium arms. Each configuration of the chosen experiment runs for several trials; the run folder gets "
    "checkpoints, CSV metrics, summary.json and learning_curves.png, and a results table is printed."
)


def parse_bool(text: str) -> bool:
    word = text.strip().lower()
    if word in TRUE:
        return True
    if word in FALSE:
        return False
    raise argparse.ArgumentTypeError(f"must be one of true/false/yes/no/1/0, got {text!r}")


def _typed(f: dataclasses.Field):
    """An argparse type: convert to the field's type, then apply its check."""
    kind = {"bool": parse_bool, "int": int, "float": float, "str": str}[
        f.type if isinstance(f.type, str) else f.type.__name__
    ]

    def convert(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {f.metadata['check'](None)}, got {text!r}") from None
        expected = f.metadata["check"](value)
        if expected is not None:
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text!r}")
        return value

    convert.__name__ = f.name  # argparse names the type in some messages
    return convert


def _positive(name: str):
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
        return value

    convert.__name__ = name
    return convert


def _uses(exp_name: str, exp: Experiment, field: str) -> str:
    """What the experiment's configurations set ``field`` to, e.g. ``quick uses 150``."""
    groups: dict = {}
    for c in exp.configs:
        value = getattr(c, field)
        groups.setdefault(str(value).lower() if isinstance(value, bool) else repr(value), []).append(
            c.name.split("/", 1)[-1]
        )
    if len(groups) == 1:
        return f"{exp_name} uses {next(iter(groups))}"
    parts = [f"{value} ({', '.join(names)})" for value, names in groups.items()]
    return f"{exp_name} uses " + "; ".join(parts)


EXAMPLES = """examples:
  python trainers/more.py                                        the quick experiment (a few minutes)
  python trainers/more.py --experiment thesis --trials 5          thesis §5.1-5.2 with 5 trials each
  python trainers/more.py --only oracle --n-iterations 50 --seed 7 --out runs/try
  python trainers/more.py --experiment table_tennis --only no-replanning --workers 1
  python trainers/more.py --experiment quick --help               the values quick uses, option by option

An interrupted run resumes from its checkpoints when the same command is run again.
"""
USAGE = "trainers/more.py [--experiment NAME] [--only TEXT] [--trials N] [--seed N] [--out DIR] [options]"
# The option groups of --help, in the order a user reads them; every TrialConfig field is in one.
GROUPS = {
    "the task": (
        "task", "variant", "n_plans", "stationary", "oracle", "replan_mode", "domain", "trace", "late_start",
        "filter_accel_std", "limits", "bound", "env_id", "init_from",
    ),
    "the learner (MORE)": (
        "n_iterations", "n_samples", "buffer_size", "epsilon", "gamma", "h0", "init_std", "more_options", "ridge",
    ),
    "context features": (
        "features", "scan_points", "feature_dim", "encoder_every", "predictor_flights", "predictor_steps",
    ),
    "evaluation and bookkeeping": ("n_eval", "checkpoint_every", "sim_threads", "logger"),
}  # fmt: skip


class _Parser(argparse.ArgumentParser):
    """An error is one usage line and the message, with the nearest option for a misspelt one."""

    def error(self, message: str):
        unknown = message.split(": ", 1)[1].split() if message.startswith("unrecognized arguments") else []
        options = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        for word in unknown:
            near = difflib.get_close_matches(word.split("=", 1)[0], options, n=1, cutoff=0.6)
            if near:
                message += f" (did you mean {near[0]}?)"
                break
        self.exit(2, f"usage: {self.prog} [options] (see --help)\n{self.prog}: error: {message}\n")


def build_parser(experiment: str = "quick") -> argparse.ArgumentParser:
    exps = experiments()
    exp = exps.get(experiment, exps["quick"])
    shown = experiment if experiment in exps else "quick"
    p = _Parser(
        prog="trainers/more.py",
        usage=USAGE,
        description=DESCRIPTION,
        epilog="experiments:\n" + "\n".join(f"  {k}: {v.description}" for k, v in exps.items()) + "\n\n" + EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run = p.add_argument_group("what to run")
    run.add_argument(
        "--experiment", default="quick", choices=sorted(exps), metavar="NAME",
        help="named experiment to run (default: quick; the list is below)",
    )  # fmt: skip
    run.add_argument("--only", default=None, metavar="TEXT", help="run only configurations whose name contains TEXT")
    run.add_argument(
        "--trials",
        type=_positive("trials"),
        default=None,
        metavar="N",
        help=f"trials per configuration (default: the experiment's; {shown} runs {exp.n_trials})",
    )
    run.add_argument(
        "--seed",
        type=_typed(next(f for f in dataclasses.fields(TrialConfig) if f.name == "seed")),
        default=None,
        metavar="N",
        help="seed of the first trial; trial k uses seed N + k (default: 0)",
    )
    run.add_argument(
        "--out", type=folder, default=None, metavar="DIR", help="output folder (default: runs/<experiment>)"
    )
    run.add_argument(
        "--note",
        default=None,
        metavar="TEXT",
        help="a sentence kept with the run (DIR/note.md) and printed on its results page, e.g. how it departs "
        "from the experiment's protocol",
    )
    how = p.add_argument_group("how it runs")
    how.add_argument(
        "--workers", type=_positive("workers"), default=2, metavar="N",
        help="trials run side by side in processes (default: 2)",
    )  # fmt: skip
    how.add_argument(
        "--batch-trials",
        default="auto",
        choices=("auto", "true", "false"),
        help="run a configuration's trials as one batch, with the same numbers as trial by trial (true: hole "
        "reaching and the MuJoCo ball tasks; auto: hole reaching only; false: trial by trial)",
    )
    how.add_argument(
        "--backend",
        default="local",
        choices=("local", "ray"),
        help="local: --workers processes here; ray: Ray tasks (the distributed extra), on a local Ray of "
        "--workers CPUs or the cluster at --address, with --out on a file system every node sees",
    )
    how.add_argument("--address", default=None, help="with --backend ray: the Ray cluster's address (e.g. auto)")
    fields = {f.name: f for f in dataclasses.fields(TrialConfig)}
    for title, names in GROUPS.items():
        group = p.add_argument_group(
            title, f"Each sets the field in every configuration of the experiment; shown for --experiment {shown}."
        )
        for name in names:
            f = fields[name]
            group.add_argument(
                f"--{f.name.replace('_', '-')}",
                type=_typed(f),
                default=None,
                metavar=f.type.upper() if isinstance(f.type, str) else f.type.__name__.upper(),
                help=f"{f.metadata['help']} ({_uses(shown, exp, f.name)})",
            )
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--experiment", default="quick")
    known, _ = pre.parse_known_args(argv)
    return build_parser(known.experiment).parse_args(argv)


def overrides(args: argparse.Namespace) -> dict:
    """The fields given on the command line (``--seed`` included: the first trial's seed)."""
    return {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrialConfig)
        if getattr(args, f.name, None) is not None
    }
