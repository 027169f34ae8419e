"""Context encoders of the trainer: what ``TrialConfig.features`` puts in front of the policy.

* ``default``: no encoder, the env's own context (hole reaching: radial-basis features of
  the hole's position; the oracle: of its final position).
* ``rbf``: :class:`~replan_torch.RadialBasisEncoder` on ``"hole_measured"``, the
  hand-made context through the encoder path (the same numbers as ``default``).
* ``fourier``: :class:`~replan_torch.RandomFourierEncoder` of the depth scan ``"scan"``,
  ``feature_dim`` features seeded by the trial's seed, the bandwidth the median distance
  between scans of 256 reset episodes (a fixed seed, not the trial's).
* ``last`` (table tennis): the raw last camera measurement of the env's measurement window
  (3 numbers).
* ``predictor`` (table tennis): the learned ball predictor
  (:mod:`envs.table_tennis.predictor`) on the window of the last 32 camera frames: the ball's
  state where it reaches the hitting plane, in standard units (6 numbers). Trained once per
  run folder before the trials (:func:`prepare`) and kept fixed during the policy search.
* ``learned``: a keypoint encoder of the scan (:meth:`~replan_torch.LearnedEncoder.keypoint`:
  a 1-D convolution, a spatial softmax, a small tanh MLP; initialised from the trial's seed),
  fitted every ``encoder_every`` iterations by :class:`~replan_torch.RewardWeightedEncoderFit`.
* ``learned-mlp``: an MLP ``scan -> 32 tanh -> feature_dim tanh``
  (:meth:`~replan_torch.LearnedEncoder.mlp`), fitted the same way. In development runs its
  features hardly told the hole's position (it has ~1.7k parameters for a weighted regression
  of noisy samples); it is kept to compare against, not in the experiment.

Examples:
    >>> from trainers.configs import TABLE_TENNIS_FEATURES, TrialConfig
    >>> cfg = TrialConfig(features="fourier", n_plans=2)
    >>> env_options(cfg)
    {'scan': 48}
    >>> make_encoder(cfg).context_dim
    3
"""

from __future__ import annotations

from pathlib import Path

import torch

from replan_torch import MORE, LearnedEncoder, RadialBasisEncoder, RandomFourierEncoder, RewardWeightedEncoderFit
from replan_torch.encoders import ContextEncoder
from trainers.configs import TABLE_TENNIS_FEATURES, TrialConfig

SCAN_FEATURES = ("fourier", "learned", "learned-mlp")
WINDOW = 32  # camera frames in the table tennis window (the first plan has seen 12)
WINDOW_KEYS = ["measurements", "measurement_times", "measurement_mask"]
BANDWIDTH_SEED = 4242  # the reset episodes that set the Fourier bandwidth, the same for every trial


def env_options(cfg: TrialConfig) -> dict:
    """Extra keyword arguments of the env that the features need (the hole reaching scan, the
    table tennis measurement window)."""
    if cfg.features in TABLE_TENNIS_FEATURES:
        return {"measurement_window": WINDOW}
    return {"scan": cfg.scan_points} if cfg.features in SCAN_FEATURES else {}


def make_encoder(cfg: TrialConfig, env=None, root: Path | None = None) -> ContextEncoder | None:
    """The configuration's encoder (``None`` for the env's own context); ``env`` (the trial's)
    gives the task's constants, the defaults' otherwise; ``root`` is the run folder, where the
    table tennis predictor is kept (trained there if it is not yet)."""
    if cfg.features == "default":
        return None
    if cfg.features == "last":
        return LearnedEncoder(_LastMeasurement(), WINDOW_KEYS[:1], 3)
    if cfg.features == "predictor":
        if root is None:
            raise ValueError("features 'predictor' needs the run folder (root) that keeps the trained predictor")
        net, _ = load_predictor(cfg, root)
        return LearnedEncoder(_Standardised(net), WINDOW_KEYS, 6)
    if cfg.features == "rbf":
        from envs.hole_reaching import HoleReachingConfig

        task = env.config if env is not None else HoleReachingConfig()
        return RadialBasisEncoder(task.rbf_centres, task.rbf_width, in_key="hole_measured")
    if cfg.features == "fourier":
        return RandomFourierEncoder(cfg.scan_points, cfg.feature_dim, scan_bandwidth(cfg), seed=cfg.seed, in_key="scan")
    if cfg.features == "learned":
        from envs.hole_reaching import HoleReachingEnv

        positions = env.scan_x if env is not None else HoleReachingEnv(1, scan=cfg.scan_points).scan_x
        return LearnedEncoder.keypoint("scan", positions, cfg.feature_dim, seed=cfg.seed)
    if cfg.features == "learned-mlp":
        return LearnedEncoder.mlp("scan", cfg.scan_points, cfg.feature_dim, hidden=(32,), seed=cfg.seed)
    raise ValueError(
        f"features must be one of default, rbf, fourier, learned, learned-mlp, last, predictor; got {cfg.features!r}"
    )


