"""Figures of a replay run (`dimwam analyze`; docs/design.md, "Evaluation";
paper Sec. IV "Cross-Bank Behavior Analysis").

From the rollout bags `dimwam replay` wrote (pipeline/policy.py lists their topics) and its results:
  events_<model>_<task>_<seed>.png  retained memory events over task progress, one row per bank: at every
                                    decision d (x), the timestamps of the valid retained events (y), marker
                                    area proportional to their mass (paper Fig. "cross_bank_timeline")
  pca_<model>_<task>_<seed>.png     PCA of the event tokens of the final /memory/tokens message, coloured by
                                    bank (paper Fig. "cross_bank_pca")
  success.png                       full-task success per task and model with the 95% Wilson interval

Design choices:
- One episode per figure, as in the paper, which warns that one episode shows no general trend. By default
  the first successful rollout (lowest seed) of each model and task, else its first rollout.
- Both axes of the events figure are in segments, the memory's own time base: the model writes the
  observation of segment i with timestamp i (dimwam/stream.py `observe`), so the diagonal y = x is the latest
  slot and merged events (mass > 1) sit at mass-weighted fractional times (eq:mass_merge). Each decision (x) sits
  at its segment, and the task's stage changes (vertical lines) and the memory evidence interval (shaded band)
  are converted from control steps to segments with the segment's length (the bag's `actions_per_segment`, J).
  A decision is not always one segment: with an action horizon (model.flow.execute_segments, the default recipe's
  E = 2) the policy decides every E segments; before session 26 the figure took the decision period for J, which
  drew the band and the stages at 1/E of their segment on those checkpoints' figures.
- PCA is plain SVD of the centred valid tokens (numpy; no sklearn dependency for two components).
- A model without memory (the LingBot-VA baseline) writes no /memory topics: its memory figures are skipped
  with a note, the success chart still includes it.

Shape key: T decisions, K banks, N slots per bank, D token dim, M valid events.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dimwam.observation import TMC_STRIDE
from pipeline.bag import (MEMORY_BANK_KINDS, MEMORY_TOKENS_TOPIC, STAGE_TOPIC, BagReader, decode_array, find_bags,
                          memory_bank_topic, parse_memory_bank_topic)
from pipeline.errors import DimwamError
from pipeline.evaluate import ROLLOUTS, handover_dir

FIGURES = "figures"
RESULTS = "results.json"  # pipeline/results.py
MAX_COLUMNS = 60  # decisions drawn in the events figure; more overplot into a solid wedge


@dataclass
class MemoryTrace:
    """What one rollout bag says about the memory, decision by decision."""

    meta: dict  # the bag's episode metadata (task, seed, model, success, evidence, ...)
    steps: np.ndarray  # (T,) control step of each decision
    time: np.ndarray  # (T, K, N) slot timestamps, in segments
    mass: np.ndarray  # (T, K, N) accumulated masses
    valid: np.ndarray  # (T, K, N) bool
    tokens: np.ndarray | None  # (K, N, D) the last /memory/tokens message
    stages: list[tuple[int, str]] = field(default_factory=list)  # (control step, stage name) changes

    @property
    def J(self) -> int:
        """Control steps per segment, the memory timestamps' unit: the bag's `actions_per_segment` (replays since
        session 26); for older bags frame_stride × the task's input-frame stride, which is what this project's
        policies observe at (pipeline/policy.py)."""
        if self.meta.get("actions_per_segment"):
            return int(self.meta["actions_per_segment"])
        stride = int(self.meta.get("env_config", {}).get("frame_stride", 1))
        return stride * TMC_STRIDE.get(self.meta.get("tmc"), 1)

    @property
    def decision_steps(self) -> int:
        """Control steps between two decisions, read off the bag's timestamps (E·J with an action horizon)."""
        return int(self.steps[1] - self.steps[0]) if len(self.steps) > 1 else self.J


def _step(t_ns: int, control_freq: float) -> int:
    return int(round((t_ns - 1) * control_freq / 1e9))  # inverse of pipeline.episode.stamp_ns


