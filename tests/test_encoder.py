"""Contract tests for dimwam/encoder.py: shapes with and without a camera axis, fitting, standardised latents,
a stable encoder id. Uses the debug preset's 32 px encoder on synthetic frames (coloured squares)."""

import numpy as np
import pytest
import torch

from dimwam.config import get_preset
from dimwam.encoder import EncoderConfig, ImageAutoencoder, fit


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


CFG = get_preset("debug").encoder  # 32 px -> 4 x 4 x 4


def _frames(n, size=32, seed=0):
    """n (size, size, 3) uint8 frames: a grey background with one coloured 8 px square."""
    g = torch.Generator().manual_seed(seed)
    x = torch.full((n, size, size, 3), 60, dtype=torch.uint8)
    for i in range(n):
        r, c = torch.randint(0, size - 8, (2,), generator=g).tolist()
        x[i, r:r + 8, c:c + 8] = torch.randint(0, 256, (3,), generator=g).to(torch.uint8)
    return x


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    ae = ImageAutoencoder(CFG)
    frames = _frames(256)
    report = fit(ae, frames, steps=150, batch_size=32, lr=3e-3)
    return ae, frames, report


def test_shapes_with_and_without_a_camera_axis():
    ae = ImageAutoencoder(CFG)
    assert ae.latent_shape == (4, 4, 4)
    x = _frames(6)
    z = ae.encode(x)
    assert z.shape == (6, 4, 4, 4)
    zv = ae.encode(x.reshape(3, 2, 32, 32, 3))  # (N, V, H, W, 3): each camera encoded separately
    assert zv.shape == (3, 2, 4, 4, 4) and torch.allclose(zv.reshape(6, 4, 4, 4), z, atol=1e-6)
    img = ae.decode(zv)
    assert img.shape == (3, 2, 32, 32, 3) and img.dtype == torch.uint8
    assert ae.decode(z, as_uint8=False).dtype == torch.float32
    assert torch.allclose(ae.encode(x.numpy()), z)  # numpy in
    assert torch.allclose(ae.encode(x.float() / 255), z, atol=1e-5)  # float in [0, 1] == uint8
    with pytest.raises(ValueError, match="32, 32, 3"):
        ae.encode(torch.zeros(2, 16, 16, 3, dtype=torch.uint8))


def test_fit_learns_reconstruction_and_standardises_latents(fitted):
    ae, frames, report = fitted
    losses = report["loss"]
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) / 5
    assert report["psnr"] > 20  # measured 23 dB after 150 steps
    z = ae.encode(frames)
    assert z.mean(dim=(0, 2, 3)).abs().max() < 0.05  # standardised per channel on the training frames
    assert (z.std(dim=(0, 2, 3)) - 1).abs().max() < 0.05
    recon = ae.decode(z).float()
    assert (recon - frames.float()).abs().mean() < 12  # out of 255; measured 8
    assert not any(p.requires_grad for p in ae.parameters()) and not ae.training  # frozen


def test_fit_accepts_an_iterable_of_batches():
    ae = ImageAutoencoder(CFG)
    frames = _frames(64)
    batches = [frames[i:i + 16] for i in range(0, 64, 16)]
    report = fit(ae, batches, steps=4, batch_size=16)
    assert len(report["loss"]) == 4
    with pytest.raises(ValueError, match="ran out"):
        fit(ImageAutoencoder(CFG), iter(batches), steps=5)


def test_encoder_id_is_stable_and_tracks_weights(fitted):
    ae = fitted[0]
    a = ImageAutoencoder(CFG)
    b = ImageAutoencoder(CFG)
    b.load_state_dict(a.state_dict())
    assert a.encoder_id == b.encoder_id and len(a.encoder_id) == 16
    assert ae.encoder_id != a.encoder_id  # fitting changed the weights and the latent statistics
    with torch.no_grad():
        b.latent_std.mul_(2)
    assert b.encoder_id != a.encoder_id  # the normalisation changes the latents, so the id


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        EncoderConfig(image_size=36, widths=(8, 16, 16))
    assert EncoderConfig().latent_size == 8 and EncoderConfig(image_size=128).latent_size == 16


@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_detail_weights_single_out_small_objects_and_the_weighted_fit_keeps_them_better():
    from dimwam.encoder import detail_weights

    x = torch.full((1, 3, 16, 16), -0.5)
    x[:, :, 6:9, 6:9] = 0.8  # a 3 px block on a flat table
    w = detail_weights(x, 20.0)
    assert w.shape == (1, 1, 16, 16) and torch.all(w[..., :3, :3] == 1) and w[0, 0, 7, 7] > 10

    g = torch.Generator().manual_seed(1)
    frames = torch.full((256, 32, 32, 3), 200, dtype=torch.uint8)  # bright table, small dark blocks (the head view)
    where = torch.randint(0, 29, (256, 2), generator=g)
    for i, (r, c) in enumerate(where.tolist()):
        frames[i, r:r + 3, c:c + 3] = torch.tensor([200, 120, 20], dtype=torch.uint8)
    errors = []
    for weight in (0.0, 20.0):
        torch.manual_seed(0)
        ae = ImageAutoencoder(CFG)
        fit(ae, frames, steps=150, batch_size=32, lr=3e-3, detail_weight=weight)
        with torch.no_grad():
            rec = ae.decode(ae.encode(frames[:64]))
        rec = torch.as_tensor(np.asarray(rec)).float()
        block = torch.zeros(64, 32, 32, dtype=torch.bool)
        for i, (r, c) in enumerate(where[:64].tolist()):
            block[i, r:r + 3, c:c + 3] = True
        errors.append(((rec - frames[:64].float()) ** 2)[block].mean().item())
    assert errors[1] < 0.7 * errors[0], errors  # the weighted loss keeps the blocks
