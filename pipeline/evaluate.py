"""Closed-loop evaluation of checkpoints on held-out seeds (`dimwam replay`;
docs/design.md, "Evaluation"; issue 6).

Rollouts run in the crash-isolated workers of collection (pipeline/workers.py), with the env configuration the
checkpoint was trained on (same cameras, frame stride and controller as collection). A policy from outside
dimwam (`--policy module:factory`, pipeline/external.py) runs through the same jobs, loop, bags and tables, in
the env its training data was collected in; only its driver differs. Each finished rollout is
appended to OUT/rollouts.jsonl at once, so an interrupted evaluation resumes where it stopped; the tables are
rebuilt from that file at the end.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

from pipeline.errors import DimwamError
from pipeline.lock import exclusive
from pipeline.seeds import is_eval_seed
from pipeline.workers import run_jobs

if TYPE_CHECKING:
    from pipeline.external import PolicySpec

ROLLOUTS = "rollouts.jsonl"
RECORD_KEYS = ("model", "task", "tmc", "seed", "success", "stages_done", "n_stages", "n_steps")  # outcome_rows reads


def read_rollouts(path: Path, repair: bool = False) -> list[dict]:
    """The records of a rollouts.jsonl (one JSON object per rollout). A last line cut short (the writer was killed
    mid-line) is dropped, and with `repair` cut from the file so that appends start on a line of their own; any
    other line that is not a JSON object is an error naming the file and line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DimwamError(f"cannot read {path} ({err.strerror}); give a replay output dir or its {ROLLOUTS}") from None
    lines = raw.split(b"\n")
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or not all(k in rec for k in RECORD_KEYS):
                raise ValueError
        except ValueError:
            if i == len(lines) - 1:  # no newline after it: an interrupted write
                if repair:
                    with open(path, "r+b") as f:
                        f.truncate(len(raw) - len(line))
                break
            raise DimwamError(f"{path}, line {i + 1}: not a rollout record (corrupt file); "
                              "delete that line to drop the rollout, then rerun") from None
        records.append(rec)
    else:
        if repair and raw and not raw.endswith(b"\n"):  # a whole record whose newline was not written
            with open(path, "ab") as f:
                f.write(b"\n")
    return records


@dataclass(frozen=True)
class ReplayJob:
    ckpt: str | None  # the checkpoint dir; None for an external policy
    model_name: str
    task: str
    seed: int
    bag_path: str | None
    steps_video: int | None
    steps_action: int | None
    skip_video: bool  # the actions see no imagined frame (`evaluate` resolves None per checkpoint)
    max_steps: int | None = None  # cap on control steps; None: the task's horizon
    encoder: str | None = None  # the encoder dir, when it moved since training (--encoder)
    noise_scale: float = 1.0  # sampling temperature of the initial noise (--noise-scale)
    action_history: bool = True  # the predictions see the executed actions (`evaluate` resolves None per checkpoint)
    binary_gripper: bool = True  # the gripper command executed as its sign, -1 or +1 (--binary-gripper)
    handover: str | None = None  # the expert drives up to this point (pipeline/handover.py); None: the whole task
    policy: str | None = None  # an external policy's "module:factory" (pipeline/external.py) instead of ckpt
    policy_path: str | None = None  # the dir its module is imported from (the command's working directory)
    env_config: dict | None = None  # the env of an external policy (a checkpoint brings its own)

    def sampling(self) -> dict:
        """How the policy was sampled, recorded with each rollout: rollouts of one model in one OUT must agree.
        An external policy samples itself; what must agree is the env it was evaluated in."""
        if self.policy is not None:
            return {"env_config": self.env_config}
        return {"steps_video": self.steps_video, "steps_action": self.steps_action, "skip_video": self.skip_video,
                "noise_scale": self.noise_scale, "action_history": self.action_history,
                "binary_gripper": self.binary_gripper}