def read_trace(bag: Path) -> MemoryTrace | None:
    """The memory trace of a rollout bag, or None if it has no /memory topics (a model without memory)."""
    r = BagReader(bag)
    keys = {t: parse_memory_bank_topic(t) for t in r.topics}
    banks = sorted({m[0] for m in keys.values() if m})
    if not banks:
        return None
    freq = float(r.metadata.get("env_config", {}).get("control_freq", 20))
    series: dict[str, list[np.ndarray]] = {}
    stamps: list[int] = []
    tokens, stages = None, []
    for topic, t_ns, msg in r.messages([t for t, m in keys.items() if m] + [MEMORY_TOKENS_TOPIC, STAGE_TOPIC]):
        if topic == MEMORY_TOKENS_TOPIC:
            tokens = decode_array(msg)[0]  # (K, N, D); the last one is the end state (PolicyDriver.finish)
        elif topic == STAGE_TOPIC:
            stages.append((_step(t_ns, freq), msg.data))
        else:
            series.setdefault(topic, []).append(decode_array(msg)[0])
            if topic == memory_bank_topic(banks[0], "time"):
                stamps.append(t_ns)
    try:
        arrays = {kind: np.stack([np.stack(series[memory_bank_topic(k, kind)]) for k in banks], 1)  # (T, K, N)
                  for kind in MEMORY_BANK_KINDS}
    except (KeyError, ValueError):
        raise DimwamError(f"{bag}: the /memory/bank_<k> topics are incomplete or ragged; the bag is damaged, "
                          "rerun that rollout") from None
    return MemoryTrace(meta=r.metadata, steps=np.array([_step(t, freq) for t in stamps]), time=arrays["time"],
                       mass=arrays["mass"], valid=arrays["valid"] > 0.5, tokens=tokens, stages=stages)