def scan_bandwidth(cfg: TrialConfig) -> float:
    """The median distance between the depth scans of 256 reset episodes of the variant."""
    from envs.hole_reaching import HoleReachingEnv

    env = HoleReachingEnv(256, cfg.n_plans, cfg.variant, seed=BANDWIDTH_SEED, scan=cfg.scan_points)
    return RandomFourierEncoder.median_bandwidth(env.reset()["scan"])


def fitted(cfg: TrialConfig) -> bool:
    """Whether ``cfg``'s encoder is fitted between MORE updates (its state then lives only in the
    checkpoints); the other encoders are fixed, rebuilt the same from the config."""
    return cfg.features.startswith("learned")


def make_encoder_fit(cfg: TrialConfig, more: MORE) -> RewardWeightedEncoderFit | None:
    """The between-updates fit of a learned encoder (``None`` for fixed features)."""
    return RewardWeightedEncoderFit(more) if fitted(cfg) else None


def actor(encoder: ContextEncoder | None, policy):
    """What the collector and the evaluation run: the policy, behind the encoder if any."""
    if encoder is None:
        return policy
    from tensordict.nn import TensorDictSequential

    return TensorDictSequential(encoder, policy)


def fit_due(cfg: TrialConfig, iteration: int) -> bool:
    """Whether the learned encoder is fitted after ``iteration`` (0-based)."""
    return fitted(cfg) and (iteration + 1) % cfg.encoder_every == 0


class _LastMeasurement(torch.nn.Module):
    def forward(self, measurements: torch.Tensor) -> torch.Tensor:
        return measurements[..., -1, :]  # the window ends at the planning step's frame


class _Standardised(torch.nn.Module):
    """The predictor's output in training-set standard units: the policy's context."""

    def __init__(self, net) -> None:
        super().__init__()
        self.net = net

    def forward(self, measurements, times, mask):
        return self.net.standardised(measurements, times, mask)


def predictor_path(cfg: TrialConfig, root: Path) -> Path:
    """Where the run folder ``root`` keeps the predictor trained with ``cfg``'s settings."""
    return root / f"predictor-w{WINDOW}-f{cfg.predictor_flights}-s{cfg.predictor_steps}.pt"


def train_ball_predictor(cfg: TrialConfig):
    """Train the table tennis predictor with ``cfg``'s settings (seeded: the same every time)."""
    from envs.table_tennis.predictor import train_predictor

    return train_predictor(WINDOW, cfg.predictor_flights, cfg.predictor_steps, seed=0)


def prepare(cfg: TrialConfig, root: Path, log=print) -> None:
    """Train what ``cfg``'s encoder needs once, in ``root`` (the table tennis predictor; a
    resumed run reuses it). ``trainers/more.py`` calls it before the trials start."""
    if cfg.features != "predictor":
        return
    path = predictor_path(cfg, root)
    if path.exists():
        return
    net, info = train_ball_predictor(cfg)
    root.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"state": net.state_dict(), "info": info}, tmp)
    tmp.replace(path)  # atomic: an interrupted training leaves no half-written file
    rms = ", ".join(f"{k} {v:.3f}" for k, v in info["val_rms"].items())
    log(f"trained the ball predictor in {info['wall_s']:.0f} s (held-out RMS: {rms}) -> {path}")


def load_predictor(cfg: TrialConfig, root: Path):
    """The run folder's trained predictor (trained now if missing), frozen, and its info."""
    from envs.table_tennis.predictor import BallPredictor

    path = predictor_path(cfg, root)
    if not path.exists():
        prepare(cfg, root)
    state = torch.load(path, weights_only=True)
    net = BallPredictor(WINDOW)
    net.load_state_dict(state["state"])
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net, state["info"]
