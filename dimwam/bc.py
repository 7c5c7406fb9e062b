"""A behaviour-cloning reference policy: what a user would train instead of a world action model (issue 22).

It plays the role Diffusion Policy and ACT play in the paper's Table II, and it is the rung of the ladder from
a policy that learns this project's motor skills to the WAM's recipe (docs/results.md). Memory-free, with the
same local context the world action model gets, and nothing privileged:

- input: the frozen encoder's latents of the last `window` segments (every `frame_every`-th one, the newest
  always included; frames before the episode's first repeat frame 0), every camera, and the latest executed
  action (the arm's commanded joint positions and gripper; none before the first chunk, flagged);
- a small conv head shared by every frame and camera, the cameras' features side by side, the window's frames
  flattened into an MLP (a "small temporal encoder" over the window);
- output: a chunk of `chunk` absolute joint targets + gripper, regressed with MSE on the normalised actions
  (`objective="mse"`), or denoised by flow matching as the world action model's actions are (`objective="flow"`:
  the same noise schedule, velocity target and Euler sampler, dimwam/flow.py; a rung of the ladder);
  `execute` of them are run before the next decision (receding horizon, as Diffusion Policy and ACT).

Measured before it came into the project (issue 22's table, one CPU thread, 50 put_back_block demonstrations):
this shape, ~1 M parameters, trained 12 minutes, completed to_centre in 19 and press_button in 18 of 20 held-out
rollouts, where the same head on the newest frame alone did 6 and 4.

Shape key: B batch, S decisions (segments) of a training window, n context frames, V cameras, C latent channels,
h x w latent size, A action dim, L chunk length, N = B S decisions flattened.
"""

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from dimwam import observation
from dimwam.actions import ActionBounds
from dimwam.flow import add_noise, euler_sample, sample_sigma, velocity_from_sample, velocity_target

# the batch keys are the world action model's (dimwam/wam.py), so one training loop serves both
LATENTS, ACTIONS, ACTION_MASK, NUM_FRAMES, START = "latents", "actions", "action_mask", "num_frames", "start"


OBJECTIVES = ("mse", "flow")


