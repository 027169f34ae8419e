"""Contextual MORE for replanning policies: hole reaching, table tennis and ball catching (thesis §5).

    python trainers/more.py                          # the quick experiment (a few minutes)
    python trainers/more.py --experiment thesis --workers 2
    python trainers/more.py --experiment table_tennis --workers 1
    python trainers/more.py --experiment ball_catching
    python trainers/more.py --experiment quick --n-iterations 50 --trials 2 --out runs/try

Per trial: a TorchRL ``Collector`` gathers ``n_samples`` complete episodes per
iteration (one TorchRL step per planning segment), ``MORE.step`` updates the policy in
place, metrics go to TorchRL's CSV logger and a checkpoint is written every
``checkpoint_every`` iterations (the previous one kept, :mod:`trainers.checkpoints`). An
interrupted run, even one killed with ``SIGKILL``, resumes from its checkpoints with the
same result and the same CSVs as an uninterrupted one: every iteration's randomness is
seeded from ``(seed, iteration)``. Workers die with the trainer and one run holds an
output folder at a time (:mod:`trainers.workers`). At the end: ``summary.json`` (final returns over trials, wall
times, the full configs), a results table and ``learning_curves.png``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import os
import shlex
import sys
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs import ExcludeTransform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers import CSVLogger
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a checkout too

from envs.hole_reaching import HoleReachingEnv  # noqa: E402
from replan_torch import MORE, QuadraticRewardModel, ReplanningPolicy  # noqa: E402
from trainers.checkpoints import CheckpointError, check_config, load_checkpoint, save_checkpoint, trim_metrics  # noqa: E402
from trainers.cli import overrides, parse_args  # noqa: E402
from trainers.configs import TrialConfig, more_options  # noqa: E402
from trainers.experiments import experiments  # noqa: E402
from trainers.features import (  # noqa: E402
    actor,
    env_options,
    fit_due,
    fitted,
    make_encoder,
    make_encoder_fit,
    prepare,
)
from trainers.workers import RunLocked, init_worker, run_lock  # noqa: E402

METRICS = ("mean_return", "eta", "omega", "kl", "entropy", "beta", "r2")
EVAL_SEED = 1_000_003  # the same evaluation episodes for every configuration and trial


def iteration_seed(seed: int, iteration: int) -> int:
    return seed * 1_000_003 + iteration


def make_env(cfg: TrialConfig, n_envs: int, seed: int, trial_seeds: list[int] | None = None):
    """The configuration's env; the MuJoCo tasks are imported only when asked for, so that
    hole reaching needs no ``robots`` extra. ``trial_seeds`` (hole reaching and the MuJoCo
    ball tasks): several trials in one batch (:mod:`trainers.batched`). With a context encoder (``cfg.features``)
    the env's own ``context`` is left out: the encoder writes that key instead."""
    env = _make_env(cfg, n_envs, seed, trial_seeds)
    if cfg.features == "default":
        return env
    return TransformedEnv(env, ExcludeTransform("context"))


def _make_env(cfg: TrialConfig, n_envs: int, seed: int, trial_seeds: list[int] | None):
    threads = cfg.sim_threads or None
    if cfg.task == "table_tennis":
        from envs.table_tennis import TableTennisEnv

        trace = {"auto": None, "on": True, "off": False}[cfg.trace]
        return TableTennisEnv(
            n_envs,
            cfg.n_plans,
            trace_context=trace,
            replan_mode=cfg.replan_mode,
            seed=seed,
            nthread=threads,
            late_start=cfg.late_start,
            trial_seeds=trial_seeds,
            **env_options(cfg),
        )
    if cfg.task == "ball_catching":
        from envs.ball_catching import BallCatchingEnv

        return BallCatchingEnv(
            n_envs,
            cfg.n_plans,
            domain=cfg.domain,
            replan_mode=cfg.replan_mode,
            seed=seed,
            nthread=threads,
            bound="box" if cfg.bound == "auto" else cfg.bound,
            trial_seeds=trial_seeds,
        )
    if cfg.task == "gym":
        from envs.gym_replanning import GymReplanningEnv

        return GymReplanningEnv(
            cfg.env_id, n_envs, cfg.n_plans, variant=cfg.variant, replan_mode=cfg.replan_mode, seed=seed
        )
    if cfg.task != "hole_reaching":
        raise ValueError(f"task must be 'hole_reaching', 'table_tennis', 'ball_catching' or 'gym', got {cfg.task!r}")
    return HoleReachingEnv(
        n_envs=n_envs,
        n_plans=cfg.n_plans,
        variant=cfg.variant,
        replan_mode=cfg.replan_mode,
        oracle=cfg.oracle,
        seed=seed,
        bound=None if cfg.bound == "auto" else cfg.bound,
        trial_seeds=trial_seeds,
        **env_options(cfg),
    )


