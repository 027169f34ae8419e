"""The ball catching page (``ball_catching.md``, thesis §5.4) from a run of ``--experiment ball_catching``.

    python trainers/more.py --experiment ball_catching --out runs/ball_catching
    python trainers/report.py runs/ball_catching --command "python trainers/more.py --experiment ball_catching"

Every number on the page comes from the run's ``summary.json`` and the trials' checkpoints.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from envs.ball_catching import make_domain
from trainers.experiments import experiments
from trainers.pages.common import (
    fmt,
    header,
    plot_band,
    policies_lacking,
    policy_state,
    save_figure,
    trained_policy,
    trial_policy,
)
from trainers.summary import trial_stats
from trainers.verdict import Claim, Verdict, all_of, claims_section, greater, hypothesis, untested

COORDS = ("x", "y", "z")
# A colour per configuration: pretraining and its transfer apart, replanning in blues and purples.
COLOURS = {
    "pretrain-r2": "tab:blue",
    "pretrain-no-replanning": "black",
    "transfer-r2": "tab:purple",
    "transfer-no-replanning": "0.55",
    "scratch-r2": "tab:orange",
}

CURVES = ("catch_rate",)  # per-iteration curves the page reads beside the mean return


def requirements(runs: list[Path], summaries: list[dict]) -> list[str]:
    """What the page needs and the run lacks: the experiment's configurations and the
    transferred policy's checkpoint."""
    (run,), (summary,) = runs, summaries
    needed = [c.name for c in experiments()["ball_catching"].configs]
    lacking = [f"configuration {name}" for name in needed if name not in summary["configs"]]
    return lacking or policies_lacking(run, summary, list(summary["configs"]))


def pictured(summary: dict) -> list[tuple[str, int]]:
    """The trials whose final policies the page reads: every trial (the sweeps and Fig. 9 run them all)."""
    return [(name, seed) for name, s in summary["configs"].items() for seed in s["seeds"]]


# The thesis's reading of its Fig. 9 (§5.4), in its words, and how the page tests each.
FIRST_STEP_X = Claim(
    "For example, the first subpolicy is rather insensitive to variations in the x -position of the ball, which is "
    "sensible because the trajectory is started when the ball crosses a plane perpendicular on the x -axis.",
    "§5.4, Fig. 9",
    "planning step 1's sensitivity to the ball's x (the sum over joints of |K|'s x column) is below its "
    "sensitivities to y and to z.",
)
THIRD_STEP_Y = Claim(
    "On the other hand, the third subpolicy is most sensitive to the y -position, which is the horizontal axis "
    "perpendicular to the throwing direction.",
    "§5.4, Fig. 9",
    "planning step 3's sensitivity to the ball's y is above its sensitivities to x and to z.",
)


def sensitivities(run: Path, s: dict) -> torch.Tensor:
    """``[trials, steps, 3]``: per trial's final policy, the sum over joints of ``|K_k|`` per ball coordinate."""
    return torch.stack(
        [policy_state(run, s["config"]["name"], seed)["module.gain"].abs().sum(1) for seed in s["seeds"]]
    )


def fig9_claims(run: Path, s: dict) -> list[tuple[Claim, Verdict]]:
    """Fig. 9's claims on the sensitivities of every trial's final policy (mean ± s.e. over trials)."""
    sens = sensitivities(run, s)
    if sens.shape[1] < 3:
        why = untested(f"the policy has {sens.shape[1]} planning steps, the thesis's 3")
        return [(FIRST_STEP_X, why), (THIRD_STEP_Y, why)]

    def gt(step: int, a: int, b: int) -> Verdict:
        return greater(trial_stats(sens[:, step, a]), trial_stats(sens[:, step, b]), COORDS[a], COORDS[b], 2)

    return [
        (FIRST_STEP_X, all_of([gt(0, 1, 0), gt(0, 2, 0)])),
        (THIRD_STEP_Y, all_of([gt(2, 1, 0), gt(2, 1, 2)])),
    ]


