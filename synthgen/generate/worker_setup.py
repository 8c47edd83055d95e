"""The render worker's setup message: what a Blender worker needs to render the frames of one split.

Built in the parent by :meth:`WorkerSetup.for_split`, sent as one JSON line (:meth:`WorkerSetup.to_message`)
and read back in the worker (:meth:`WorkerSetup.from_message`) with the recipe's schema. It carries only
the recipe sections the worker reads (as the schema's dataclasses, so attribute access reads as on a
recipe: ``setup.render.samples``) and the worker's own inputs; the protocol is described in
:mod:`synthgen.blender.worker`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import get_type_hints

from omegaconf import DictConfig, OmegaConf

from synthgen.generate.config import (BackgroundsConfig, CameraConfig, LightsConfig, MaterialsConfig, OutputConfig, RenderConfig,
                     SceneConfig)


@dataclass(frozen=True)
class WorkerSetup:
    """The setup of one Blender render worker (the same for every worker of a split).

    Recipe sections: ``camera`` (image size), ``render`` (Cycles settings; ``render.recycle_after`` is read by
    the parent's :class:`synthgen.generate.executor.WorkerProcess`), ``lights`` (light count, HDRI folder),
    ``materials`` (texture folder), ``backgrounds``, ``scene`` (kind, blend file, physics steps), ``output``
    (depth scale, visibility tolerance, JPEG quality) and ``seed``. Worker inputs: ``models_dir`` (the
    dataset's BOP ``models/``), ``threads`` (Cycles render threads), ``labels_dir`` (the dataset's
    ``labels/``; None: ``labels.enabled=false``) and ``builder_setup`` (the planner's ``blender_setup()``
    for the scene kind's Blender builder, :mod:`synthgen.blender.scene_builders`).

    Example: ``WorkerSetup.for_split(cfg, Path("out/models"), 2, None, {}).render.samples``.
    """

    camera: CameraConfig
    render: RenderConfig
    lights: LightsConfig
    materials: MaterialsConfig
    backgrounds: BackgroundsConfig
    scene: SceneConfig
    output: OutputConfig
    seed: int
    models_dir: str
    threads: int
    labels_dir: str | None
    builder_setup: dict

    @classmethod
    def for_split(cls, cfg: DictConfig, models_dir: Path, threads: int, labels_dir: Path | None,
                  builder_setup: dict) -> "WorkerSetup":
        """The setup of the workers rendering the resolved recipe ``cfg`` (of one split).

        Example: ``WorkerSetup.for_split(cfg, root / "models", 4, dataset_labels_dir(root), planner.blender_setup())``.
        """
        sections = {name: section(**OmegaConf.to_container(cfg[name], resolve=True))
                    for name, section in recipe_sections().items()}
        return cls(**sections, seed=int(cfg.seed), models_dir=str(models_dir), threads=int(threads),
                   labels_dir=None if labels_dir is None else str(labels_dir), builder_setup=builder_setup)

    def to_message(self) -> dict:
        """The setup as the JSON-ready ``setup`` message of the worker protocol.

        Example: ``json.dumps(setup.to_message())``.
        """
        return {"type": "setup", **dataclasses.asdict(self)}

    @classmethod
    def from_message(cls, message: dict) -> "WorkerSetup":
        """The setup of a ``setup`` message (:meth:`to_message`), its recipe sections typed by the schema.

        Example: ``WorkerSetup.from_message(json.loads(line)).backgrounds.kind``.
        """
        values = {key: value for key, value in message.items() if key != "type"}
        for name, section in recipe_sections().items():
            values[name] = section(**values[name])
        return cls(**values)

    def with_absolute_paths(self) -> "WorkerSetup":
        """The setup with ``models_dir`` and ``labels_dir`` made absolute (for workers in another folder).

        Example: ``setup.with_absolute_paths().models_dir``.
        """
        labels_dir = None if self.labels_dir is None else str(Path(self.labels_dir).resolve())
        return dataclasses.replace(self, models_dir=str(Path(self.models_dir).resolve()), labels_dir=labels_dir)


def recipe_sections() -> dict:
    """``{field name: schema dataclass}`` of the recipe sections a :class:`WorkerSetup` carries.

    Example: ``recipe_sections()["render"] is RenderConfig``.
    """
    hints = get_type_hints(WorkerSetup)
    return {f.name: hints[f.name] for f in dataclasses.fields(WorkerSetup) if dataclasses.is_dataclass(hints[f.name])}