def check_checkpoint(ckpt: Path, tasks: list[str], allow_other_task: bool, encoder: Path | None) -> dict:
    """Fail fast on a checkpoint that cannot be evaluated on `tasks`; returns its config."""
    from pipeline.training import read_checkpoint_config

    cfg = read_checkpoint_config(ckpt)
    trained = cfg["run"]["tasks"]
    other = [t for t in tasks if t not in trained]
    if other and not allow_other_task:
        raise DimwamError(f"{ckpt} was trained on {trained}, not {other}; pass --allow-other-task to evaluate anyway")
    enc = encoder or (Path(cfg["run"]["encoder_path"]) if cfg["run"].get("encoder_path") else None)
    if enc is None or not (Path(enc) / "weights.safetensors").exists():
        raise DimwamError(f"the encoder of {ckpt} ({enc}) is missing; pass --encoder PATH to the encoder it was "
                          "trained with")
    return cfg


def check_max_steps(max_steps: int | None) -> None:
    if max_steps is not None and max_steps < 1:
        raise DimwamError(f"--max-steps must be >= 1, got {max_steps}")


def check_seeds(cfg: dict, seeds: list[int]) -> None:
    """Refuse any evaluation seed that is a training seed (by range, and against the training datasets)."""
    bad = [s for s in seeds if not is_eval_seed(s)]
    if bad:
        raise DimwamError(f"seeds {bad[:5]} lie in the demonstration range; evaluation seeds start at 1,000,000")
    from pipeline.store import EpisodeStore

    for d in cfg["run"]["datasets"]:
        if Path(d).exists():
            used = set(EpisodeStore.open(d).seeds().tolist()) & set(seeds)
            if used:
                raise DimwamError(f"seeds {sorted(used)[:5]} were used for training in {d}; pick other --seed")


def replay_one(job: ReplayJob, cache: dict):
    """Worker handler: one closed-loop rollout of a checkpoint or an external policy."""
    from pipeline.episode import run_episode

    env, policy = (external_driver if job.policy is not None else checkpoint_driver)(job, cache)
    driver = policy
    if job.handover is not None:
        from pipeline.handover import Handover, HandoverDriver

        driver = HandoverDriver(policy, Handover.parse(job.handover))
    source = {"checkpoint": job.ckpt} if job.policy is None else {"checkpoint": None, "policy": job.policy}
    rec = run_episode(env, job.seed, driver, bag_path=job.bag_path, max_steps=job.max_steps, stop_on_success=True,
                      bag_meta={"model": job.model_name, **source, "handover": job.handover,
                                "actions_per_segment": getattr(policy, "J", None)})  # the memory's time unit
    info = dict(rec.info, model=job.model_name, **source, bag=Path(rec.bag).name if rec.bag else None,
                compute_s_per_decision=sum(policy.compute_s) / max(1, len(policy.compute_s)),
                decisions=policy.decisions, actions_per_decision=policy.per_decision, **job.sampling())
    if job.handover is not None:
        info.update(handover=job.handover, handover_step=driver.handover_step)
    return info


def external_driver(job: ReplayJob, cache: dict):
    """(env, driver) for an external policy: the env from the job, the factory imported in this process."""
    from pipeline.external import ExternalDriver, PolicySpec
    from pipeline.tasks import make_task
    from pipeline.tasks.base import EnvConfig

    key = (job.task, json.dumps(job.env_config, sort_keys=True))
    if cache.get("env_key") != key:
        cache.update(env_key=key, env=make_task(job.task, EnvConfig.from_dict(job.env_config)))
    return cache["env"], ExternalDriver(PolicySpec(job.policy, job.policy_path), job.max_steps, job.handover)