def outcomes(batch) -> dict[str, float]:
    """Episode outcomes of a MuJoCo task's batch ``[n, n_plans]``. Table tennis: hit and
    return rates, the landing error of the returned balls (NaN when none came back) and the
    launches redrawn because they hit the net; ball catching: catch rate, mean closest
    ball-cup distance, how often the +-10 degree limit was hit and the mean peak torque
    (share of the limit); both: the share of control steps the joint velocity and
    acceleration limits changed."""
    last = batch["next"][:, -1]
    keys = last.keys()
    out = {}
    if "hit" in keys:
        returned = last["returned"].squeeze(-1) > 0
        error = last["landing_error"].squeeze(-1)[returned]
        out = {
            "hit_rate": float(last["hit"].mean()),
            "return_rate": float(returned.float().mean()),
            "landing_error": float(error.mean()) if error.numel() else float("nan"),
        }
    if "caught" in keys:
        out = {
            "catch_rate": float(last["caught"].mean()),
            "min_distance": float(last["min_distance"].mean()),
            "limit_rate": float(last["limit_hit"].mean()),
            "peak_torque": float(last["peak_torque"].mean()),
            "torque_jump": float(last["torque_jump"].mean()),
            "torque_jump_max": float(last["torque_jump"].max()),
            "max_excursion": float(last["max_excursion"].mean()),
        }
        for key in ("box_reached", "jerk_rms"):
            if key in keys:
                out[key] = float(last[key].mean())
    if "band_reached" in keys:  # hole reaching with a bound (envs.hole_reaching.MOTION_OUTCOMES)
        for key in ("limit_hit", "band_reached", "accel_peak", "accel_jump", "jerk_rms", "contact_steps"):
            out["limit_rate" if key == "limit_hit" else key] = float(last[key].mean())
        out["accel_jump_max"] = float(last["accel_jump"].max())
    if "final_distance" in keys:  # gym arms (the task's distance to success), hole reaching with a bound
        out["final_distance"] = float(last["final_distance"].mean())
    if "unstable" in keys:
        out["unstable_rate"] = float(last["unstable"].mean())
    if "rate_limited" in keys:  # share of control steps whose command the joint limits changed
        out["rate_limited"] = float(last["rate_limited"].mean())
    if "redrawn" in keys:  # launches drawn again per episode (their balls hit the net)
        out["redrawn"] = float(last["redrawn"].mean())
    return out


@torch.no_grad()
def evaluate(policy, cfg: TrialConfig) -> dict[str, float]:
    """Mean return (and the task's outcomes) of the policy's mean on ``n_eval`` fixed episodes;
    ``policy``: the :class:`ReplanningPolicy`, or the encoder and policy in sequence."""
    env = make_env(cfg, cfg.n_eval, EVAL_SEED)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(cfg.n_plans, policy, break_when_any_done=False)
    env.close()
    return {"return": float(td["next", "reward"].sum((1, 2)).mean()), **outcomes(td)}