def _colour(name: str) -> str:
    return COLOURS.get(name.split("/", 1)[-1], "tab:green")


def plot_curves(summary: dict, path: Path) -> None:
    """Fig. 8: both phases; the deployment curves start where pretraining ended."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfgs = summary["configs"]
    pre_len = max(len(s["curve_mean"]) for s in cfgs.values() if s["config"]["domain"] == "pretrain")
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.3))
    for name, s in cfgs.items():
        start = pre_len if s["config"]["domain"] == "deploy" else 0
        style = "--" if name.split("/", 1)[-1].startswith("scratch") else "-"
        for ax, (m, sd), limits in zip(
            axes,
            [(s["curve_mean"], s["curve_std"]), (s["curves"]["catch_rate"]["mean"], s["curves"]["catch_rate"]["std"])],
            [(None, None), (0.0, 1.0)],  # a catch rate lies in [0, 1]
            strict=True,
        ):
            plot_band(ax, m, sd, _colour(name), name.split("/", 1)[-1], style, start=start, limits=limits)
    for ax, title in zip(axes, ("mean return", "catch rate"), strict=True):
        ax.axvline(pre_len + 0.5, color="0.5", lw=0.8)
        ax.set_title(f"{title} of the iteration's episodes (pretraining | deployment)", fontsize=10)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    n = next(iter(cfgs.values()))["final_return"]["n"]
    axes[0].set_ylabel(f"mean ± std over {n} trials")
    axes[1].set_ylim(0, 1)
    axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # off the data
    save_figure(fig, path)


def policy_of(run: Path, s: dict) -> dict:
    seed = s["seeds"][0]
    return policy_state(run, s["config"]["name"], seed)


def plot_policy(state: dict, path: Path, title: str) -> list[str]:
    """Fig. 9: ``[K_k | b_k]`` of every planning step as heatmaps; returns one sentence per
    step on what it became most sensitive to."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gain, bias = state["module.gain"], state["module.bias"]  # [rho, 7, 3], [rho, 7]
    rho = gain.shape[0]
    fig, axes = plt.subplots(1, rho, figsize=(3.3 * rho + 1.5, 4.4), squeeze=False, sharey=True)
    scale = float(gain.abs().max())
    sentences = []
    for k, ax in enumerate(axes[0]):
        im = ax.imshow(gain[k].numpy(), cmap="RdBu_r", vmin=-scale, vmax=scale, aspect="auto")
        for j in range(7):
            ax.text(2.7, j, f"{float(bias[k, j]):+.2f}", va="center", ha="left", fontsize=8)
        ax.set_xticks(range(4), [f"ball {c}" for c in COORDS] + ["b (rad)"], fontsize=8)
        ax.set_yticks(range(7), [f"joint {j + 1}" for j in range(7)])
        ax.set_xlim(-0.5, 3.6)
        ax.set_title(f"planning step {k + 1}", fontsize=9)
        j, c = divmod(int(gain[k].abs().argmax()), 3)
        column = gain[k].abs().sum(0)
        sentences.append(
            f"step {k + 1}: most sensitive to the ball's {COORDS[int(column.argmax())]} "
            f"(sum |K| per coordinate: {', '.join(f'{COORDS[i]} {float(column[i]):.2f}' for i in range(3))}); the "
            f"largest gain maps ball {COORDS[c]} to joint {j + 1} ({float(gain[k, j, c]):+.2f} rad/m)"
        )
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="K (rad of DMP goal per m of ball position)")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return sentences


SWEEP_THROWS = 200  # throws per trial in the shift table and the restitution sweep


