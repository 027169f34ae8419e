"""The command line of ``trainers/more.py``: the trial's options and those of the experiment's tasks.

The chosen ``--experiment`` decides which tasks' options are offered: every field of
:class:`~replan_torch.trainers.configs.TrialConfig` and every field of the options of each task
its configurations use (:mod:`replan_torch.tasks`), generated from their dataclasses. Every
value is checked while parsing, before anything runs, by the same checks as the dataclasses, so
an error names the option and the allowed range; an option of a task the experiment does not
use names the task that owns it. ``--help`` gives each option one default and, for the chosen
experiment, the values it really uses. Nothing here imports torch: ``--help`` and a usage error
come at once, and the trainer imports the rest after the arguments are read.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import os
import sys

from replan_torch import tasks
from replan_torch.trainers.configs import TrialConfig, task_of, trial_options
from replan_torch.trainers.layout import folder

TRUE, FALSE = ("true", "yes", "1"), ("false", "no", "0")
DEFAULT_EXPERIMENT = "quick"  # the README's main job
DESCRIPTION = (
    "Learn replanning policies with contextual MORE on the registered tasks ({tasks}) and on tasks of your own "
    "(--task-module). Each configuration of the chosen experiment runs for several trials; the run folder gets "
    "checkpoints, CSV metrics, summary.json and learning_curves.png, and a results table is printed."
)
EXAMPLES = """examples:
  python trainers/more.py                                        the quick experiment (a few minutes)
  python trainers/more.py --experiment thesis --trials 5          thesis §5.1-5.2 with 5 trials each
  python trainers/more.py --only oracle --n-iterations 50 --seed 7 --out runs/try
  python trainers/more.py --experiment thesis --only partial/ --workers 1
  python trainers/more.py --task-module my_robot.tasks --experiment my_task     a task of your own
  python trainers/more.py --experiment quick --help               the values quick uses, option by option

An interrupted run resumes from its checkpoints when the same command is run again.
"""
USAGE = "trainers/more.py [--experiment NAME] [--only TEXT] [--trials N] [--seed N] [--out DIR] [options]"
# The trial's option groups of --help, in the order a user reads them; every trial option is in one.
GROUPS = {
    "the policy": ("n_plans", "stationary", "replan_mode", "init_from"),
    "the learner (MORE)": (
        "n_iterations", "n_samples", "buffer_size", "epsilon", "gamma", "h0", "init_std", "more_options", "ridge",
    ),
    "evaluation and bookkeeping": ("n_eval", "checkpoint_every", "sim_threads", "logger"),
}  # fmt: skip


def parse_bool(text: str) -> bool:
    word = text.strip().lower()
    if word in TRUE:
        return True
    if word in FALSE:
        return False
    raise argparse.ArgumentTypeError(f"must be one of true/false/yes/no/1/0, got {text!r}")


def _typed(fs: list[dataclasses.Field]):
    """An argparse type: convert to the fields' type, then apply their checks (an option that
    several tasks have takes a value any of them accepts; each configuration checks its own)."""
    f = fs[0]
    kind = {"bool": parse_bool, "int": int, "float": float, "str": str}[
        f.type if isinstance(f.type, str) else f.type.__name__
    ]

    def convert(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {f.metadata['check'](None)}, got {text!r}") from None
        expected = [g.metadata["check"](value) for g in fs]
        if all(e is not None for e in expected):
            raise argparse.ArgumentTypeError(f"must be {' or '.join(dict.fromkeys(expected))}, got {text!r}")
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


def _uses(exp_name: str, configs: list[TrialConfig], field: str) -> str:
    """What the experiment's configurations set ``field`` to, e.g. ``quick uses 150``."""
    groups: dict = {}
    for c in configs:
        values = c.to_dict()
        if field not in values:
            continue
        value = values[field]
        groups.setdefault(str(value).lower() if isinstance(value, bool) else repr(value), []).append(
            c.name.split("/", 1)[-1]
        )
    if len(groups) == 1:
        return f"{exp_name} uses {next(iter(groups))}"
    parts = [f"{value} ({', '.join(names)})" for value, names in groups.items()]
    return f"{exp_name} uses " + "; ".join(parts)


def experiment_configs(experiment: tasks.Experiment) -> list[TrialConfig]:
    """The experiment's configurations as trial configurations."""
    return [TrialConfig.from_dict(c) for c in experiment.configs]


def _flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


class _Parser(argparse.ArgumentParser):
    """An error is one usage line and the message: the nearest option for a misspelt one, the
    task that owns an option the experiment's tasks lack."""

    experiment: str = DEFAULT_EXPERIMENT
    tasks_used: tuple[str, ...] = ()

    def error(self, message: str):
        unknown = message.split(": ", 1)[1].split() if message.startswith("unrecognized arguments") else []
        options = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        for word in unknown:
            flag = word.split("=", 1)[0]
            owners = tasks.owners(flag.removeprefix("--").replace("-", "_")) if flag.startswith("--") else []
            if owners:
                used = ", ".join(self.tasks_used)
                message = (
                    f"{flag} is an option of the {' and '.join(owners)} task{'s' * (len(owners) > 1)}; the "
                    f"configurations of --experiment {self.experiment} are of {used} (see --help)"
                )
                break
            near = difflib.get_close_matches(flag, options, n=1, cutoff=0.6)
            if near:
                message += f" (did you mean {near[0]}?)"
                break
        self.exit(2, f"usage: {self.prog} [options] (see --help)\n{self.prog}: error: {message}\n")


def _listed(exps: dict) -> list[str]:
    """The experiments in the order --help lists them: the default first, then by name."""
    return sorted(exps, key=lambda name: (name != DEFAULT_EXPERIMENT, name))


