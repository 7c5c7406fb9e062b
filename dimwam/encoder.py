"""The frozen image autoencoder that turns camera frames into visual latents (docs/design.md, "Model").

LingBot-VA encodes frames with the pretrained Wan2.2 VAE; nothing pretrained can be downloaded here, so a small
convolutional autoencoder is fitted on the dataset's own frames (`fit`, called by `dimwam encode`) and then
frozen. The world action model only ever sees its latents, so any encoder with the same interface
(`encode`/`decode`/`latent_shape`/`encoder_id`) can stand in.

Shape key: N images, V cameras, H x W pixels (square), C latent channels, h x w latent size = H/f x W/f.

Design choices:
- 64 px -> 8 channels x 8 x 8 (f = 8, like the Wan VAE's spatial factor 16 applied to 128 px inputs, but
  shallower): 512 numbers per camera, a 24x compression. It keeps coarse object layout (a 64 px block of
  ~6 px still shows in one latent cell) at a cost the 2 CPU cores afford: ~0.6 ms per image to encode, ~0.2 s per fitting step of 32 images, and the
  backbone then sees 16 patch tokens per camera. The paper preset's 128 px gives 8 x 16 x 16.
- Deterministic autoencoder (no KL term), MSE on [-1, 1] pixels; after fitting, latents are standardised per
  channel with statistics of the training frames (stored as buffers), so the flow-matching noise (unit
  Gaussian) has the scale of the data, as LingBot-VA normalises Wan latents with latents_mean/std.
- One set of weights for all cameras: each camera image is encoded separately and the camera axis is kept.
- `encoder_id` is a hash of the config and all weights and buffers: it changes whenever the latents would.
"""

import hashlib
import json
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class EncoderConfig:
    image_size: int = 64  # H = W of the camera frames (the default dataset renders 64 px)
    latent_channels: int = 8  # C; 8 x 8 x 8 latents keep coarse layout at 24x compression
    widths: tuple[int, ...] = (16, 32, 64)  # channels per stride-2 stage; 3 stages = factor 8; CPU-sized
    chunk: int = 256  # images per forward in encode/decode, bounds memory on long episodes

    def __post_init__(self):
        if not self.widths or any(w < 1 for w in self.widths):
            raise ValueError(f"EncoderConfig.widths must be non-empty positive ints, got {self.widths}")
        if self.image_size % self.factor:
            raise ValueError(f"EncoderConfig.image_size ({self.image_size}) must be divisible by 2**len(widths) = {self.factor}")
        if self.latent_channels < 1 or self.chunk < 1:
            raise ValueError("EncoderConfig.latent_channels and chunk must be >= 1")

    @property
    def factor(self) -> int:
        return 2 ** len(self.widths)

    @property
    def latent_size(self) -> int:
        return self.image_size // self.factor


def _norm(c):
    return nn.GroupNorm(min(8, c), c)


