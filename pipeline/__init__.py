"""The pipeline around the model: tasks and their scripted experts, bags and the zarr dataset, encoding,
training, closed-loop evaluation, audit, analysis and results tables. `stages/` is its command line.

Public names, imported on first use (the simulator and torch load only when needed):

    make_task, TASK_NAMES                  the memory tasks (tasks/)
    EpisodeStore                           the zarr episode dataset (store.py)
    collect, evaluate                      `dimwam collect` and `dimwam replay` as functions (collect.py, evaluate.py)
    train, load_model                      training and checkpoints (training.py)
    read_rollouts, summarize               rollout records and their success rates (evaluate.py, results.py)
    DimwamError                            the user-facing error (errors.py)
"""
from dimwam.exports import lazy_exports

_EXPORTS = {
    "make_task": "pipeline.tasks", "TASK_NAMES": "pipeline.tasks", "EpisodeStore": "pipeline.store",
    "collect": "pipeline.collect", "evaluate": "pipeline.evaluate", "train": "pipeline.training",
    "load_model": "pipeline.training", "read_rollouts": "pipeline.evaluate", "summarize": "pipeline.results",
    "DimwamError": "pipeline.errors",
}
__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports("pipeline", _EXPORTS)