def checkpoint_driver(job: ReplayJob, cache: dict):
    """(env, driver) for a checkpoint: the model, its encoder and the env it was trained with, cached."""
    from pipeline.artifacts import load_encoder
    from pipeline.policy import PolicyDriver
    from pipeline.tasks import make_task
    from pipeline.tasks.base import EnvConfig
    from pipeline.training import load_model

    if cache.get("ckpt") != job.ckpt:
        model, preset, run, _ = load_model(Path(job.ckpt))
        cache.update(ckpt=job.ckpt, model=model, run=run, encoder=load_encoder(Path(job.encoder or run.encoder_path)),
                     envs={})
    run = cache["run"]
    if job.task not in cache["envs"]:
        cache["envs"] = {job.task: make_task(job.task, EnvConfig.from_dict(run.env_config))}
    env = cache["envs"][job.task]
    torch_threads()
    return env, PolicyDriver(cache["model"], cache["encoder"], env.instruction, job.steps_video, job.steps_action,
                             job.skip_video, seed=job.seed, noise_scale=job.noise_scale,
                             action_history=job.action_history, binary_gripper=job.binary_gripper)


def rollout_key(rec: dict) -> tuple:
    """What names one rollout in a run: model, task, seed, and the handover point (None: the whole task), so that
    a handover rollout and a full one of the same seed are two rollouts, tabulated apart."""
    return rec["model"], rec["task"], rec["seed"], rec.get("handover")


def torch_threads():
    import torch

    torch.set_num_threads(1)  # one core per worker process


def evaluate(ckpts: list[Path], names: list[str], tasks: list[str], seeds: list[int], out: Path, workers: int = 2,
             steps_video=None, steps_action=None, skip_video=None, write_bags=True,
             on_rollout: Callable[[dict], None] | None = None, max_steps: int | None = None,
             encoder: Path | None = None, noise_scale: float = 1.0, action_history: bool | None = None,
             binary_gripper: bool = True, handover: str | None = None,
             on_plan: Callable[[int], None] | None = None, policies: Sequence[tuple["PolicySpec", str]] = (),
             policy_env: dict | None = None) -> list[dict]:
    """Every (checkpoint, task, seed) not already in OUT/rollouts.jsonl; returns all outcomes.
    `policies`: external policies (pipeline/external.py) and their model names, evaluated beside the
    checkpoints in the env `policy_env` (`pipeline.external.env_config_for`); the sampling options are the
    checkpoints' only.
    `on_plan(n)` runs once with the number of rollouts still to run, `on_rollout(info)` after each.
    `max_steps` caps each rollout (default: the task's horizon); `encoder` overrides the checkpoints' own;
    `action_history` False hides the executed actions from the predictions (`WorldActionModel.stream`);
    `handover` ("decision", "stage:N") has the task's expert drive up to that point (pipeline/handover.py)."""
    from pipeline.bag import bag_name, remove_stale_bag  # lazy: `dimwam results` needs no ROS tooling

    check_max_steps(max_steps)
    out.mkdir(parents=True, exist_ok=True)
    with exclusive(out):
        log = out / ROLLOUTS
        done = read_rollouts(log, repair=True) if log.exists() else []
        have = {rollout_key(o) for o in done}
        models = []  # (name, the job of every task and seed but those two)
        for ckpt, name in zip(ckpts, names):
            sv, ah = model_defaults(ckpt, skip_video, action_history)
            models.append((name, ReplayJob(str(ckpt.resolve()), name, "", 0, None, steps_video, steps_action, sv,
                                           max_steps, str(Path(encoder).resolve()) if encoder else None, noise_scale,
                                           ah, binary_gripper, handover)))
        for spec, name in policies:
            models.append((name, ReplayJob(None, name, "", 0, None, None, None, False, max_steps, handover=handover,
                                           policy=spec.spec, policy_path=spec.path, env_config=policy_env)))
        jobs = []
        for name, model in models:
            for task in tasks:
                job = replace(model, task=task)
                check_same_run(done, job, out)
                for seed in seeds:
                    if (name, task, seed, handover) in have:
                        continue
                    bags = out / "bags" / name if handover is None else out / "bags" / f"{name}@{handover_dir(handover)}"
                    bag = bags / bag_name(task, seed) if write_bags else None
                    if bag is not None:
                        bag.parent.mkdir(parents=True, exist_ok=True)
                        remove_stale_bag(bag)
                    jobs.append(((name, task, seed), replace(job, seed=seed, bag_path=str(bag) if bag else None)))
        if on_plan is not None:
            on_plan(len(jobs))
        with open(log, "a") as f:
            for _, info in run_jobs("pipeline.evaluate:replay_one", jobs, workers=workers):
                f.write(json.dumps(info) + "\n")
                f.flush()
                done.append(info)
                if on_rollout is not None:
                    on_rollout(info)
    return done