def catch_rates(run: Path, s: dict, domain: str, config=None, n: int | None = None, seed: int = 17) -> dict:
    """Mean-policy catch rate of every trial of configuration ``s`` on ``n`` fresh throws of
    ``domain`` (and a changed task ``config``); mean and standard error over trials."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from envs.ball_catching import BallCatchingEnv

    c, n = s["config"], n or SWEEP_THROWS
    rates = []
    for trial_seed in s["seeds"]:
        env = BallCatchingEnv(n, c["n_plans"], domain=domain, replan_mode=c["replan_mode"], config=config, seed=seed)
        policy = trained_policy(run, s, trial_seed, env)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            last = env.rollout(env.n_plans, policy, break_when_any_done=False)["next"][:, -1]
        env.close()
        rates.append(float(last["caught"].mean()))
    t = torch.tensor(rates, dtype=torch.float64)
    std = float(t.std()) if t.numel() > 1 else 0.0
    return {"mean": float(t.mean()), "stderr": std / t.numel() ** 0.5, "n": t.numel()}


def shift_table(run: Path, cfgs: dict) -> list[str]:
    """The pretrained policy's catch rate under each part of the deployment shift."""
    from envs.ball_catching import SHIFT_PARTS

    s = cfgs["ball_catching/pretrain-r2"]
    rows = [
        "| throws and robot | pretrained policy's catch rate (mean policy, ± s.e. over trials) |",
        "|---|---|",
    ]
    for domain, label in (
        [("pretrain", "pretraining domain (recorded throws)")]
        + [(d, d.replace("deploy-", "only the deployment's ")) for d in SHIFT_PARTS]
        + [("deploy", "the whole deployment shift")]
    ):
        rows.append(f"| {label} | {fmt(catch_rates(run, s, domain))} |")
    return rows


def restitution_sweep(run: Path, cfgs: dict) -> list[str]:
    """The pretrained policy's catch rate in its own domain with cups of other restitutions."""
    from dataclasses import replace

    from envs.ball_catching import CatchingConfig, cup_restitution

    base = CatchingConfig()
    solrefs = ("0.002 0.45", "0.004 0.45", "0.004 0.7", "0.004 1")
    e = cup_restitution(base, solrefs)
    pre = cfgs["ball_catching/pretrain-r2"]
    rows = [
        "| cup contact `solref` | measured restitution | catch rate (mean policy, ± s.e. over trials) |",
        "|---|---|---|",
    ]
    for solref, ei in zip(solrefs, e, strict=True):
        cfg = replace(base, scene=replace(base.scene, cup_solref=solref))
        mark = " (the scene's)" if solref == base.scene.cup_solref else ""
        rows.append(f"| {solref}{mark} | {ei:.2f} | {fmt(catch_rates(run, pre, 'pretrain', cfg))} |")
    return rows


