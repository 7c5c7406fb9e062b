"""Where on its way into DiM-WAM's memory is the task's deciding variable lost? A linear probe at each step.

    python diagnostics/memory_probe.py data/suite/observe_and_pick_up CKPT [more ckpts] [--frame 2] [--by-part]

For every demonstration, teacher-forced (`pipeline/teacher_forced.py`), three feature vectors of the same
evidence, each probed for the memory variable (ridge to its one-hot, cross-validated by episode, as
`encoder_probe.py`, whose latent probe is the step before these):
1. the event features of one evidence frame (--frame, inside `info["evidence"]`): `event_features`, the (Lv, D)
   tokens the memory is written from (dimwam/wam.py);
2. the candidate events the writer makes of that frame: `dhem.writer`, one (D,) summary per bank by the bank's
   learnable query (eq:bank_conditioned_extraction), concatenated over the K banks;
3. the memory tokens of the evidence events at the decision: after observing frames 0..decision, per bank the
   mean of the valid slots whose timestamp lies inside the evidence interval (merged events included: they sit at
   mass-weighted times, eq:mass_merge), concatenated over the banks (zeros for a bank without one).
Printed per checkpoint, with the probe's accuracy against chance; `--by-part` takes steps 1 and 2 apart (each token,
each bank's candidate) and names the token each bank's writer query weighs most. A step whose accuracy falls to
chance is where the variable is lost: the policy cannot choose by what its memory no longer holds.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from encoder_probe import ridge_cv  # noqa: E402  (diagnostics/encoder_probe.py, a sibling script)

STEPS = ("event features of the evidence frame", "the writer's candidate events of it",
         "memory tokens of the evidence events at the decision")


@torch.no_grad()
def features(model, episode, info: dict, frame: int) -> list[np.ndarray]:
    """The three feature vectors of `STEPS` for one demonstration (teacher-forced up to its decision)."""
    J = model.cfg.backbone.actions_per_segment
    # the evidence interval's end in segments, as memory_evidence.py takes it: a segment k is inside when k < end
    decision, end = info["decision_step"] // J, float(info["evidence"][1]) / J
    if not 0 <= frame < end:
        raise SystemExit(f"--frame {frame} is not inside the evidence interval (segments 0-{math.ceil(end) - 1})")
    pol = model.stream(episode.instruction, 1, None)
    for k in range(min(decision + 1, episode.latents.shape[0])):
        pol.observe(episode.latents[k][None], None if k == 0 else episode.actions[(k - 1) * J:k * J][None])
    feat = model.event_features(episode.latents[frame][None, None])[0, 0]  # (Lv, D)
    cand = model.dhem.writer(feat[None])[0]  # (K, D)
    m = pol.memory
    tok, time, valid = m.tokens[0].numpy(), m.time[0].numpy(), m.valid[0].numpy()
    inside = valid & (time < end)
    held = np.stack([tok[k][inside[k]].mean(0) if inside[k].any() else np.zeros(tok.shape[-1]) for k in range(len(tok))])
    return [feat.numpy().ravel(), cand.numpy().ravel(), held.ravel()]


@torch.no_grad()
def writer_attention(model, feat: np.ndarray) -> np.ndarray:
    """Event features (E, Lv, D) -> (E, K, Lv): each bank's weights over the frame's tokens when the writer makes
    its candidate (a_{i,k,j} of eq:bank_conditioned_extraction)."""
    return model.dhem.writer.attention(torch.from_numpy(feat))[1].numpy()


def by_part(rows: list[list[np.ndarray]], attention: np.ndarray, values: np.ndarray) -> dict:
    """Steps 1 and 2 taken apart: the probe on each event-feature token and on each bank's candidate alone, and
    the token each bank's writer query weighs most (mean weights over the demonstrations, attention (E, K, Lv))."""
    E, K, Lv = attention.shape
    feat = np.stack([r[0] for r in rows]).reshape(E, Lv, -1)
    cand = np.stack([r[1] for r in rows]).reshape(E, K, -1)
    mean = attention.mean(0)  # (K, Lv)
    return {"token": [probe(feat[:, j], values) for j in range(Lv)],
            "bank": [probe(cand[:, k], values) for k in range(K)],
            "top_token": mean.argmax(1).tolist(), "top_weight": mean.max(1).tolist()}


def probe(x: np.ndarray, values: np.ndarray, folds: int = 5) -> float:
    """Cross-validated accuracy of a ridge probe from x (n, d) to the discrete values (n,), one episode per row."""
    onehot = np.eye(int(values.max()) + 1)[values]
    return float((ridge_cv(x, onehot, np.arange(len(values)), folds).argmax(1) == values).mean())


def main():
    from pipeline.dataset import open_stores
    from pipeline.teacher_forced import checkpoints_on, parser

    ap = parser(episodes=120, segments=0, segments_help="unused: every demonstration is observed to its decision")
    ap.add_argument("--frame", type=int, default=2, help="the evidence frame (segment) probed at steps 1 and 2")
    ap.add_argument("--by-part", action="store_true", help="also steps 1 and 2 per token and per bank, and the token "
                    "each bank's writer query weighs most: whether the writer attends where the variable is")
    args = ap.parse_args()
    info_of = {i["seed"]: i for st in open_stores([args.data]) for i in st.infos()}
    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        if model.dhem is None:
            print(f"{ck}: a model without memory; nothing to probe")
            continue
        rows = [features(model, e, info_of[e.seed], args.frame) for e in eps]
        values = np.array([info_of[e.seed]["value"] for e in eps])
        chance = 100 / len(np.unique(values))
        print(f"{ck} (step {step}): {len(eps)} demonstrations, evidence frame {args.frame}, chance {chance:.0f}%")
        for name, i in zip(STEPS, range(3)):
            x = np.stack([r[i] for r in rows])
            print(f"  {name} ({x.shape[1]} dims): {100 * probe(x, values):.0f}%", flush=True)
        if args.by_part:
            feat = np.stack([r[0] for r in rows]).reshape(len(rows), -1, model.cfg.memory.dim)  # step 1, (E, Lv, D)
            att = writer_attention(model, feat)
            part = by_part(rows, att, values)
            print("  per event-feature token: " + " ".join(f"{100 * a:.0f}%" for a in part["token"]))
            print("  per bank's candidate:    " + " ".join(f"{100 * a:.0f}%" for a in part["bank"]))
            print("  each bank's most-weighed token (mean weight): " + " ".join(
                f"{j} ({w:.2f})" for j, w in zip(part["top_token"], part["top_weight"])))


if __name__ == "__main__":
    main()