def handover_dir(point: str) -> str:
    """The bag dir suffix of a handover run: OUT/bags/<model>@handover-decision/, ...@handover-stage2/."""
    return "handover-" + point.replace(":", "")


def source_label(src: Path) -> str:
    """A run's name in a --by-source table: its dir's name (for a rollouts.jsonl file, its stem unless that is
    the default name, then the dir holding it)."""
    src = Path(src)
    if src.is_dir():
        return src.name
    return src.parent.name if src.name == ROLLOUTS else src.stem


def _same_rollout(a: dict, b: dict) -> bool:
    """Two records of one (model, task, seed) are the same rollout: same checkpoint (or policy) and outcome."""
    return all(a.get(k) == b.get(k) for k in ("checkpoint", "policy", "success", "stages_done"))


def merge_runs(sources: list[Path], out: Path, by_source: bool = False, tasks: list[str] | None = None,
               handover: str | None = None, filter_handover: bool = False, pool: bool = False) -> list[dict]:
    """The rollouts of several replay runs (output dirs or their rollouts.jsonl) as one run in `out`:
    OUT/rollouts.jsonl, then the tables (`pipeline.results.write_results`). Runs of different tasks, seeds or
    machines merge into one suite table; a rollout (model, task, seed) in two sources must be the same record
    (same checkpoint and outcome), else a model name would mean two things in one table. Returns the records.

    by_source: each model is named after its run ("dimwam@RUN", `source_label`), so that runs of the same models
    trained again (another training seed or dataset) sit side by side instead of being refused. tasks: keep only
    these tasks' rollouts; filter_handover: only those whose handover point is `handover` (None: full-task). An OUT that already holds rollouts is rewritten only if every one of them is among the
    merged records (a rerun of the same merge, or OUT named among the sources), so nothing in it is lost.
    pool: the tables also pool each model's runs (models named MODEL@RUN, by by_source now or by an earlier
    merge; `pipeline.results.pool_runs`)."""
    from pipeline.results import run_model, split_run, write_results

    paths = [Path(src) / ROLLOUTS if Path(src).is_dir() else Path(src) for src in sources]
    target = Path(out) / ROLLOUTS
    labels = [source_label(src) for src in sources]
    if by_source and len(set(labels)) < len(labels):
        raise DimwamError(f"--by-source names models after their sources' names, and two are alike ({', '.join(labels)}); "
                          "give runs with distinct names")
    merged: dict[tuple, tuple[dict, Path]] = {}
    for src, path, label in zip(sources, paths, labels):
        if not path.exists():
            raise DimwamError(f"{src}: no {ROLLOUTS} there; give replay output dirs (the --out of `dimwam replay`) "
                              f"or their {ROLLOUTS} files")
        for rec in read_rollouts(path):
            if (tasks and rec["task"] not in tasks) or (filter_handover and rec.get("handover") != handover):
                continue
            if by_source:
                rec = {**rec, "model": run_model(rec["model"], label)}
            key = rollout_key(rec)
            if key in merged:
                old, where = merged[key]
                if not _same_rollout(old, rec):
                    raise DimwamError(f"{key[0]} on {key[1]} seed {key[2]} is in both {where} and {path} with another "
                                      "checkpoint or outcome; merge runs whose model names mean one checkpoint per task, "
                                      "or name models after their runs with --by-source")
                continue
            merged[key] = (rec, path)
    if not merged:
        what = f" of {', '.join(tasks)}" if tasks else ""
        what += f" with handover {handover or 'none'}" if filter_handover else ""
        raise DimwamError(f"no rollouts{what} in {', '.join(map(str, sources))}; run `dimwam replay` first")
    records = [rec for rec, _ in merged.values()]
    if pool and all(split_run(rec["model"])[1] is None for rec in records):
        raise DimwamError("--pool pools the runs of a model, named MODEL@RUN, and these rollouts name none; give "
                          "--by-source too (each source one run), or sources merged with it")
    if target.exists():  # rewriting OUT must not lose a rollout: each of its records must be among the merged
        kept = [r for r in read_rollouts(target) if rollout_key(r) not in merged
                or not _same_rollout(merged[rollout_key(r)][0], r)]
        if kept:
            r = kept[0]
            raise DimwamError(f"{out} holds {len(kept)} rollout(s) that this merge does not (e.g. {r['model']} on "
                              f"{r['task']} seed {r['seed']}), which it would replace; name it among the sources to "
                              "extend it, or choose another --out")
    with exclusive(out):
        tmp = target.with_name(ROLLOUTS + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
        tmp.replace(target)
        write_results(target.parent, outcome_rows(records), pool=pool)
    return records


def model_defaults(ckpt: Path, skip_video: bool | None, action_history: bool | None) -> tuple[bool, bool]:
    """(skip_video, action_history) for a checkpoint: as given, or where None what its training implies
    (`StreamingPolicy.predict` and `WorldActionModel.stream`): skip the imagined frame when the actions never saw
    one (skip_video_prob = 1), no action history when it was always hidden (action_history_dropout = 1)."""
    from dimwam.config import ObjectiveConfig, config_from_dict
    from pipeline.training import read_checkpoint_config

    # fields missing from an older checkpoint take their defaults, as when the model itself is loaded
    obj = config_from_dict(ObjectiveConfig, read_checkpoint_config(ckpt)["preset"]["model"]["objective"])
    return (obj.actions_skip_video if skip_video is None else skip_video,
            obj.actions_see_history if action_history is None else action_history)


def check_same_run(done: list[dict], job: ReplayJob, out: Path) -> None:
    """Refuse to mix, under one model name and task in OUT, rollouts of another checkpoint or sampling setting
    (resuming would silently keep the old ones). Settings missing from older logs count as the defaults."""
    # binary_gripper came later: rollouts logged before it executed the gripper command as predicted
    defaults = {**ReplayJob("", "", "", 0, None, None, None, False).sampling(), "binary_gripper": False}
    for o in done:
        if o["model"] != job.model_name or o["task"] != job.task or o.get("handover") != job.handover:
            continue
        if (o.get("checkpoint"), o.get("policy")) != (job.ckpt, job.policy):
            was = f"policy {o['policy']}" if o.get("policy") else f"checkpoint {o.get('checkpoint')}"
            raise DimwamError(f"{out} already holds {job.task} rollouts of model {job.model_name!r} from another "
                              f"checkpoint or policy ({was}); use another --out, rename the checkpoint dir or give "
                              "--name")
        for key, value in job.sampling().items():
            if o.get(key, defaults.get(key)) != value:
                raise DimwamError(f"{out} already holds {job.task} rollouts of {job.model_name!r} with {key} = "
                                  f"{o.get(key, defaults.get(key))}, not {value}; use another --out for another "
                                  "setting")


def outcome_rows(outcomes: list[dict]) -> list[dict]:
    """Raw rollouts in the shape `pipeline.results.summarize` reads."""
    return [{"model": o["model"], "task": o["task"], "tmc": o["tmc"], "seed": o["seed"], "success": o["success"],
             "stages_done": o["stages_done"], "n_stages": o["n_stages"], "choice": o.get("choice"),
             "value": o.get("value"), "n_choices": o.get("n_choices", 0), "n_steps": o["n_steps"],
             "bag": o.get("bag"), "stage_names": o.get("stage_names"), "handover": o.get("handover"),
             "handover_step": o.get("handover_step")} for o in outcomes]