def torque_split(run: Path, s: dict, n: int = 300) -> str:
    """Peak servo torques of the trained policy's mean with and without the +-10 degree
    clamp acting (the spikes §6 discusses), on ``n`` throws of its domain."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env, policy = trial_policy(run, s, n, seed=13)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        last = env.rollout(env.n_plans, policy, break_when_any_done=False)["next"][:, -1]
    env.close()
    limited = last["limit_hit"].squeeze(-1) > 0
    peak, caught = last["peak_torque"].squeeze(-1), last["caught"].squeeze(-1)
    parts = [f"{int(limited.sum())} of {n} episodes hit the limit"]
    for label, mask in (("with the clamp acting", limited), ("without", ~limited)):
        if mask.any():
            parts.append(
                f"{label}: catch rate {float(caught[mask].mean()):.0%}, peak torque mean "
                f"{float(peak[mask].mean()):.2f} and max {float(peak[mask].max()):.2f} of the limit"
            )
    return "; ".join(parts)


def make(runs: list[Path], summaries: list[dict], commands: list[str], note: str, docs: Path) -> str:
    (run,), (summary,) = runs, summaries
    plot_curves(summary, docs / "ball_catching_curves.png")
    cfgs = summary["configs"]
    any_cfg = next(iter(cfgs.values()))["config"]
    n_trials = next(iter(cfgs.values()))["final_return"]["n"]
    dep = make_domain("deploy")
    pre = make_domain("pretrain")
    lines = header("Ball catching results (thesis §5.4)", commands, note) + [
        f"Protocol: {n_trials} trials; {any_cfg['n_samples']} new episodes per iteration, the last "
        f"{any_cfg['buffer_size']} kept; epsilon {any_cfg['epsilon']}; initial std {any_cfg['init_std']} rad on "
        f"the DMP goal, reset on transfer to {cfgs['ball_catching/transfer-r2']['config']['init_std']} rad (a scaled "
        "identity that explores more than the converged policy, as the thesis did). Pretraining: "
        f"{cfgs['ball_catching/pretrain-r2']['config']['n_iterations']} iterations on the 100 recorded throws "
        "(`envs/data/ball_catching_throws.csv`); deployment: "
        f"{cfgs['ball_catching/transfer-r2']['config']['n_iterations']} iterations. Replanning adds to the DMP "
        "goal (3 planning steps, 84 parameters). The commanded trajectory is held to the WAM's joint velocity and "
        "acceleration limits, then cut to ±10° around the start with the desired velocity zero where it is cut "
        "(as on the thesis's robot), and the simulated joints stop at the box (stiff joint stops). The movement starts "
        "when the filtered ball crosses the plane where the "
        "nominal throw is 0.35 s before the catch. The cup is round, its opening of radius 2 r. Wall time "
        f"{summary['wall_seconds'] / 60:.1f} min on this 2-core machine.",
        "",
        "The shift from pretraining to deployment (`envs/ball_catching/env.py`, `make_domain`):",
        "",
        "| | pretraining | deployment |",
        "|---|---|---|",
        "| throws | the 100 recorded throws of the lab's thrower | fresh throws of a human thrower |",
        f"| release point (m) | {pre.thrower.release} ± {pre.thrower.release_std} | "
        f"{dep.thrower.release} ± {dep.thrower.release_std} |",
        f"| release velocity noise (m/s) | {pre.thrower.velocity_std} | {dep.thrower.velocity_std} |",
        f"| flight time (s) | {pre.thrower.flight_time} | {dep.thrower.flight_time} |",
        f"| camera noise (m) | {pre.meas_std} | {dep.meas_std} |",
        f"| estimate's lag (camera frames of 10 ms) | {pre.camera_lag} | {dep.camera_lag} |",
        f"| servo gains (share of nominal) | {pre.gain_scale} | {dep.gain_scale} |",
        f"| noise the filter assumes (m) | the camera's ({pre.meas_std}) | {dep.filter_meas_std} (tuned for the lab) |",
        "",
        "The pretrained policy (`pretrain-r2`, every trial's mean) under each part of the shift alone, on 200 "
        "fresh throws:",
        "",
        *shift_table(run, cfgs),
        "",
        "## Final numbers",
        "",
        "Final return: mean over the last 10 iterations of the sampled episodes. The other columns: the mean "
        f"policy (no exploration) on the same {any_cfg['n_eval']} evaluation throws of its domain for every "
        f"trial. Mean ± standard error over {n_trials} trials. Limit: share of episodes whose setpoints were "
        "clamped by the ±10° box; peak torque: the largest servo torque as a share of its limit.",
        "",
        "| configuration | domain | planning steps | final return | mean-policy return | catch rate | "
        "min distance (m) | limit hit | peak torque | largest torque jump | max excursion (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in cfgs.items():
        e = s["eval"]
        jump = fmt(e["torque_jump"], 2) if "torque_jump" in e else ""
        excursion = f"{math.degrees(e['max_excursion']['mean']):.1f}" if "max_excursion" in e else ""
        lines.append(
            f"| {name} | {s['config']['domain']} | {s['config']['n_plans']} | {fmt(s['final_return'])} | "
            f"{fmt(s['eval_return'])} | {fmt(e['catch_rate'])} | {fmt(e['min_distance'])} | "
            f"{fmt(e['limit_rate'], 2)} | {fmt(e['peak_torque'], 2)} | {jump} | {excursion} |"
        )

    def gt(a: str, b: str) -> str:
        short = (a.split("/", 1)[-1], b.split("/", 1)[-1])
        return str(greater(cfgs[a]["eval"]["catch_rate"], cfgs[b]["eval"]["catch_rate"], *short))

    transfer = cfgs["ball_catching/transfer-r2"]
    lines += [
        "",
        *claims_section(
            fig9_claims(run, transfer),
            f"sensitivities of the {transfer['final_return']['n']} trials' final transferred policies",
        ),
        f'The thesis\'s real robot caught "roughly 10% of throws" (§5.4); the transferred policy here catches '
        f"{fmt(transfer['eval']['catch_rate'])} of simulated deployment throws (a reference, not a test: the "
        "thesis's throws and robot are not these).",
        "",
        "This project's own comparisons (not claims of the thesis; the thesis runs neither a policy learned from "
        "scratch nor one without replanning), on the mean policies' catch rates, by the same rule:",
        "",
        "- transferred above learned from scratch in deployment: "
        f"{gt('ball_catching/transfer-r2', 'ball_catching/scratch-r2')}",
        f"- transferred, replanning above no replanning: "
        f"{gt('ball_catching/transfer-r2', 'ball_catching/transfer-no-replanning')}",
        f"- pretraining, replanning above no replanning: "
        f"{gt('ball_catching/pretrain-r2', 'ball_catching/pretrain-no-replanning')}",
        "",
        "## Learning curves (cf. Fig. 8)",
        "",
        "![learning curves](ball_catching_curves.png)",
        "",
        "## The transferred policy (cf. Fig. 9)",
        "",
    ]
    s = cfgs["ball_catching/transfer-r2"]
    sentences = plot_policy(
        policy_of(run, s), docs / "ball_catching_policy.png", "transfer-r2 after deployment, first trial"
    )
    lines += ["![policy](ball_catching_policy.png)", ""]
    lines += [f"- {x}" for x in sentences]
    best = cfgs["ball_catching/pretrain-r2"]["eval"]
    from envs.ball_catching import CatchSceneConfig

    half = CatchSceneConfig().cup_half_width
    lines += [
        "",
        "## The ±10° limit and torque spikes (cf. §6)",
        "",
        f"The transferred policy's mean on 300 deployment throws (first trial): {torque_split(run, s)}. The table "
        "above gives the largest change of a servo torque within one control step (a share of its limit) and the "
        "joints' largest actual distance from the start (the box cuts the command and the joints stop at it; "
        "what lies beyond 10° is the stops' give). `docs/results/safe_replanning.md` compares the box with "
        "the alternatives of §6.",
        "",
        "## The cup's restitution",
        "",
        "The pretrained policy in its own domain (200 fresh throws) with cups of other contact damping; restitution "
        "measured by `envs.ball_catching.cup_restitution` (a ball sent at 2 m/s along the cup's axis). Livelier cups "
        "cannot be simulated here: damping ratios below ~0.45 at these stiffnesses gain energy or let the ball "
        "through the floor.",
        "",
        *restitution_sweep(run, cfgs),
        "",
        "## What limits the catch rate",
        "",
        f"The best policy here (pretraining, 2 replans) catches {best['catch_rate']['mean']:.0%} of the throws with "
        f"its mean (the thesis: about 10 % on its real robot). Measured: its setpoints run into the ±10° box in "
        f"{best['limit_rate']['mean']:.0%} of the episodes, and its mean closest ball-opening distance, "
        f"{100 * best['min_distance']['mean']:.1f} cm, is of the order of the opening's radius "
        f"({100 * half:.0f} cm). "
        + hypothesis(
            "the limits are the box (the catch points spread over a disc of 0.5 m diameter, and the policy pushes "
            "against the box for most balls), the linear map from three filtered positions to seven joint goals, "
            "which has to serve the whole disc, and, in the deployment domain, the estimate's lag, the doubled "
            "camera noise, the softer servos and a budget of 41 iterations of 40 throws for 84 parameters."
        ),
    ]
    return "\n".join(lines)
