"""The ball tasks' context from raw camera measurements, one frame at a time.

In simulation the ball tasks filter the camera's noisy ball positions with
:class:`~replan_torch.ball_filter.BallEKF` and hand the policy a context made from the
estimate (:mod:`envs.ball_task`). :class:`BallTracker` does the same on a robot, at the
camera's rate: :meth:`~BallTracker.detect` at the first detection of the ball,
:meth:`~BallTracker.measure` at every later frame, and :meth:`~BallTracker.context` for
:meth:`ReplanningController.observe <replan_torch.ReplanningController.observe>`.

The context is one of

- ``"position"``: the estimated position ``[3]``, ``lag`` frames old (ball catching: a camera
  whose estimates reach the policy late);
- ``"state"``: the estimated position and velocity ``[6]`` (table tennis);
- ``"state+trace"``: the state and the trace of its covariance ``[7]`` (table tennis with the
  filter's uncertainty as a feature),

cast to the env's context dtype (float32). A saved policy of a ball task carries the
tracker's settings (``SavedPolicy.ball_filter``); :meth:`BallTracker.from_settings` builds
the tracker from them. Fed the env's measurements, the tracker gives the env's contexts
bit for bit when it runs on the env's batch (the same batched operations); one episode at a
time, to float64 rounding (batched and single linear algebra round differently).

The filter is torch code that allocates: a host with a hard real-time loop runs it in its
own thread at the camera's rate and hands the context over.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from replan_torch.ball_filter import BallEKF, BallModel

CONTEXTS = ("position", "state", "state+trace")


class BallTracker:
    """Ball filter and context at the camera's rate.

    Args:
        model: the ball's motion model (:class:`~replan_torch.ball_filter.BallModel`).
        camera_dt: seconds between camera frames.
        meas_std: the measurement noise the filter assumes (m): a number, or a tensor with
            one value per tracked ball.
        accel_std, bounce_std: :class:`~replan_torch.ball_filter.BallEKF`'s process noise.
        prior_velocity: the prior mean ``[3]`` of the ball's velocity at its detection.
        prior_std: the prior's standard deviation (m/s).
        context: ``"position"``, ``"state"`` or ``"state+trace"`` (see the module).
        lag: frames between an estimate and its use (``"position"`` only).
        context_dtype: the dtype of the context handed to the policy.

    Examples:
        >>> tracker = BallTracker(BallModel(), 0.01, 0.02, 0.5, 1.0, torch.zeros(3), 2.0, context="state")
        >>> tracker.detect(torch.tensor([0.0, 0.0, 1.0]))
        >>> tracker.measure(torch.tensor([0.05, 0.0, 1.0]))
        >>> tracker.context().shape
        torch.Size([6])
    """

    def __init__(
        self,
        model: BallModel,
        camera_dt: float,
        meas_std: float | Tensor,
        accel_std: float,
        bounce_std: float,
        prior_velocity: Tensor,
        prior_std: float,
        context: str = "state",
        lag: int = 0,
        context_dtype: torch.dtype = torch.float32,
    ) -> None:
        if context not in CONTEXTS:
            raise ValueError(f"context must be one of {CONTEXTS}, got {context!r}")
        if int(lag) < 0 or (lag and context != "position"):
            raise ValueError(f"lag must be >= 0, and 0 unless context is 'position'; got {lag!r} for {context!r}")
        prior_velocity = torch.as_tensor(prior_velocity, dtype=torch.float64)
        if prior_velocity.shape != (3,):
            raise ValueError(f"prior_velocity must have shape (3,), got {tuple(prior_velocity.shape)}")
        self.ekf = BallEKF(model, camera_dt, meas_std, accel_std, bounce_std)
        self.prior_velocity, self.prior_std = prior_velocity, float(prior_std)
        self.kind, self.lag, self.context_dtype = context, int(lag), context_dtype
        self.mean = self.cov = None
        self.estimates: list[Tensor] = []  # the last lag + 1 means, oldest first
        self.frames = 0

    @classmethod
    def from_settings(cls, settings: dict, meas_std: float | Tensor | None = None) -> BallTracker:
        """From a saved policy's ``ball_filter`` settings; ``meas_std`` overrides (or, where the
        env's filter knew each ball's true noise and the settings say ``None``, supplies) the
        noise the filter assumes."""
        std = settings["meas_std"] if meas_std is None else meas_std
        if std is None:
            raise ValueError(
                "the policy was trained with a filter that knew each ball's true noise: pass meas_std "
                "(the noise the robot's camera is believed to have, m)"
            )
        model = BallModel(**settings["model"])
        args = (settings["camera_dt"], std, settings["accel_std"], settings["bounce_std"])
        return cls(
            model, *args, settings["prior_velocity"], settings["prior_std"], settings["context"], settings["lag"]
        )

    def detect(self, z: Tensor) -> None:
        """The first measured position ``z [*, 3]`` of the ball: the filter starts from it."""
        self.mean, self.cov = self.ekf.init(_position(z), self.prior_velocity, velocity_std=self.prior_std)
        self.estimates = [self.mean] * (self.lag + 1)  # too few frames yet: the first estimate
        self.frames = 1

    def measure(self, z: Tensor) -> None:
        """The measured position ``z [*, 3]`` one camera frame after the last."""
        if self.mean is None:
            raise RuntimeError("call detect(z) at the ball's first detection before measure(z)")
        self.mean, self.cov = self.ekf.update(*self.ekf.predict(self.mean, self.cov), _position(z))
        self.estimates = [*self.estimates[1:], self.mean]
        self.frames += 1

    def context(self) -> Tensor:
        """The policy's context from the latest estimate (see the module)."""
        if self.mean is None:
            raise RuntimeError("no ball detected yet: call detect(z) first")
        if self.kind == "position":
            return self.estimates[0][..., :3].to(self.context_dtype)
        parts = [self.mean]
        if self.kind == "state+trace":
            parts.append(torch.diagonal(self.cov, dim1=-2, dim2=-1).sum(-1, keepdim=True))
        return torch.cat(parts, -1).to(self.context_dtype)


def tracker_settings(
    model: BallModel,
    camera_dt: float,
    meas_std: float | None,
    accel_std: float,
    bounce_std: float,
    prior_velocity: Tensor,
    prior_std: float,
    context: str,
    lag: int = 0,
) -> dict:
    """The settings :meth:`BallTracker.from_settings` reads (a saved policy's ``ball_filter``):
    plain numbers, lists and tensors, so that ``torch.load(weights_only=True)`` reads them."""
    return {
        "model": dataclasses.asdict(model),
        "camera_dt": float(camera_dt),
        "meas_std": None if meas_std is None else float(meas_std),
        "accel_std": float(accel_std),
        "bounce_std": float(bounce_std),
        "prior_velocity": torch.as_tensor(prior_velocity, dtype=torch.float64).clone(),
        "prior_std": float(prior_std),
        "context": context,
        "lag": int(lag),
    }


def _position(z: Tensor) -> Tensor:
    z = torch.as_tensor(z, dtype=torch.float64)
    if z.shape[-1:] != (3,):
        raise ValueError(f"z must be a measured position [*, 3], got shape {tuple(z.shape)}")
    return z