def metric_loggers(cfg: TrialConfig, out_dir: Path) -> list:
    """TorchRL loggers of a trial: the CSV files (always: resume trims them, the pages read
    the checkpoints) and ``cfg.logger``'s TensorBoard or Weights & Biases run beside them."""
    loggers = [CSVLogger(exp_name="metrics", log_dir=str(out_dir))]
    name = f"{cfg.name}/seed{cfg.seed}"
    try:
        if cfg.logger == "tensorboard":
            from torchrl.record.loggers import TensorboardLogger

            loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(out_dir)))
        elif cfg.logger == "wandb":
            from torchrl.record.loggers import WandbLogger

            loggers.append(
                WandbLogger(
                    exp_name=name.replace("/", "-"),
                    save_dir=str(out_dir),
                    project="replan-torch",
                    config=dataclasses.asdict(cfg),
                    log_env_packages=False,
                )
            )
    except ImportError as err:  # the package behind the logger is an extra
        raise SystemExit(
            f"trainers/more.py: error: --logger {cfg.logger} needs the {cfg.logger} extra "
            f"(pip install -e '.[{cfg.logger}]'): {err}"
        ) from None
    return loggers


@dataclasses.dataclass
class Trial:
    """One trial's learner and record: what :func:`run_trial` and the batched runner share."""

    cfg: TrialConfig
    out_dir: Path
    policy: ReplanningPolicy
    more: MORE
    history: dict
    start: int
    wall: float
    loggers: list
    encoder: object = None  # the context encoder in front of the policy (None: the env's context)
    encoder_fit: object = None  # its fit between MORE updates (None: fixed features)

    @property
    def actor(self):
        """What the collector and the evaluation run: the policy, behind the encoder if any."""
        return actor(self.encoder, self.policy)


def setup_trial(cfg: TrialConfig, out_dir: Path, env) -> Trial:
    """Policy, model and MORE of a trial (``env`` gives the dimensions and the initial DMP),
    resumed from its checkpoint (or transferred from ``init_from``) where there is one."""
    out_dir.mkdir(parents=True, exist_ok=True)
    theta0 = env.config.initial_params()
    depth = len(Path(cfg.name).parts)  # out_dir is <run folder>/<name>/seed<seed>
    root = out_dir.parents[depth] if len(out_dir.parents) > depth else out_dir
    encoder = make_encoder(cfg, env, root)  # None: the env's context is the policy's
    context_dim = env.context_dim if encoder is None else encoder.context_dim
    policy = ReplanningPolicy(
        context_dim, env.param_dim, cfg.n_plans, cfg.stationary, theta0, cfg.init_std, cfg.replan_mode
    )
    policy.generator = torch.Generator()
    model = QuadraticRewardModel(context_dim, env.param_dim, cfg.n_plans, cfg.stationary, ridge=cfg.ridge)
    more = MORE(policy, model, cfg.epsilon, cfg.gamma, cfg.h0, cfg.buffer_size, **more_options(cfg), encoder=encoder)
    encoder_fit = make_encoder_fit(cfg, more)
    history = {k: [] for k in METRICS}
    start, wall = 0, 0.0

    if cfg.init_from and load_checkpoint(out_dir, tqdm.write) is None:
        # Transfer (§5.4): K, b of the same seed's trained policy, a fresh Sigma.
        source = root / cfg.init_from / f"seed{cfg.seed}"
        trained = load_checkpoint(source, tqdm.write)
        if trained is None:
            raise FileNotFoundError(
                f"{cfg.name} starts from {source}, which has no checkpoint: run {cfg.init_from} first"
            )
        policy.load_state_dict(trained["policy"])
        policy.reset_covariance(cfg.init_std)
    ckpt = load_checkpoint(out_dir, tqdm.write)
    if ckpt is not None:
        check_config(ckpt, dataclasses.asdict(cfg), out_dir / "checkpoint.pt")
        policy.load_state_dict(ckpt["policy"])
        if encoder is not None and ckpt.get("encoder") is not None:
            encoder.load_state_dict(ckpt["encoder"])
        elif encoder is not None and fitted(cfg):
            # A fitted encoder's state lives only in the checkpoint; fixed ones are rebuilt as they were.
            raise CheckpointError(f"{out_dir / 'checkpoint.pt'} holds no state of the fitted encoder {cfg.features!r}")
        more.load_state_dict(ckpt["more"])
        history, start, wall = ckpt["history"], ckpt["iteration"], ckpt["wall"]
    trim_metrics(out_dir, start)  # rows written after that checkpoint are written again
    loggers = metric_loggers(cfg, out_dir)
    return Trial(cfg, out_dir, policy, more, history, start, wall, loggers, encoder, encoder_fit)


