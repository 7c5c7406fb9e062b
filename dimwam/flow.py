"""Flow matching for video latents and actions (docs/design.md, "Model"; LingBot-VA's
FlowMatchScheduler).

A clean sample x and Gaussian noise e are mixed as x_s = (1 - s) x + s e with noise level s in [0, 1]; the
network predicts the velocity v = e - x, and sampling integrates dx/ds = v from s = 1 (pure noise) to s = 0
with Euler steps. Noise levels are "shifted" towards the noisy end, s' = k s / (1 + (k - 1) s), with k = 5 for
video latents and k = 1 (no shift) for actions, as LingBot-VA does; in training one level is drawn per latent
frame (video) and per segment (actions), so every segment of a sequence sits at its own noise level.

Shape key: B batch, S segments, and `...` any trailing sample dims (V, C, h, w for video; A_seg, A for actions).

Design choices:
- Noise levels are continuous (uniform u in [0, 1), then shifted), not LingBot-VA's 1,000-entry grid: the
  same distribution up to discretisation, and no table to keep in sync between training and sampling.
- The loss is an unweighted MSE on the velocity (LingBot-VA weights timesteps by a bell curve; the paper
  only says "diffusion denoising mean-squared error").
- The adaLN timestep fed to the network is 1000 s (the convention of Wan/LingBot-VA's timesteps).
- `action_prediction` "sample" (not LingBot-VA's, off by default; issue 22's ladder): the action network predicts the
  clean chunk x^ instead of the velocity, trained by an MSE on x (the velocity MSE weighted by 1/s^2), and sampling
  turns it into the velocity v = (x_s - x^) / s of the same Euler integrator (every level it meets is > 0). A small
  network then need not copy the input noise e through to its output to cancel it, which a velocity network of
  the CPU scale does not learn well (docs/results.md, the ladder); the same schedule, noise and sampler.
"""

from dataclasses import dataclass
from typing import Callable

import torch


PREDICTIONS = ("velocity", "sample")


@dataclass(frozen=True)
class FlowConfig:
    shift_video: float = 5.0  # LingBot-VA's snr_shift for video latents (docs/design.md, "Model")
    shift_action: float = 1.0  # LingBot-VA's action_snr_shift: actions are denoised on an unshifted schedule
    steps_video: int = 10  # Euler steps per predicted latent frame at inference; a CPU-friendly default
    steps_action: int = 10  # Euler steps per action chunk at inference
    # E: segments of the predicted action horizon (backbone.action_horizon) executed per decision at inference,
    # 1 <= E <= H; the chunk's later actions are logged, not executed. 1 = LingBot-VA's decision every segment
    execute_segments: int = 1
    history_sigma_max: float = 0.5  # noisy-history augmentation draws u in [0, this) before the shift (LingBot-VA)
    # what the network's action output means: "velocity" e - x (LingBot-VA) or "sample", the clean chunk x (above)
    action_prediction: str = "velocity"

    def __post_init__(self):
        for name in ("shift_video", "shift_action"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FlowConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("steps_video", "steps_action", "execute_segments"):
            if getattr(self, name) < 1:
                raise ValueError(f"FlowConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.action_prediction not in PREDICTIONS:
            raise ValueError(f"FlowConfig.action_prediction must be one of {PREDICTIONS}, got {self.action_prediction!r}")
        if not 0 < self.history_sigma_max <= 1:
            raise ValueError(f"FlowConfig.history_sigma_max must be in (0, 1], got {self.history_sigma_max}")


def shift_sigma(sigma, shift: float):
    """s' = k s / (1 + (k - 1) s): maps [0, 1] onto itself, k > 1 pushes levels towards noise."""
    return shift * sigma / (1 + (shift - 1) * sigma)


def sample_sigma(shape, shift: float, *, low: float = 0.0, high: float = 1.0, generator=None, device=None):
    """Shifted noise levels: u ~ U[low, high) per entry of `shape` (e.g. (B, S): one per segment), then shifted."""
    u = torch.rand(shape, generator=generator, device=device) * (high - low) + low
    return shift_sigma(u, shift)


def _expand(sigma, x):
    """sigma (B, S) -> (B, S, 1, ..., 1) broadcastable against x (B, S, ...)."""
    return sigma.reshape(sigma.shape + (1,) * (x.dim() - sigma.dim())).to(x.dtype)  # (B, S, 1, ..., 1)


def add_noise(x, noise, sigma):
    """x_s = (1 - s) x + s e. x, noise (B, S, ...); sigma (B, S) -> (B, S, ...)."""
    s = _expand(sigma, x)
    return (1 - s) * x + s * noise


def velocity_target(x, noise):
    """The regression target v = e - x of the velocity parameterisation. (B, S, ...) -> (B, S, ...)."""
    return noise - x


def velocity_from_sample(x_s, x_hat, sigma):
    """The velocity (x_s - x^) / s implied by a predicted clean sample x^ at level s: exact for x_s = (1 - s) x^ + s e.
    x_s, x_hat (B, S, ...); sigma (B, S), every entry > 0 -> (B, S, ...)."""
    return (x_s - x_hat) / _expand(sigma, x_s)


def sigma_schedule(steps: int, shift: float, device=None):
    """Sampling levels (steps + 1,) from 1 down to 0: the uniform grid 1 - k/steps, shifted."""
    u = torch.linspace(1.0, 0.0, steps + 1, device=device)
    return shift_sigma(u, shift)


def euler_sample(velocity: Callable, noise, steps: int, shift: float):
    """Integrate from pure noise to a sample: x <- x + (s_next - s) v(x, s).

    velocity(x (B, ...), sigma (B,)) -> (B, ...); noise (B, ...). With steps = 1 this is x = e - v(e, 1),
    which is what the training forward predicts at s = 1: the equivalence tests rely on it.
    """
    sigmas = sigma_schedule(steps, shift, device=noise.device)
    x = noise
    for s, s_next in zip(sigmas[:-1], sigmas[1:]):
        sigma = s.expand(noise.shape[0]).to(noise.dtype)  # (B,)
        x = x + (s_next - s).to(noise.dtype) * velocity(x, sigma)
    return x