class ImageAutoencoder(nn.Module):
    """Conv encoder/decoder with per-channel latent standardisation. Images in, latents out, and back."""

    def __init__(self, cfg: EncoderConfig = EncoderConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.widths
        enc = [nn.Conv2d(3, w[0], 3, padding=1), nn.SiLU()]
        for c_in, c_out in zip((w[0],) + w[:-1], w):
            enc += [nn.Conv2d(c_in, c_out, 4, stride=2, padding=1), _norm(c_out), nn.SiLU(),
                    nn.Conv2d(c_out, c_out, 3, padding=1), nn.SiLU()]
        enc += [nn.Conv2d(w[-1], cfg.latent_channels, 1)]
        self.encoder = nn.Sequential(*enc)
        dec = [nn.Conv2d(cfg.latent_channels, w[-1], 3, padding=1), nn.SiLU()]
        for c_in, c_out in zip(w[::-1], w[::-1][1:] + (w[0],)):
            dec += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), _norm(c_out), nn.SiLU(),
                    nn.Conv2d(c_out, c_out, 3, padding=1), nn.SiLU()]
        dec += [nn.Conv2d(w[0], 3, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("latent_mean", torch.zeros(cfg.latent_channels))
        self.register_buffer("latent_std", torch.ones(cfg.latent_channels))

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of one camera image."""
        return (self.cfg.latent_channels, self.cfg.latent_size, self.cfg.latent_size)

    @property
    def encoder_id(self) -> str:
        """Stable id of this encoder: sha256 of the config and every weight and buffer, 16 hex digits."""
        h = hashlib.sha256(json.dumps(asdict(self.cfg), sort_keys=True).encode())
        for name, t in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:16]

    # --- pixels <-> [-1, 1] tensors

    def _to_input(self, images):
        """(N, H, W, 3) uint8 or float in [0, 1] -> (N, 3, H, W) float in [-1, 1] on this device."""
        x = torch.as_tensor(np.asarray(images) if not torch.is_tensor(images) else images)
        if x.shape[-1] != 3 or x.shape[-2] != self.cfg.image_size or x.shape[-3] != self.cfg.image_size:
            raise ValueError(f"images must be (..., {self.cfg.image_size}, {self.cfg.image_size}, 3), "
                             f"got {tuple(x.shape)}")
        x = x.to(self.latent_mean.device)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        return x.permute(0, 3, 1, 2) * 2 - 1  # (N, 3, H, W)

    def _encode_raw(self, x):
        """(N, 3, H, W) in [-1, 1] -> unnormalised latents (N, C, h, w)."""
        return self.encoder(x)

    def _normalize(self, z):
        return (z - self.latent_mean[:, None, None]) / self.latent_std[:, None, None]

    # --- public interface

    @torch.no_grad()
    def encode(self, images):
        """images (N, H, W, 3) or (N, V, H, W, 3), uint8 or float in [0, 1] -> latents (N, [V,] C, h, w)."""
        x = torch.as_tensor(np.asarray(images) if not torch.is_tensor(images) else images)
        lead = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:])  # (N V, H, W, 3)
        out = [self._normalize(self._encode_raw(self._to_input(x[i:i + self.cfg.chunk])))
               for i in range(0, x.shape[0], self.cfg.chunk)]
        z = torch.cat(out) if out else torch.zeros(0, *self.latent_shape, device=self.latent_mean.device)
        return z.reshape(*lead, *self.latent_shape)  # (N, [V,] C, h, w)

    @torch.no_grad()
    def decode(self, latents, as_uint8: bool = True):
        """latents (N, [V,] C, h, w) -> images (N, [V,] H, W, 3): uint8, or float in [0, 1] if not as_uint8."""
        z = latents.to(self.latent_mean.device).float()
        lead = z.shape[:-3]
        z = z.reshape(-1, *self.latent_shape)  # (N V, C, h, w)
        z = z * self.latent_std[:, None, None] + self.latent_mean[:, None, None]
        out = [self.decoder(z[i:i + self.cfg.chunk]) for i in range(0, z.shape[0], self.cfg.chunk)]
        x = torch.cat(out) if out else torch.zeros(0, 3, self.cfg.image_size, self.cfg.image_size)
        x = ((x.clamp(-1, 1) + 1) / 2).permute(0, 2, 3, 1)  # (N V, H, W, 3) in [0, 1]
        x = x.reshape(*lead, *x.shape[1:])  # (N, [V,] H, W, 3)
        return (x * 255).round().to(torch.uint8) if as_uint8 else x

    def freeze(self) -> "ImageAutoencoder":
        """Eval mode and no gradients: the encoder is fixed once the latents exist."""
        self.eval()
        self.requires_grad_(False)
        return self


# -----------------------------------------------------------------------------
# fitting


def _batches(frames, batch_size, generator):
    """Yield (n, H, W, 3) uint8 batches forever from a tensor/array, or pass through an iterable of batches."""
    if torch.is_tensor(frames) or isinstance(frames, np.ndarray):
        x = torch.as_tensor(frames)
        x = x.reshape(-1, *x.shape[-3:])  # cameras are just more images
        if x.shape[0] == 0:
            raise ValueError("fit() got no frames")
        while True:
            yield x[torch.randint(0, x.shape[0], (batch_size,), generator=generator)]
    else:
        for batch in frames:
            b = torch.as_tensor(np.asarray(batch) if not torch.is_tensor(batch) else batch)
            yield b.reshape(-1, *b.shape[-3:])  # (n V, H, W, 3)


def detail_weights(x, weight: float):
    """Per-pixel loss weights (n, 1, H, W) for images x (n, 3, H, W) in [-1, 1]: 1 + weight where a pixel differs
    from its 5x5 neighbourhood mean (summed over RGB, saturating at 0.3): small objects and edges, the few
    pixels of a block that a plain MSE can drop at no cost (diagnostics/encoder_objects.py measures it)."""
    detail = (x - F.avg_pool2d(x, 5, stride=1, padding=2, count_include_pad=False)).abs().sum(1, keepdim=True)
    return 1 + weight * (detail / 0.3).clamp(max=1)


def fit(model: ImageAutoencoder, frames, steps: int, *, batch_size: int = 32, lr: float = 2e-3, seed: int = 0,
        calibration_frames: int = 2048, log=None, log_every: int = 100, detail_weight: float = 0.0) -> dict:
    """Fit the autoencoder by pixel MSE, then standardise its latents and freeze it.

    detail_weight > 0 weights the MSE towards detailed pixels (`detail_weights`); 0, the default, is plain MSE.

    frames: a tensor/array (N, [V,] H, W, 3) uint8 (sampled with replacement), or an iterable yielding such
    batches (consumed one per step; it must last `steps` batches). log(step, loss) is called every log_every
    steps. Latent statistics come from up to `calibration_frames` frames (the most recent batches for an
    iterable). Returns {"loss": [per-step MSE], "psnr": dB of the final calibration pass}.
    """
    if steps < 1:
        raise ValueError(f"fit() needs steps >= 1, got {steps}")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model.train()
    model.requires_grad_(True)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(  # short warm-up, cosine to 10%
        opt, lambda s: min(1.0, (s + 1) / 50) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0)))))
    recent, losses = [], []
    it = _batches(frames, batch_size, gen)
    for step in range(steps):
        try:
            batch = next(it)
        except StopIteration:
            raise ValueError(f"fit(): the frame iterable ran out after {step} of {steps} steps") from None
        recent.append(batch)
        while sum(b.shape[0] for b in recent[1:]) >= calibration_frames:
            recent.pop(0)
        x = model._to_input(batch)
        rec = model.decoder(model._encode_raw(x))
        if detail_weight > 0:
            w = detail_weights(x, detail_weight)
            loss = (w * (rec - x) ** 2).mean() / w.mean()
        else:
            loss = F.mse_loss(rec, x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if log is not None and (step % log_every == 0 or step == steps - 1):
            log(step, losses[-1])

    # calibrate: per-channel mean/std of the latents (eq. of LingBot-VA's latents_mean/std normalisation)
    model.eval()
    if torch.is_tensor(frames) or isinstance(frames, np.ndarray):
        x = torch.as_tensor(frames)
        x = x.reshape(-1, *x.shape[-3:])  # (N V, H, W, 3)
        calib = x[torch.randperm(x.shape[0], generator=gen)[:calibration_frames]]
    else:
        calib = torch.cat(recent)[-calibration_frames:]
    with torch.no_grad():
        zs, mse = [], 0.0
        for i in range(0, calib.shape[0], model.cfg.chunk):
            x = model._to_input(calib[i:i + model.cfg.chunk])
            z = model._encode_raw(x)
            zs.append(z)
            mse += F.mse_loss(model.decoder(z), x, reduction="sum").item()
        z = torch.cat(zs)  # (n, C, h, w)
        model.latent_mean.copy_(z.mean(dim=(0, 2, 3)))
        model.latent_std.copy_(z.std(dim=(0, 2, 3)).clamp_min(1e-4))
        mse /= calib.numel()
    model.freeze()
    psnr = 10 * math.log10(4.0 / max(mse, 1e-12))  # peak-to-peak range of [-1, 1] is 2
    return {"loss": losses, "psnr": psnr}
