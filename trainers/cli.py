"""The command line of ``trainers/more.py``: one option per :class:`TrialConfig` field.

Every value is checked while parsing, before anything runs, by the same checks as the
dataclass, so an error names the option and the allowed range. ``--help`` gives each
option one default and, for the chosen ``--experiment``, the values it really uses.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from trainers.configs import TrialConfig
from trainers.experiments import Experiment, experiments

TRUE, FALSE = ("true", "yes", "1"), ("false", "no", "0")
DESCRIPTION = (
    "Contextual MORE for replanning policies on the thesis's three tasks: hole reaching (perturbed and "
    "partially observable, §5.1-5.2), table tennis (§5.3) and ball catching with transfer (§5.4)."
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


def build_parser(experiment: str = "quick") -> argparse.ArgumentParser:
    exps = experiments()
    exp = exps.get(experiment, exps["quick"])
    shown = experiment if experiment in exps else "quick"
    p = argparse.ArgumentParser(
        prog="trainers/more.py",
        description=DESCRIPTION,
        epilog="Experiments: " + "; ".join(f"{k}: {v.description}" for k, v in exps.items()),
    )
    p.add_argument(
        "--experiment", default="quick", choices=sorted(exps), help="named experiment to run (default: quick)"
    )
    p.add_argument("--only", default=None, help="run only configurations whose name contains this text")
    p.add_argument(
        "--trials",
        type=_positive("trials"),
        default=None,
        help=f"trials per configuration (default: the experiment's; {shown} runs {exp.n_trials})",
    )
    p.add_argument(
        "--workers", type=_positive("workers"), default=2, help="trials run side by side in processes (default: 2)"
    )
    p.add_argument(
        "--batch-trials",
        default="auto",
        choices=("auto", "true", "false"),
        help="run a configuration's trials as one batch, the same numbers as trial by trial (trainers/batched.py; "
        "true: hole reaching and the MuJoCo ball tasks; auto: hole reaching only; false: trial by trial)",
    )
    p.add_argument(
        "--backend",
        default="local",
        choices=("local", "ray"),
        help="local: --workers processes here; ray: Ray tasks (the distributed extra), on a local Ray of "
        "--workers CPUs or the cluster at --address; checkpoints under --out (shared by the nodes)",
    )
    p.add_argument("--address", default=None, help="with --backend ray: the Ray cluster's address (e.g. auto)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: runs/<experiment>)")
    overrides = p.add_argument_group(
        "overrides", f"Each sets the field in every configuration of the experiment; shown for --experiment {shown}."
    )
    for f in dataclasses.fields(TrialConfig):
        if f.name in ("name", "seed"):
            continue
        overrides.add_argument(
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
    """The fields given on the command line."""
    return {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrialConfig)
        if getattr(args, f.name, None) is not None
    }