def seed_iteration(trial: Trial, it: int) -> None:
    """Every iteration's randomness from ``(seed, iteration)``: the policy's noise here, the env's
    by the caller (``env.set_seed``, or ``set_trial_seeds`` for a batch of trials)."""
    trial.policy.generator.manual_seed(iteration_seed(trial.cfg.seed, it) + 1)


def record_iteration(trial: Trial, it: int, batch, end: int, elapsed: float, info=None) -> None:
    """``MORE.step`` on the trial's batch (or its result ``info``, when the step was taken
    already: trainers/batched.py), its metrics, and a checkpoint when one is due
    (``elapsed``: seconds of this call so far)."""
    cfg, history = trial.cfg, trial.history
    info = trial.more.step(batch) if info is None else info
    values = {k: float(info[k]) for k in METRICS} | outcomes(batch)
    if fitted(cfg):  # the fit comes after the update: MORE re-encodes at the next step
        fit = trial.encoder_fit() if fit_due(cfg, it) else None  # 0, 0: no fit this iteration
        values["encoder_accepted"] = 0.0 if fit is None else float(fit["accepted"])
        values["encoder_kl"] = 0.0 if fit is None else float(fit["kl"])
    for k, value in values.items():
        history.setdefault(k, []).append(value)
        for logger in trial.loggers:
            logger.log_scalar(k, value, step=it)
    if not bool(info["solved"]):
        tqdm.write(f"{cfg.name} seed {cfg.seed} iteration {it}: {info['message']}")
    if (it + 1) % cfg.checkpoint_every == 0 or it + 1 == end:
        state = {
            "config": dataclasses.asdict(cfg),
            "policy": trial.policy.state_dict(),
            "encoder": None if trial.encoder is None else trial.encoder.state_dict(),
            "more": trial.more.state_dict(),
            "history": history,
            "iteration": it + 1,
            "wall": trial.wall + elapsed,
        }
        save_checkpoint(state, trial.out_dir)


def finish_trial(trial: Trial, elapsed: float) -> dict:
    """Close the loggers, evaluate the mean policy of a complete trial; its result."""
    cfg, history = trial.cfg, trial.history
    for logger in trial.loggers[1:]:  # TensorBoard and W&B write in the background: finish them
        run = getattr(logger, "experiment", None)
        for close in ("finish", "close"):
            if hasattr(run, close):
                getattr(run, close)()
                break
    wall = trial.wall + elapsed
    done = len(history["mean_return"]) == cfg.n_iterations
    evaluation = evaluate(trial.actor, cfg) if done else {"return": float("nan")}
    return {
        "config": dataclasses.asdict(cfg),
        "history": history,
        "complete": done,
        "final_return": sum(history["mean_return"][-10:]) / max(1, len(history["mean_return"][-10:])),
        "eval_return": evaluation.pop("return"),
        "eval": evaluation,
        "wall": wall,
    }


