"""The registry of pipeline stages: which module runs a stage, which params section it reads,
and how a notebook turns (params file, overrides, paths) into a validated config and a run.

Each stage notebook does only::

    cfg = load_stage_config("<stage>", params_path, overrides)
    result = run_stage("<stage>", cfg, **paths)

so the logic lives in tested modules and every notebook reads the same way.
"""
from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from typing import Any, Mapping

from stages.config import ConfigError, build, deep_merge, read_params


@dataclass(frozen=True)
class StageSpec:
    """``module`` exposes ``run(cfg, **paths)`` and the dataclass named ``config_class``.
    ``sections``: params sections merged in order (later ones override earlier ones); a
    ``{variant}`` placeholder is filled from the ``variant`` argument."""

    module: str
    config_class: str
    sections: tuple[str, ...]


STAGES: dict[str, StageSpec] = {
    "generate": StageSpec("stages.generate", "GenerateConfig", ("generate",)),
    "prepare_nuscenes": StageSpec("stages.prepare_nuscenes", "PrepareNuScenesConfig", ("prepare_nuscenes",)),
    "prepare_robotcar": StageSpec("stages.prepare_robotcar", "PrepareRobotCarConfig", ("prepare_robotcar",)),
    "prepare_carla_epe": StageSpec("stages.prepare_carla_epe", "PrepareCarlaEpeConfig", ("prepare_carla_epe",)),
    "baselines": StageSpec("stages.baselines", "BaselinesConfig", ("baselines",)),
    "train_day": StageSpec("stages.train", "TrainStageConfig", ("train_common", "train_day")),
    "pretrain_sie": StageSpec("stages.train", "TrainStageConfig", ("train_common", "pretrain_sie")),
    "train_denoiser": StageSpec("stages.train", "TrainStageConfig", ("train_common", "train_denoiser")),
    "train_night": StageSpec("stages.train", "TrainStageConfig", ("train_common", "train_night.{variant}")),
    "evaluate": StageSpec("stages.evaluate", "EvaluateConfig", ("evaluate",)),
    "report": StageSpec("stages.report", "ReportConfig", ("report",)),
}


def _section(params: Mapping[str, Any], dotted: str, params_path: str | os.PathLike) -> Mapping[str, Any]:
    node: Any = params
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{params_path}: section '{dotted}' not found (missing '{part}')")
        node = node[part]
    if node is None:
        return {}
    if not isinstance(node, Mapping):
        raise ConfigError(f"{params_path}: section '{dotted}' must be a mapping, got {node!r}")
    return node


def spec(stage: str) -> StageSpec:
    if stage not in STAGES:
        raise ConfigError(f"unknown stage {stage!r}; known stages: {sorted(STAGES)}")
    return STAGES[stage]


def load_stage_config(
    stage: str,
    params_path: str | os.PathLike = "params.yaml",
    overrides: Mapping[str, Any] | None = None,
    variant: str | None = None,
) -> Any:
    """Read the stage's params sections, apply ``overrides`` (papermill-injected mapping for
    this stage's merged section) and validate into the stage's config dataclass."""
    s = spec(stage)
    params = read_params(params_path)
    merged: dict = {}
    names = []
    for section in s.sections:
        if "{variant}" in section:
            if not variant:
                raise ConfigError(f"stage {stage!r} needs a variant (one of {sorted(params.get('train_night', {}))})")
            section = section.format(variant=variant)
        names.append(section)
        merged = deep_merge(merged, _section(params, section, params_path))
    merged = deep_merge(merged, overrides)
    cls = getattr(importlib.import_module(s.module), s.config_class)
    return build(cls, merged, "+".join(names))


def run_stage(stage: str, cfg: Any, **paths: Any) -> Any:
    """Run the stage's ``run(cfg, **paths)``."""
    module = importlib.import_module(spec(stage).module)
    return module.run(cfg, **paths)
