"""Options of `dimwam train` → (preset, episodes, run info), with the checks that must fail fast (issue 5)."""
from __future__ import annotations

import json
from pathlib import Path

from pipeline.dataset import load_episodes, open_stores
from pipeline.errors import DimwamError
from pipeline.training import RunInfo


def prepare(dirs: list[Path], preset_name: str, memory: str | None, progress_head: bool, overrides=(),
            model: str = "wam"):
    """memory None keeps the preset's own memory; "none" is the LingBot-VA baseline (no memory, no progress);
    model "bc": the behaviour-cloning reference (no memory: memory must be None and progress_head True, i.e. not
    asked for); overrides: `PATH=VALUE` strings applied last (`dimwam.config.override`)."""
    from dataclasses import replace

    from dimwam.config import get_preset, override, with_memory, with_model

    preset = get_preset(preset_name)
    if model == "bc" and (memory is not None or not progress_head):
        raise DimwamError("--model bc has no memory and no progress head; leave out --memory and --no-progress-head")
    preset = with_model(preset, model)
    if memory is not None:
        preset = with_memory(preset, memory, progress_head and memory != "none")
    elif not progress_head and preset.model.memory is not None:
        preset = replace(preset, model=replace(preset.model, progress_head=False))
    preset = override(preset, overrides)
    stores = open_stores(dirs, need_latents=True)
    infos = [i for s in stores for i in s.infos()]
    tmcs = sorted({i["tmc"] for i in infos})
    if len(tmcs) > 1:
        raise DimwamError(f"the datasets mix task categories {tmcs}; M(1) and M(n) tasks use different frame "
                          "strides (paper Sec. IV), train them separately")
    preset = preset.for_task(tmcs[0])
    b = preset.model.backbone
    lat = stores[0].array("latent")
    want = (b.cameras, b.latent_channels, b.latent_size, b.latent_size)
    if tuple(lat.shape[1:]) != want:
        raise DimwamError(f"the latents are {tuple(lat.shape[1:])} but preset {preset_name!r} expects {want}; "
                          f"run `dimwam encode DIR --preset {preset_name} --force`")
    a = stores[0].attrs
    if list(a["cameras"]) != list(preset.data.cameras):  # names, not only the count the latent shape checks
        raise DimwamError(f"the data's cameras are {','.join(a['cameras'])}, preset {preset_name!r} expects "
                          f"{','.join(preset.data.cameras)}; collect with --cameras {','.join(preset.data.cameras)} "
                          f"or train with --set 'data.cameras={json.dumps(list(a['cameras']))}'")
    if int(a["frame_stride"]) != preset.data.frame_stride:
        raise DimwamError(f"the data has frame stride {a['frame_stride']}, preset {preset_name!r} expects "
                          f"{preset.data.frame_stride}; collect with --frame-stride {preset.data.frame_stride}")
    n = preset.data.stride(tmcs[0])
    episodes = load_episodes(stores, frame_subsample=lambda tmc: n)
    run = RunInfo(datasets=[str(s.path.resolve()) for s in stores], encoder_id=a.get("encoder_id"),
                  encoder_path=a.get("encoder_path"), tasks=sorted({i["task"] for i in infos}),
                  instructions={i["task"]: i["instruction"] for i in infos}, env_config=a["env_config"],
                  frame_subsample={tmcs[0]: n})
    return preset, episodes, run
