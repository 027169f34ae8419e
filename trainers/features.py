"""Context encoders of a trial (``TrialConfig.features``): what sits in front of the policy.

``default``: the env's own ``context`` (hand-made: the radial-basis features of the hole,
the EKF's estimate), no encoder. The others read the env's raw observations and write
``context``; ``run_trial`` then collects with ``TensorDictSequential(encoder, policy)`` and
MORE fits its model on the encoder's output, which the batch carries as ``context``.

Table tennis (issue 11, thesis §3.1), from the camera's raw window (``measurement_window``):
    ``last``: the raw last measurement (3 numbers).
    ``predictor``: the learned ball predictor (:mod:`envs.table_tennis.predictor`), its
        prediction of the ball at the hitting plane in standard units (6 numbers). It is
        trained once per run folder, before the trials (:func:`prepare`), and kept fixed.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

WINDOW = 32  # camera frames in the table tennis window (the first plan has seen 12)
TABLE_TENNIS_FEATURES = ("last", "predictor")


def measurement_window(cfg) -> int:
    """The env's ``measurement_window`` for ``cfg``'s features (0: none needed)."""
    return WINDOW if cfg.features in TABLE_TENNIS_FEATURES else 0


def predictor_path(cfg, root: Path) -> Path:
    """Where the run folder ``root`` keeps the predictor trained with ``cfg``'s settings."""
    return root / f"predictor-w{WINDOW}-f{cfg.predictor_flights}-s{cfg.predictor_steps}.pt"


def prepare(cfg, root: Path, log=print) -> None:
    """Train what ``cfg``'s encoder needs once, in ``root`` (the predictor; resumed runs reuse it)."""
    if cfg.features != "predictor":
        return
    path = predictor_path(cfg, root)
    if path.exists():
        return
    from envs.table_tennis.predictor import train_predictor

    torch.manual_seed(0)
    net, info = train_predictor(WINDOW, cfg.predictor_flights, cfg.predictor_steps, seed=0)
    root.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"state": net.state_dict(), "info": info}, tmp)
    tmp.replace(path)  # atomic: an interrupted training leaves no half-written file
    rms = ", ".join(f"{k} {v:.3f}" for k, v in info["val_rms"].items())
    log(f"trained the ball predictor in {info['wall_s']:.0f} s (held-out RMS: {rms}) -> {path}")


def load_predictor(cfg, root: Path):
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


class _LastMeasurement(torch.nn.Module):
    def forward(self, measurements: torch.Tensor) -> torch.Tensor:
        return measurements[..., -1, :]  # the window ends at the planning step's frame


class _Standardised(torch.nn.Module):
    def __init__(self, net) -> None:
        super().__init__()
        self.net = net

    def forward(self, measurements, times, mask):
        return self.net.standardised(measurements, times, mask)


def make_encoder(cfg, root: Path) -> tuple[TensorDictModule | None, int | None]:
    """The encoder of ``cfg.features`` and its output size (``None, None`` for ``default``)."""
    if cfg.features == "default":
        return None, None
    if cfg.features in TABLE_TENNIS_FEATURES and cfg.task != "table_tennis":
        raise ValueError(f"features {cfg.features!r} is a table_tennis option, got task {cfg.task!r}")
    window = ["measurements", "measurement_times", "measurement_mask"]
    if cfg.features == "last":
        return TensorDictModule(_LastMeasurement(), in_keys=window[:1], out_keys=["context"]), 3
    if cfg.features == "predictor":
        net, _ = load_predictor(cfg, root)
        return TensorDictModule(_Standardised(net), in_keys=window, out_keys=["context"]), 6
    raise ValueError(f"unknown features {cfg.features!r}")