def build_parser(experiment: str = DEFAULT_EXPERIMENT) -> argparse.ArgumentParser:
    exps = tasks.experiments()
    shown = experiment if experiment in exps else DEFAULT_EXPERIMENT
    exp = exps[shown]
    configs = experiment_configs(exp)
    p = _Parser(
        prog="trainers/more.py",
        usage=USAGE,
        description=DESCRIPTION.format(tasks=", ".join(tasks.tasks())),
        epilog="experiments:\n" + "\n".join(f"  {k}: {exps[k].description}" for k in _listed(exps)) + "\n\n" + EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,  # --n-iteration is a misspelling, not --n-iterations
    )
    p.experiment, p.tasks_used = shown, exp.tasks
    run = p.add_argument_group("what to run")
    run.add_argument(
        "--experiment", default=DEFAULT_EXPERIMENT, choices=_listed(exps), metavar="NAME",
        help=f"named experiment to run (default: {DEFAULT_EXPERIMENT}; the list is below)",
    )  # fmt: skip
    run.add_argument(
        "--task-module",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first (e.g. my_robot.tasks): a module of your own that registers tasks and "
        "experiments (replan_torch.tasks.register); repeatable",
    )
    run.add_argument("--only", default=None, metavar="TEXT", help="run only configurations whose name contains TEXT")
    run.add_argument(
        "--trials",
        type=_positive("trials"),
        default=None,
        metavar="N",
        help=f"trials per configuration (default: the experiment's; {shown} runs {exp.n_trials})",
    )
    seed = next(f for f in trial_options() if f.name == "seed")
    run.add_argument(
        "--seed",
        type=_typed([seed]),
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
        help="run a configuration's trials as one batch, with the same numbers as trial by trial (true: where the "
        "task's env takes trial seeds; auto: where the task batches by default; false: trial by trial)",
    )
    how.add_argument(
        "--backend",
        default="local",
        choices=("local", "ray"),
        help="local: --workers processes here; ray: Ray tasks (the distributed extra), on a local Ray of "
        "--workers CPUs or the cluster at --address, with --out on a file system every node sees",
    )
    how.add_argument("--address", default=None, help="with --backend ray: the Ray cluster's address (e.g. auto)")
    note = f"Each sets the field in every configuration of the experiment; shown for --experiment {shown}."
    trial = {f.name: f for f in trial_options()}
    groups = [(title, [trial[n] for n in names], configs) for title, names in GROUPS.items()]
    owned: dict[str, list] = {}  # option -> (task, field) of the experiment's tasks that have it
    for name in exp.tasks:
        for f in dataclasses.fields(task_of(name).options):
            owned.setdefault(f.name, []).append((name, f))
    for name in exp.tasks:
        own = [f for f in dataclasses.fields(task_of(name).options) if owned[f.name][0][0] == name]
        if own:
            used = [c for c in configs if c.task == name]
            groups.insert(-1, (f"the {name} task", own, used))
    for title, fs, used in groups:
        group = p.add_argument_group(title, note)
        for f in fs:
            checks = [g for _, g in owned.get(f.name, [(None, f)])]
            helps = [(t, g.metadata["help"]) for t, g in owned.get(f.name, [])]
            text = f.metadata["help"] if len(helps) < 2 else "; ".join(f"{t}: {h}" for t, h in helps)
            group.add_argument(
                _flag(f.name),
                type=_typed(checks),
                default=None,
                metavar=f.type.upper() if isinstance(f.type, str) else f.type.__name__.upper(),
                help=f"{text} ({_uses(shown, configs if len(helps) > 1 else used, f.name)})",
            )
    return p


def quiet_interrupt() -> None:
    """A Ctrl-C before the run begins (while torch and the tasks' envs are imported) ends in one
    line and status 130, not a traceback; :func:`replan_torch.trainers.more.main` takes Ctrl-C
    over from there (stopping the workers between iterations)."""
    import signal

    def stop(signum, frame):
        sys.stderr.write("trainers/more.py: interrupted while starting; nothing was run\n")
        sys.stderr.flush()
        # Not SystemExit: the signal can land inside a callback (a weakref's, during an import),
        # where Python prints the exception as "ignored" and goes on. Nothing has been written
        # yet, so ending the process at once loses nothing.
        os._exit(130)

    signal.signal(signal.SIGINT, stop)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--experiment", default=DEFAULT_EXPERIMENT)
    pre.add_argument("--task-module", action="append", default=[])
    known, _ = pre.parse_known_args(argv)
    for module in known.task_module:
        try:
            tasks.load_module(module)
        except ImportError as err:  # a usage error like any other: one line, status 2
            _Parser(prog="trainers/more.py").error(f"--task-module {module}: {err}")
    return build_parser(known.experiment).parse_args(argv)


def overrides(args: argparse.Namespace) -> dict:
    """The options given on the command line (``--seed`` included: the first trial's seed), the
    trial's and the tasks' alike."""
    skip = {
        "experiment",
        "task_module",
        "only",
        "trials",
        "out",
        "note",
        "workers",
        "batch_trials",
        "backend",
        "address",
    }
    return {k: v for k, v in vars(args).items() if k not in skip and v is not None}


def main(argv: list[str] | None = None) -> dict:
    """The trainer's console command (``replan-train``): the arguments read before anything heavy
    is imported, then :func:`replan_torch.trainers.more.main`."""
    quiet_interrupt()
    parse_args(argv)
    from replan_torch.trainers import more

    return more.main(sys.argv[1:] if argv is None else argv)
