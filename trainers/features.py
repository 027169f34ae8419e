"""Context encoders of the trainer: what ``TrialConfig.features`` puts in front of the policy.

* ``default``: no encoder, the env's own context (hole reaching: radial-basis features of
  the hole's position; the oracle: of its final position).
* ``rbf``: :class:`~replan_torch.RadialBasisEncoder` on ``"hole_measured"``, the
  hand-made context through the encoder path (the same numbers as ``default``).
* ``fourier``: :class:`~replan_torch.RandomFourierEncoder` of the depth scan ``"scan"``,
  ``feature_dim`` features seeded by the trial's seed, the bandwidth the median distance
  between scans of 256 reset episodes (a fixed seed, not the trial's).
* ``learned``: a keypoint encoder of the scan (:meth:`~replan_torch.LearnedEncoder.keypoint`:
  a 1-D convolution, a spatial softmax, a small tanh MLP; initialised from the trial's seed),
  fitted every ``encoder_every`` iterations by :class:`~replan_torch.RewardWeightedEncoderFit`.
* ``learned-mlp``: an MLP ``scan -> 32 tanh -> feature_dim tanh``
  (:meth:`~replan_torch.LearnedEncoder.mlp`), fitted the same way. In development runs its
  features hardly told the hole's position (it has ~1.7k parameters for a weighted regression
  of noisy samples); it is kept to compare against, not in the experiment.

Examples:
    >>> from trainers.configs import TrialConfig
    >>> cfg = TrialConfig(features="fourier", n_plans=2)
    >>> env_options(cfg)
    {'scan': 48}
    >>> make_encoder(cfg).context_dim
    3
"""

from __future__ import annotations

from replan_torch import MORE, LearnedEncoder, RadialBasisEncoder, RandomFourierEncoder, RewardWeightedEncoderFit
from replan_torch.encoders import ContextEncoder
from trainers.configs import TrialConfig

SCAN_FEATURES = ("fourier", "learned", "learned-mlp")
BANDWIDTH_SEED = 4242  # the reset episodes that set the Fourier bandwidth, the same for every trial


def env_options(cfg: TrialConfig) -> dict:
    """Extra keyword arguments of the hole reaching env that the features need."""
    return {"scan": cfg.scan_points} if cfg.features in SCAN_FEATURES else {}


def make_encoder(cfg: TrialConfig, env=None) -> ContextEncoder | None:
    """The configuration's encoder (``None`` for the env's own context); ``env`` (the trial's)
    gives the task's constants, the defaults' otherwise."""
    if cfg.features == "default":
        return None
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
    raise ValueError(f"features must be one of default, rbf, fourier, learned, learned-mlp; got {cfg.features!r}")


def scan_bandwidth(cfg: TrialConfig) -> float:
    """The median distance between the depth scans of 256 reset episodes of the variant."""
    from envs.hole_reaching import HoleReachingEnv

    env = HoleReachingEnv(256, cfg.n_plans, cfg.variant, seed=BANDWIDTH_SEED, scan=cfg.scan_points)
    return RandomFourierEncoder.median_bandwidth(env.reset()["scan"])


def make_encoder_fit(cfg: TrialConfig, more: MORE) -> RewardWeightedEncoderFit | None:
    """The between-updates fit of a learned encoder (``None`` for fixed features)."""
    return RewardWeightedEncoderFit(more) if cfg.features.startswith("learned") else None


def actor(encoder: ContextEncoder | None, policy):
    """What the collector and the evaluation run: the policy, behind the encoder if any."""
    if encoder is None:
        return policy
    from tensordict.nn import TensorDictSequential

    return TensorDictSequential(encoder, policy)


def fit_due(cfg: TrialConfig, iteration: int) -> bool:
    """Whether the learned encoder is fitted after ``iteration`` (0-based)."""
    return cfg.features.startswith("learned") and (iteration + 1) % cfg.encoder_every == 0