@dataclass(frozen=True)
class BCConfig:
    """The behaviour-cloning reference (`dimwam train --model bc`)."""

    window: int = observation.WINDOW  # segments of context, the world action model's window (paper: 30 frames)
    frame_every: int = 3  # every 3rd frame of the window: 10 frames, what the reference measured with
    chunk: int = 16  # actions predicted per decision (Diffusion Policy's horizon 16)
    execute: int = 8  # of them run before the next decision (receding horizon; DP's 8)
    width: int = 64  # conv channels of the per-frame head
    frame_dim: int = 64  # features per camera and frame
    hidden: int = 512  # MLP width over the window
    objective: str = "mse"  # "mse": a regressed chunk; "flow": flow matching on the chunk, as the WAM's actions
    sigma_dim: int = 32  # sinusoidal features of the noise level fed to the MLP (objective "flow")

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"BCConfig.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.sigma_dim % 2:
            raise ValueError(f"BCConfig.sigma_dim must be even, got {self.sigma_dim}")
        for name in ("window", "frame_every", "chunk", "execute", "width", "frame_dim", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"BCConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.execute > self.chunk:
            raise ValueError(f"BCConfig.execute ({self.execute}) must be <= chunk ({self.chunk})")

    @property
    def frames(self) -> int:
        """n: context frames, the newest and every frame_every-th before it within the window."""
        return (self.window - 1) // self.frame_every + 1


class FrameHead(nn.Module):
    """One camera's latent (C, h, w) -> a feature vector: three 3x3 convolutions, two of stride 2, and a linear map."""

    def __init__(self, channels: int, size: int, width: int, out: int):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(channels, width, 3, padding=1), nn.GELU(),
                                  nn.Conv2d(width, width, 3, stride=2, padding=1), nn.GELU(),
                                  nn.Conv2d(width, width, 3, stride=2, padding=1), nn.GELU())
        s = -(-(-(-size // 2)) // 2)  # ceil(ceil(size / 2) / 2)
        self.proj = nn.Linear(width * s * s, out)

    def forward(self, x):
        """x (N, C, h, w) -> (N, out)."""
        return self.proj(self.conv(x).flatten(1))


class BCPolicy(ActionBounds):
    """The reference policy; `loss` for training (the world action model's batches), `stream` for closed loop.

    cfg is the project's ModelConfig with `bc` set: the latent shape, cameras, action dim and actions per
    segment J come from its backbone fields (the data the checkpoint meets), the policy's own knobs from cfg.bc.
    """

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        b, c = cfg.backbone, cfg.bc
        if c.execute % b.actions_per_segment:
            raise ValueError(f"BCConfig.execute ({c.execute}) must be a multiple of the {b.actions_per_segment} actions "
                             "per segment: the policy decides on a rendered frame")
        self._init_action_bounds(b.action_dim)
        self.head = FrameHead(b.latent_channels, b.latent_size, c.width, c.frame_dim)
        n_in = c.frames * b.cameras * c.frame_dim + b.action_dim + 1  # window features, latest action, its flag
        self.flow = c.objective == "flow"
        if self.flow:  # and the noisy chunk with its noise level
            n_in += c.chunk * b.action_dim + c.sigma_dim
        self.mlp = nn.Sequential(nn.LayerNorm(n_in), nn.Linear(n_in, c.hidden), nn.GELU(),
                                 nn.Linear(c.hidden, c.hidden), nn.GELU(), nn.Linear(c.hidden, c.chunk * b.action_dim))

    def frame_features(self, frames):
        """Latent frames (..., V, C, h, w) -> per-frame features (..., V frame_dim), the cameras side by side."""
        lead = frames.shape[:-4]
        return self.head(frames.flatten(0, -4)).reshape(*lead, -1)  # (..., V frame_dim)

    def act(self, feat, last_action, has_last, noisy=None, sigma=None):
        """feat (N, n, V frame_dim) `frame_features` of the context frames, oldest first; last_action (N, A)
        normalised; has_last (N,) bool (False before the first executed chunk) -> normalised chunk (N, L, A);
        with objective "flow", the velocity of the noisy chunk `noisy` (N, L, A) at noise levels sigma (N,), or its
        clean chunk with flow.action_prediction "sample"."""
        N = feat.shape[0]
        feat = feat.reshape(N, -1)  # (N, n V frame_dim)
        last = last_action * has_last[:, None]
        parts = [feat, last, has_last[:, None].float()]
        if self.flow:
            half = self.cfg.bc.sigma_dim // 2
            freq = torch.exp(-torch.arange(half, device=feat.device) * (9.2103 / half))  # 1 .. 1e-4, Wan's timestep
            arg = 1000 * sigma[:, None] * freq  # the adaLN convention of the backbone: t = 1000 s
            parts += [noisy.flatten(1), torch.cos(arg), torch.sin(arg)]
        return self.mlp(torch.cat(parts, dim=1)).reshape(N, self.cfg.bc.chunk, -1)  # (N, L, A)

    def sample(self, feat, last_action, has_last, generator=None, steps=None, noise_scale: float = 1.0):
        """The normalised chunk (N, L, A) at a decision: the regression, or (flow) Euler-integrated from noise
        drawn from `generator` times `noise_scale`, in `steps` steps (default cfg.flow.steps_action)."""
        if not self.flow:
            return self.act(feat, last_action, has_last)
        fl = self.cfg.flow
        noise = noise_scale * torch.randn((feat.shape[0], self.cfg.bc.chunk, self.action_low.shape[0]),
                                          generator=generator).to(feat.device)
        if fl.action_prediction == "sample":
            def velocity(x, s):
                return velocity_from_sample(x, self.act(feat, last_action, has_last, x, s), s)
        else:
            def velocity(x, s):
                return self.act(feat, last_action, has_last, x, s)
        return euler_sample(velocity, noise, fl.steps_action if steps is None else steps, fl.shift_action)

    def context_index(self, k):
        """Decision frames k (...) long -> the context frames (..., n) long, oldest first, clamped at frame 0."""
        c = self.cfg.bc
        back = torch.arange(c.frames - 1, -1, -1, device=k.device) * c.frame_every  # (n,)
        return (k[..., None] - back).clamp_min(0)

    def loss(self, batch: dict, generator: torch.Generator | None = None):
        """MSE of the normalised action chunks at every decision of the batch's windows -> (total, {term: scalar}).

        batch: as `WorldActionModel.loss` (rows are episode prefixes from frame 0; the window of
        objective.segments decisions starts at batch[START]); the decision at frame k predicts actions
        J k .. J k + L - 1 (those after the episode's last action carry no loss). generator is unused: the
        regression has no noise; flow matching draws its levels and noise from it."""
        lat, dev = batch[LATENTS], batch[LATENTS].device
        B, Fr = lat.shape[:2]
        J, L = self.cfg.backbone.actions_per_segment, self.cfg.bc.chunk
        num_frames = batch.get(NUM_FRAMES, torch.full((B,), Fr)).to(dev)
        start = batch.get(START, torch.zeros(B, dtype=torch.long)).to(dev)
        S = min(self.cfg.objective.segments, Fr)
        k = start[:, None] + torch.arange(S, device=dev)  # (B, S) decision frames
        valid = k < num_frames[:, None]
        k = k.clamp(max=Fr - 1)
        rows = torch.arange(B, device=dev)[:, None, None]
        ctx = self.context_index(k)  # (B, S, n)
        # each frame's features once per row, not once per decision that sees it (the decisions of a window share
        # most of their context): the frames from the first decision's oldest context frame to the last decision
        lo = ctx[:, :1, :1]  # (B, 1, 1)
        span = torch.arange(int((ctx - lo).max()) + 1, device=dev)  # (U,)
        feat = self.frame_features(lat[rows[:, 0], (lo[:, 0] + span).clamp(max=Fr - 1)])  # (B, U, V frame_dim)
        feat = feat[rows, ctx - lo]  # (B, S, n, V frame_dim)
        a = self.normalize_actions(batch[ACTIONS].to(dev))  # (B, Ta, A)
        m = batch.get(ACTION_MASK, torch.ones(a.shape[:2], dtype=torch.bool)).to(dev)
        Ta = a.shape[1]
        a, m = F.pad(a, (0, 0, 0, L)), F.pad(m, (0, L))  # the chunks of the last decisions run past the end
        steps = J * k[..., None] + torch.arange(L, device=dev)  # (B, S, L)
        target, tmask = a[rows, steps], m[rows, steps] & valid[..., None]  # (B, S, L, A), (B, S, L)
        prev = (J * k - 1).clamp(0, Ta - 1)
        has_last = k > 0
        args = (feat.flatten(0, 1), a[rows[..., 0], prev].flatten(0, 1), has_last.flatten())
        if self.flow:  # eq. of dimwam/flow.py: x_s = (1 - s) x + s e, target e - x, one level per decision
            x = target.flatten(0, 1)  # (N, L, A)
            sig = sample_sigma((x.shape[0],), self.cfg.flow.shift_action, generator=generator).to(dev)
            e = torch.randn(x.shape, generator=generator).to(dev)
            pred = self.act(*args, add_noise(x, e, sig), sig)
            target = x if self.cfg.flow.action_prediction == "sample" else velocity_target(x, e)
        else:
            pred = self.act(*args)
        err = ((pred - target.reshape(pred.shape)) ** 2).mean(-1).reshape(tmask.shape)  # (B, S, L)
        l_action = (err * tmask).sum() / tmask.sum().clamp_min(1)
        return l_action, {"action": l_action.detach(), "total": l_action.detach()}

    def stream(self, instruction=None, batch: int = 1, action_history=None) -> "BCStream":
        """A closed-loop policy for `batch` parallel episodes (the instruction is unused: one policy per task,
        as the memory tasks' instruction is the same for every variant; action_history is the WAM's option)."""
        return BCStream(self, batch)


class BCStream:
    """Closed loop, in the world action model's `StreamingPolicy` protocol (pipeline/policy.py drives both):
    `observe(latent_frame, actions_executed)` at every segment, `predict()` when the executed chunk is used up."""

    def __init__(self, model: BCPolicy, batch: int):
        self.model, self.B = model, batch
        self.frames: list[torch.Tensor] = []  # the observed latent frames, (B, V, C, h, w) each
        self.last = None  # the latest executed action (B, A), raw

    @torch.no_grad()
    def observe(self, latent_frame, actions_executed=None):
        """latent frame (B, V, C, h, w); the raw actions (B, J, A) executed since the previous one (None first)."""
        if actions_executed is not None:
            self.last = torch.as_tensor(actions_executed, dtype=torch.float32)[:, -1]
        keep = self.model.cfg.bc.window
        self.frames = (self.frames + [latent_frame.float()])[-keep:]

    @torch.no_grad()
    def predict(self, steps_video=None, steps_action=None, skip_video=None, generator=None, noise_scale=1.0):
        """The next `execute` raw actions -> (None, actions (B, execute, A), {"chunk": the whole raw chunk}).
        steps_action, generator and noise_scale as the world action model's, for objective "flow" (the regression
        ignores them); there is no imagined frame (steps_video, skip_video do not apply)."""
        if not self.frames:
            raise ValueError("observe() the first frame before predict()")
        m = self.model
        k = torch.tensor(len(self.frames) - 1)  # the newest frame, indexed within the buffer
        window = torch.stack(self.frames, 1)[:, m.context_index(k)]  # (B, n, V, C, h, w)
        has = torch.full((self.B,), self.last is not None)
        last = m.normalize_actions(self.last) if self.last is not None else torch.zeros(self.B, m.action_low.shape[0])
        chunk = m.denormalize_actions(m.sample(m.frame_features(window), last, has, generator, steps_action,
                                               noise_scale))  # (B, L, A)
        return None, chunk[:, :m.cfg.bc.execute], {"chunk": chunk}