def run_trial(cfg: TrialConfig, out_dir: Path, progress: bool = True, stop_after: int | None = None) -> dict:
    """Run (or resume) one trial; returns its per-iteration history and final numbers.

    ``stop_after`` ends the run after that many iterations of this call, as an
    interruption would (used by the resume test).
    """
    torch.set_num_threads(1)  # small dense algebra: one thread is fastest, and trials run side by side
    env = make_env(cfg, cfg.n_samples, cfg.seed)
    trial = setup_trial(cfg, out_dir, env)
    collector = Collector(
        env,
        trial.actor,
        frames_per_batch=cfg.n_samples * cfg.n_plans,  # one complete episode per env
        total_frames=-1,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    batches = iter(collector)
    start = trial.start
    end = cfg.n_iterations if stop_after is None else min(cfg.n_iterations, start + stop_after)
    bar = tqdm(range(start, end), desc=cfg.name, disable=not progress, leave=False, initial=start, total=end)
    t0 = time.perf_counter()
    for it in bar:
        env.set_seed(iteration_seed(cfg.seed, it))
        seed_iteration(trial, it)
        batch = next(batches)  # [n_samples, n_plans]: context, plan_step, action, ("next", "reward")
        record_iteration(trial, it, batch, end, time.perf_counter() - t0)
        bar.set_postfix(ret=f"{trial.history['mean_return'][-1]:.2f}", H=f"{trial.history['entropy'][-1]:.1f}")
    collector.shutdown()
    return finish_trial(trial, time.perf_counter() - t0)


def _run(args):
    """One job: a trial, or (a list of configs) a configuration's trials as one batch."""
    cfg, out, progress = args
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    if isinstance(cfg, list):
        from trainers.batched import run_trials_batched

        return run_trials_batched(cfg, out, progress=progress)
    return [run_trial(cfg, out, progress=progress)]


def _cost(job) -> int:
    """A job's rough cost (the model's features grow with n_plans^2 when non-stationary)."""
    cfgs = job[0] if isinstance(job[0], list) else [job[0]]
    c = cfgs[0]
    return len(cfgs) * c.n_iterations * c.n_plans * (1 if c.stationary else c.n_plans)


def run_experiment(
    configs: list[TrialConfig],
    n_trials: int,
    out: Path,
    workers: int = 1,
    command: str | None = None,
    batch_trials: str = "auto",
    backend: str = "local",
    address: str | None = None,
) -> dict:
    """All trials of all configurations, ``workers`` processes side by side; writes the summary.

    ``batch_trials``: ``"true"`` runs each configuration's trials as one batch where the task
    allows (:func:`trainers.batched.batchable`; the same numbers as trial by trial),
    ``"auto"`` does so for hole reaching only (for the MuJoCo tasks it is an option:
    ``docs/results/speed.md`` measures both), ``"false"`` runs trial by trial. ``backend``:
    ``"local"`` (``workers`` processes) or ``"ray"`` (Ray tasks, :mod:`trainers.ray_backend`;
    ``address`` a cluster's, else a local Ray of ``workers`` CPUs). Holds a lock on ``out``
    (a second live run there is refused); the workers die with this process.
    """
    if n_trials < 1 or workers < 1:
        raise ValueError(f"n_trials and workers must be >= 1, got {n_trials} and {workers}")
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if batch_trials not in ("auto", "true", "false"):
        raise ValueError(f"batch_trials must be 'auto', 'true' or 'false', got {batch_trials!r}")
    from trainers.batched import batchable

    names = {c.name for c in configs}
    for cfg in configs:
        if cfg.init_from and cfg.init_from not in names:
            raise ValueError(f"{cfg.name} starts from {cfg.init_from!r}, which is not a configuration of this run")
    jobs = []
    for cfg in configs:
        if cfg.task != "hole_reaching" and cfg.sim_threads == 0:  # share the cores between the workers
            cfg = dataclasses.replace(cfg, sim_threads=max(1, (os.cpu_count() or 1) // workers))
        tcfgs = [dataclasses.replace(cfg, seed=cfg.seed + trial) for trial in range(n_trials)]
        dirs = [out / cfg.name / f"seed{t.seed}" for t in tcfgs]
        if batchable(cfg) and (batch_trials == "true" or (batch_trials == "auto" and cfg.task == "hole_reaching")):
            jobs.append((tcfgs, dirs, workers == 1))
        else:
            jobs += [(t, d, workers == 1) for t, d in zip(tcfgs, dirs, strict=True)]
    with run_lock(out):
        t0 = time.perf_counter()
        for cfg in configs:  # what the encoders need, once per run folder, before the workers start
            prepare(cfg, out, tqdm.write)
        results = []

        def transferred(job):
            return bool((job[0][0] if isinstance(job[0], list) else job[0]).init_from)

        # Transferred configurations start from others' checkpoints: those run in a second stage.
        for stage in ([j for j in jobs if not transferred(j)], [j for j in jobs if transferred(j)]):
            if not stage:
                continue
            stage = sorted(stage, key=_cost, reverse=True)  # the longest first: the workers finish together
            if backend == "ray":
                from trainers.ray_backend import run_jobs_ray

                results += run_jobs_ray(stage, address, num_cpus=workers)
                continue
            if workers == 1:
                results += [r for job in tqdm(stage, desc="jobs") for r in _run(job)]
                continue
            pool = mp.get_context("spawn").Pool(min(workers, len(stage)), init_worker, (os.getpid(),))
            finished = False
            try:
                results += [r for rs in tqdm(pool.imap(_run, stage), total=len(stage), desc="jobs") for r in rs]
                finished = True
            finally:
                # Finished workers exit on their own (a terminated one leaves semaphores behind);
                # after an error or an interrupt they are stopped.
                pool.close() if finished else pool.terminate()
                pool.join()
        results.sort(key=lambda r: r["config"]["seed"])  # summaries list the trials by seed
        summary = summarise(configs, results, time.perf_counter() - t0)
        if command is not None:
            summary["command"] = command
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        plot_learning_curves(summary, out / "learning_curves.png")
    return summary


def _stats(values: list[float]) -> dict:
    t = torch.tensor(values, dtype=torch.float64)
    std = float(t.std()) if t.numel() > 1 else 0.0
    return {"mean": float(t.mean()), "std": std, "stderr": std / max(1, t.numel()) ** 0.5, "n": t.numel()}


def summarise(configs: list[TrialConfig], results: list[dict], wall: float) -> dict:
    by_name: dict[str, list[dict]] = {}
    for r in results:
        by_name.setdefault(r["config"]["name"], []).append(r)
    out = {"wall_seconds": wall, "configs": {}}
    for cfg in configs:
        rs = by_name[cfg.name]
        curves = torch.tensor([r["history"]["mean_return"] for r in rs], dtype=torch.float64)
        out["configs"][cfg.name] = {
            "config": rs[0]["config"] | {"seed": cfg.seed},
            "final_return": _stats([r["final_return"] for r in rs]),
            "eval_return": _stats([r["eval_return"] for r in rs]),
            "eval": {k: _stats([r["eval"][k] for r in rs]) for k in rs[0]["eval"]},
            "curves": {
                k: {"mean": c.mean(0).tolist(), "std": (c.std(0) if len(rs) > 1 else torch.zeros(c.shape[1])).tolist()}
                for k in rs[0]["history"]
                if k != "mean_return"
                for c in [torch.tensor([r["history"][k] for r in rs], dtype=torch.float64)]
            },
            "trial_wall_seconds": _stats([r["wall"] for r in rs]),
            "trials": {k: [r[k] for r in rs] for k in ("final_return", "eval_return")},
            "curve_mean": curves.mean(0).tolist(),
            "curve_std": (curves.std(0) if len(rs) > 1 else torch.zeros(curves.shape[1])).tolist(),
            "seeds": [r["config"]["seed"] for r in rs],
        }
    return out


def results_table(summary: dict) -> str:
    extra = list(dict.fromkeys(k for s in summary["configs"].values() for k in s.get("eval", {})))
    rows = [
        "| configuration | planning steps | final return (mean ± s.e.) | mean-policy return (± s.e.) | "
        + "".join(f"{k.replace('_', ' ')} | " for k in extra)
        + "s / trial |",
        "|---|---|---|---|" + "---|" * len(extra) + "---|",
    ]
    for name, s in summary["configs"].items():
        f, e, w = s["final_return"], s["eval_return"], s["trial_wall_seconds"]
        cells = "".join(
            f"{s['eval'][k]['mean']:.3f} ± {s['eval'][k]['stderr']:.3f} | " if k in s.get("eval", {}) else " | "
            for k in extra
        )
        rows.append(
            f"| {name} | {s['config']['n_plans']} | {f['mean']:.3f} ± {f['stderr']:.3f} | "
            f"{e['mean']:.3f} ± {e['stderr']:.3f} | {cells}{w['mean']:.1f} |"
        )
    return "\n".join(rows)


def _curve_style(cfg: dict) -> tuple:
    """The thesis's colours: black without replanning, red stationary, blue non-stationary
    (darker with more replanning steps); the oracle grey and dashed."""
    import matplotlib

    if cfg["oracle"]:
        return "0.5", "--"
    if cfg["n_plans"] == 1:
        return "black", "-"
    shade = min(1.0, 0.45 + 0.06 * cfg["n_plans"])
    return matplotlib.colormaps["Reds" if cfg["stationary"] else "Blues"](shade), "-"


def plot_learning_curves(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(s["config"]["variant"] for s in summary["configs"].values()))
    fig, axes = plt.subplots(1, len(variants), figsize=(6.5 * len(variants), 4.5), squeeze=False)
    for ax, variant in zip(axes[0], variants, strict=True):
        for name, s in summary["configs"].items():
            if s["config"]["variant"] != variant:
                continue
            m, sd = torch.tensor(s["curve_mean"]), torch.tensor(s["curve_std"])
            x = torch.arange(1, m.numel() + 1)
            color, style = _curve_style(s["config"])
            ax.plot(x, m, style, color=color, label=name.split("/", 1)[-1], lw=1.2)
            ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.12)
        first = next(s["config"] for s in summary["configs"].values() if s["config"]["variant"] == variant)
        task = "hole reaching" if first.get("task") != "gym" else first["env_id"]
        ax.set_title(
            f"{task}, {variant}" if variant in ("static", "perturbed", "partial") else variant.replace("_", " ")
        )
        ax.set_xlabel("iteration")
        ax.set_ylabel("mean return of the iteration's samples")
        lows = [min(s["curve_mean"][len(s["curve_mean"]) // 10 :]) for s in summary["configs"].values()]
        ax.set_ylim(bottom=max(min(lows) * 1.2, -150), top=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    exp = experiments()[args.experiment]
    changes = overrides(args)
    picked = [c for c in exp.configs if args.only is None or args.only in c.name]
    if not picked:
        raise SystemExit(f"no configuration of {args.experiment!r} matches --only {args.only!r}")
    try:
        configs = [dataclasses.replace(c, **changes) for c in picked]
    except ValueError as err:  # a combination no single option could rule out, e.g. --task with --variant
        raise SystemExit(f"trainers/more.py: error: {err}") from None
    out = args.out or Path("runs") / args.experiment
    n_trials = args.trials or exp.n_trials
    command = shlex.join(["python", "trainers/more.py", *(sys.argv[1:] if argv is None else argv)])
    print(f"{args.experiment}: {len(configs)} configurations x {n_trials} trials -> {out}")
    try:
        summary = run_experiment(
            configs,
            n_trials,
            out,
            workers=args.workers,
            command=command,
            batch_trials=args.batch_trials,
            backend=args.backend,
            address=args.address,
        )
    except (CheckpointError, RunLocked) as err:
        raise SystemExit(f"trainers/more.py: error: {err}") from None
    print(results_table(summary))
    print(f"wall time {summary['wall_seconds']:.0f} s; curves: {out / 'learning_curves.png'}")
    return summary


if __name__ == "__main__":
    main()
