"""``facestim build``: the stages of :data:`pipeline.stages.STAGES` in order over a project.

The one orchestration loop (the CLI's build and demo commands call it). Each stage skips the
layers whose inputs and config are unchanged, so a second build over the same scans writes
nothing; ``force`` rebuilds everything. A stage that fails stops the build with its one-line
error; layers written by earlier stages stay valid, and the failing stage changed nothing.
"""

from __future__ import annotations

from typing import Callable

from pipeline.project import Project
from pipeline.stages import STAGES, StageReport


def build(project: Project, configs: dict | None = None, force: bool = False,
          progress: Callable[[str, str], None] | None = None, until: str | None = None) -> list[StageReport]:
    """Run every stage (through ``until``, a stage name); returns their reports in order.

    configs : stage name -> that stage's Config (missing: the defaults).
    progress : ``progress(stage, item)`` after each subject (or the model) a stage handles.
    """
    configs = configs or {}
    names = [stage.NAME for stage in STAGES]
    if until is not None and until not in names:
        raise ValueError(f"unknown stage {until!r} (stages: {', '.join(names)})")
    reports = []
    for stage in STAGES:
        config = configs.get(stage.NAME, stage.Config())
        tick = (lambda name: lambda item: progress(name, item))(stage.NAME) if progress else None
        reports.append(stage.run(project, config, force=force, progress=tick))
        if stage.NAME == until:
            break
    return reports
