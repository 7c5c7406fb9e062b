"""Throughput of the world action model on this machine (issue 5): training segments/s and streaming latency.

Training: AdamW steps of `WorldActionModel.loss`, the models of a preset taking turns step by step, on synthetic
episodes shaped like the data (F frames, J = 4 actions per frame), batch windows of S = objective.segments
segments starting at frame F - S, so memory is written from frame 0 through F - 1 as in `dimwam train`. A "segment" is one (latent frame, action chunk) pair carrying
loss; segments/s = batch x S / seconds per optimiser step (forward + backward + AdamW). The median of the timed
steps is reported, after warm-up steps, because absolute times drift on shared machines; CPU-seconds per step
(process time) are printed too: with --threads 1 they measure the work even when other jobs share the cores.

Streaming: one episode, ms per `observe` and per `predict` (default Euler steps, and skip_video) once the KV
cache is full.

    python bench/train.py                                  # debug and default, with and without memory
    python bench/train.py --preset default --variant 4x8 --batch 8 --threads 2
    python bench/train.py --preset default --set model.backbone.patch=2 --no-stream   # LingBot-VA's 2x2 patches
"""

import argparse
import os
import statistics
import time

import torch

from dimwam.config import get_preset, override
from dimwam.wam import ACTIONS, INSTRUCTION, LATENTS, START, WorldActionModel


def _train_setup(preset, batch, frames):
    m = WorldActionModel(preset.model)
    c, S = preset.model.backbone, preset.model.objective.segments
    S = min(S, frames)
    g = torch.Generator().manual_seed(0)
    lat = torch.randn(batch, frames, c.cameras, c.latent_channels, c.latent_size, c.latent_size, generator=g)
    act = torch.randn(batch, frames * c.actions_per_segment, c.action_dim, generator=g)
    b = {LATENTS: lat, ACTIONS: act, INSTRUCTION: "put the block back where it started",
         START: torch.full((batch,), frames - S)}
    return m, b, torch.optim.AdamW(m.parameters(), lr=1e-4), g, batch * S


def train_speeds(setups, steps, warmup=2):
    """One optimiser step of each model in turn, `steps` rounds after `warmup`: interleaved, so that the load of a
    shared machine drifts over all of them alike. -> per model (params, s/step, segments/s, CPU-s/step), medians."""
    times, cpu = [[] for _ in setups], [[] for _ in setups]
    for i in range(warmup + steps):
        for n, (m, b, opt, g, _) in enumerate(setups):
            t, c0 = time.perf_counter(), time.process_time()
            loss, _ = m.loss(b, generator=g)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i >= warmup:
                times[n].append(time.perf_counter() - t)
                cpu[n].append(time.process_time() - c0)
    out = []
    for (m, *_, segs), ts, cs in zip(setups, times, cpu):
        dt = statistics.median(ts)
        out.append((sum(p.numel() for p in m.parameters()), dt, segs / dt, statistics.median(cs)))
    return out


@torch.no_grad()
def stream_speed(preset, segments=None):
    m = WorldActionModel(preset.model).eval()
    c = preset.model.backbone
    n = segments or c.window + 4
    policy = m.stream("put the block back where it started", batch=1)
    frame = torch.randn(1, c.cameras, c.latent_channels, c.latent_size, c.latent_size)
    act = torch.zeros(1, c.actions_per_segment, c.action_dim)
    obs, pred, skip = [], [], []
    for i in range(n):
        t = time.perf_counter()
        policy.observe(frame, None if i == 0 else act)
        obs.append(time.perf_counter() - t)
        t = time.perf_counter()
        policy.predict()
        pred.append(time.perf_counter() - t)
        t = time.perf_counter()
        policy.predict(skip_video=True)
        skip.append(time.perf_counter() - t)
    tail = slice(c.window, None)  # cache full
    return (1e3 * statistics.median(obs[tail]), 1e3 * statistics.median(pred[tail]),
            1e3 * statistics.median(skip[tail]))


@torch.no_grad()
def recompute_speed(preset, chunks=2):
    """ms per chunk without a KV cache: before every denoising step the whole local window of W real frames is
    re-encoded from scratch (a fresh policy observes them all), as a forward over the full sequence must; one
    re-encoding serves a video step and an action step (so this baseline is, if anything, generous)."""
    m = WorldActionModel(preset.model).eval()
    c, fl = preset.model.backbone, preset.model.flow
    frame = torch.randn(1, c.cameras, c.latent_channels, c.latent_size, c.latent_size)
    act = torch.zeros(1, c.actions_per_segment, c.action_dim)
    times = []
    for _ in range(chunks):
        t = time.perf_counter()
        for _ in range(max(fl.steps_video, fl.steps_action)):
            policy = m.stream("put the block back where it started", batch=1)
            for i in range(c.window):
                policy.observe(frame, None if i == 0 else act)
            policy.predict(steps_video=1, steps_action=1)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", nargs="*", default=["debug", "default"])
    ap.add_argument("--variant", nargs="*", default=[None, "lingbot-va"], help="None = the preset's own memory")
    ap.add_argument("--batch", type=int, default=None, help="windows per step (default: the preset's batch size)")
    ap.add_argument("--frames", type=int, default=100, help="frames per synthetic episode (memory written from 0)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-stream", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="change a preset field for every model benched, as `dimwam train --set`")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}, {args.frames}-frame episodes")
    results = {}
    for name in args.preset:
        presets = {v: override(get_preset(name, variant=v), args.set)
                   for v in (None if x in (None, "None", "own") else x for x in args.variant)}
        batches = {v: args.batch or p.train.batch_size for v, p in presets.items()}
        speeds = train_speeds([_train_setup(p, batches[v], args.frames) for v, p in presets.items()], args.steps)
        for (v, p), (params, dt, sps, ct) in zip(presets.items(), speeds):
            b = p.model.backbone
            mem = p.model.memory
            line = (f"{name}/{v or 'dim-wam'}: {params / 1e6:.2f} M params, D {b.d_model} x {b.layers} layers, "
                    f"{b.tokens_per_frame} video tokens/frame, window {b.window}, S {p.model.objective.segments}, "
                    f"memory {f'{mem.banks}x{mem.slots}' if mem else 'none'}; batch {batches[v]}: "
                    f"{dt:.2f} s/step, {sps:.1f} training segments/s ({ct:.2f} CPU-s/step)")
            if not args.no_stream:
                o, pr, sk = stream_speed(p)
                fl = p.model.flow
                line += (f"; stream: observe {o:.1f} ms, predict ({fl.steps_video}+{fl.steps_action} steps) "
                         f"{pr:.1f} ms, predict skip_video {sk:.1f} ms")
                results[(name, v)] = (ct, o + pr)
            else:
                results[(name, v)] = (ct, None)
            print(line, flush=True)
    for name in args.preset:  # ratios last, each measured in this run
        mem, base = results.get((name, None)), results.get((name, "lingbot-va"))
        if mem and base:
            print(f"ratio {name}: DiM-WAM / LingBot-VA CPU-s per training step: {mem[0] / base[0]:.2f}x (target <= 1.3x)")
        if mem and mem[1] is not None:
            p = override(get_preset(name), args.set)
            full = recompute_speed(p)
            print(f"ratio {name}: streaming with KV cache vs recomputing the {p.model.backbone.window}-frame "
                  f"window at every denoising step: {full:.0f} ms / {mem[1]:.0f} ms per chunk = {full / mem[1]:.1f}x (target >= 5x)")


if __name__ == "__main__":
    main()
