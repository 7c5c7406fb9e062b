import sys, numpy as np, torch
from teacher_forced import checkpoints_on, decisions
ck = sys.argv[1]; data = sys.argv[2] if len(sys.argv) > 2 else "../data/pbb"
for name, model, step, eps in checkpoints_on(data, [ck], 12):
    J = model.cfg.backbone.actions_per_segment
    P, T = {}, {}
    for ei, e in enumerate(eps):
        for k, _, a in decisions(model, e, 10):
            last = e.actions[k * J - 1, :7].numpy() if k else np.zeros(7, dtype=np.float32)
            P.setdefault(k, []).append(a[0].numpy()[-1, :7] - last)
            T.setdefault(k, []).append(e.actions[(k + 1) * J - 1, :7].numpy() - last)
    out = []
    for k in P:
        p, t = np.array(P[k]), np.array(T[k])
        p, t = p - p.mean(0), t - t.mean(0)  # the mat-specific part of the motion
        out.append(f"k{k}:{np.mean([(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-9) for a, b in zip(p, t)]):.2f}")
    print(name, step, " ".join(out))