def token_pca(tokens: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First two principal components of the valid event tokens (K, N, D) under mask (K, N).

    Returns (coords (M, 2), bank (M,), explained variance ratio (2,)); components beyond the tokens' rank are 0.
    """
    K, N, D = tokens.shape
    bank = np.repeat(np.arange(K), N).reshape(K, N)[valid]  # (M,)
    x = tokens[valid].astype(np.float64)  # (M, D)
    if len(x) < 2:
        raise ValueError(f"PCA needs at least 2 valid events, got {len(x)}")
    x = x - x.mean(0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)  # x = U S Vt; rows of Vt are the principal axes
    coords = np.zeros((len(x), 2))
    r = min(2, len(s))
    coords[:, :r] = x @ vt[:r].T  # (M, 2)
    var = s ** 2
    ratio = np.zeros(2)
    ratio[:r] = var[:r] / var.sum() if var.sum() > 0 else 0.0
    return coords, bank, ratio


# -- figures ----------------------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    """Write atomically: a half-written PNG never sits under the final name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    _plt().close(fig)
    os.replace(tmp, path)
    return path


def _label(meta: dict) -> str:
    return (f"{meta.get('model', '?')} · {meta.get('task', '?')} seed {meta.get('seed', '?')} · "
            f"{'success' if meta.get('success') else 'failure'}")


def plot_retained_events(trace: MemoryTrace, path: Path) -> Path:
    """One row per bank: timestamps of the valid retained events (y) at each decision (x), area ∝ mass."""
    plt = _plt()
    T, K, N = trace.time.shape
    J = trace.J
    fig, axes = plt.subplots(K, 1, figsize=(8, 1.4 + 1.25 * K), sharex=True, sharey=True, squeeze=False)
    colours = plt.get_cmap("tab10")
    scale = 40.0 / max(1.0, float(trace.mass[trace.valid].max()) if trace.valid.any() else 1.0)
    every = max(1, -(-T // MAX_COLUMNS))  # draw every `every`-th decision (and the last): dots stay apart
    rows = np.unique(np.r_[np.arange(0, T, every), T - 1])
    x = trace.steps / J  # each decision at its segment
    d = np.broadcast_to(x[rows][:, None], (len(rows), N))  # (T', N) segment of the decision of each drawn slot
    ev = trace.meta.get("evidence") or [None, None]
    for k, ax in enumerate(axes[:, 0]):
        v = trace.valid[rows, k]  # (T', N)
        ax.scatter(d[v], trace.time[rows, k][v], s=4 + scale * trace.mass[rows, k][v], color=colours(k % 10),
                   alpha=0.6, linewidths=0)
        ax.plot([0, x[-1]], [0, x[-1]], color="0.8", lw=0.6, zorder=0)  # y = x: the latest slot
        if ev[0] is not None and ev[1] is not None:
            ax.axhspan(ev[0] / J, ev[1] / J, color="gold", alpha=0.25, lw=0, zorder=0)
        for step, name in trace.stages:
            if name.startswith("end:"):
                continue
            ax.axvline(step / J, color="0.5", ls=":", lw=0.8)
            if k == 0:
                ax.text(step / J, 1.02, name, transform=ax.get_xaxis_transform(), fontsize=7, rotation=30,
                        ha="left", va="bottom")
        ax.text(0.005, 0.95, f"bank {k}", transform=ax.transAxes, fontsize=8, va="top", weight="bold")
        ax.tick_params(labelsize=7)
    axes[-1, 0].set_xlabel(f"decision, at its segment ({J} control steps each; a decision every "
                           f"{trace.decision_steps}) — task progress →")
    fig.supylabel("retained event timestamp (segment)", fontsize=9)
    note = " · shaded: memory evidence" if ev[0] is not None and ev[1] is not None else ""
    note += f" · 1 in {every} decisions shown" if every > 1 else ""
    fig.suptitle(f"Retained memory events over task progress\n{_label(trace.meta)} · area ∝ mass{note}", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_token_pca(trace: MemoryTrace, path: Path) -> Path:
    """PCA of the final event tokens, coloured by bank, area ∝ mass."""
    plt = _plt()
    valid, mass = trace.valid[-1], trace.mass[-1]  # (K, N): the state the final tokens belong to
    coords, bank, ratio = token_pca(trace.tokens, valid)
    m = mass[valid]  # (M,)
    colours = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for k in np.unique(bank):
        sel = bank == k
        ax.scatter(coords[sel, 0], coords[sel, 1], s=12 + 30 * m[sel] / max(1.0, m.max()), color=colours(k % 10),
                   alpha=0.75, label=f"bank {k}", linewidths=0)
    ax.set_xlabel(f"PC1 ({100 * ratio[0]:.0f}% var.)")
    ax.set_ylabel(f"PC2 ({100 * ratio[1]:.0f}% var.)")
    ax.legend(fontsize=7, ncol=2, frameon=False)
    ax.set_title(f"PCA of event tokens by bank ({len(bank)} valid events)\n{_label(trace.meta)}", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_success(rows: list[dict], path: Path) -> Path:
    """Grouped bars: full-task SR per task (groups) and model (bars), 95% Wilson interval as error bars."""
    plt = _plt()
    from pipeline.results import series

    models = list(dict.fromkeys(series(r) for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    by = {(series(r), r["task"]): r for r in rows}
    width = 0.8 / len(models)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 + 1.3 * len(tasks) * max(1, len(models)) ** 0.5), 3.6))
    for j, m in enumerate(models):
        xs, sr, lo, hi, ns = [], [], [], [], []
        for i, t in enumerate(tasks):
            r = by.get((m, t))
            if r is None:
                continue
            xs.append(i - 0.4 + width * (j + 0.5))
            sr.append(100 * r["sr"])
            lo.append(100 * (r["sr"] - r["sr_lo"]))
            hi.append(100 * (r["sr_hi"] - r["sr"]))
            ns.append(r["n"])
        ax.bar(xs, sr, width * 0.9, yerr=[lo, hi], capsize=3, label=m, error_kw={"lw": 0.8})
        for x, s, h, n in zip(xs, sr, hi, ns):
            ax.text(x, s + h + 1.5, f"n={n}", ha="center", va="bottom", fontsize=6)
    ax.set_xticks(range(len(tasks)), tasks, fontsize=8, rotation=15)
    ax.set_xlim(-0.6, len(tasks) - 0.4)
    ax.set_ylim(0, 110)
    ax.set_ylabel("full-task success (%)")
    ax.set_title("Full-task success per task and model\n(error bars: 95% Wilson interval)", fontsize=9)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return _save(fig, path)


# -- the run ----------------------------------------------------------------------------------------------

def _results_rows(run: Path) -> list[dict]:
    if (run / RESULTS).exists():
        return json.loads((run / RESULTS).read_text())["rows"]
    from pipeline.evaluate import outcome_rows, read_rollouts
    from pipeline.results import summarize

    rollouts = read_rollouts(run / ROLLOUTS)
    return summarize(outcome_rows(rollouts)) if rollouts else []


def rollout_bags(run: Path) -> list[Path]:
    """Every complete rollout bag of a replay dir (RUN/bags/<model>/<task>_<seed>/)."""
    root = run / "bags"
    return [b for d in sorted(root.iterdir()) if d.is_dir() for b in find_bags(d)] if root.is_dir() else []


def choose_rollouts(bags: list[Path]) -> list[Path]:
    """Per model and task: the successful rollout with the lowest seed, else the lowest seed."""
    groups: dict[tuple, list[tuple[int, bool, Path]]] = {}
    for b in bags:
        meta = BagReader(b).metadata
        groups.setdefault((meta.get("model", b.parent.name), meta.get("task"), meta.get("handover")), []).append(
            (int(meta.get("seed", 0)), bool(meta.get("success")), b))
    return [min(eps, key=lambda e: (not e[1], e[0]))[2] for _, eps in sorted(groups.items(), key=lambda g: str(g[0]))]


def analyze(run: Path, bags: list[Path] | None = None) -> tuple[list[Path], list[str]]:
    """Write RUN/figures/*.png; returns (paths written, notes about what was skipped)."""
    run = Path(run)
    if not run.is_dir():
        raise DimwamError(f"{run} does not exist; give the --out dir of `dimwam replay`")
    if not (run / RESULTS).exists() and not (run / ROLLOUTS).exists():
        raise DimwamError(f"{run} is not a replay dir (no {RESULTS} or {ROLLOUTS}); "
                          f"run `dimwam replay CKPT --task T -n N --out {run}` first")
    chosen = [Path(b) for b in bags] if bags else None
    if chosen is None:
        every = rollout_bags(run)
        if not every:
            raise DimwamError(f"no rollout bags under {run / 'bags'} (was replay run with --no-bags?); "
                              "rerun `dimwam replay` without --no-bags")
        chosen = choose_rollouts(every)
    out = run / FIGURES
    written, notes = [], []
    rows = _results_rows(run)
    if rows:
        written.append(plot_success(rows, out / "success.png"))
    else:
        notes.append(f"{run / ROLLOUTS} holds no rollouts yet: no success chart")
    no_memory: set[str] = set()
    for b in chosen:
        trace = read_trace(b)
        meta = trace.meta if trace is not None else BagReader(b).metadata
        model = str(meta.get("model", b.parent.name))
        if trace is None:
            if model not in no_memory:
                notes.append(f"model {model}: its bags have no /memory topics (a model without memory); "
                             "skipped its memory figures")
                no_memory.add(model)
            continue
        at = f"_{handover_dir(meta['handover'])}" if meta.get("handover") else ""
        stem = f"{model}{at}_{meta.get('task', 'task')}_{meta.get('seed', b.name)}"
        written.append(plot_retained_events(trace, out / f"events_{stem}.png"))
        n_valid = int(trace.valid[-1].sum())
        if trace.tokens is None:
            notes.append(f"{b}: no {MEMORY_TOKENS_TOPIC} message; skipped the PCA figure")
        elif n_valid < 2:
            notes.append(f"{b}: only {n_valid} valid event at the end; skipped the PCA figure")
        else:
            written.append(plot_token_pca(trace, out / f"pca_{stem}.png"))
    return written, notes
