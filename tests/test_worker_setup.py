"""The worker's setup message: a typed round trip through JSON, carrying only what the worker reads."""

import ast
import json
from pathlib import Path

import synthgen
from synthgen.generate.config import RenderConfig, load_recipe
from synthgen.generate.worker_setup import WorkerSetup

# The worker and what it hands the setup to (as ``setup``, ``cfg`` or ``self.cfg``).
WORKER_SIDE = ["blender/worker.py", "blender/scene.py", "blender/scene_builders.py", "generate/frame_pipeline.py"]


def junkshop_setup() -> WorkerSetup:
    return WorkerSetup.for_split(load_recipe("junkshop"), Path("out/models"), 3, Path("out/labels"),
                                 {"layouts": [{"props": [], "lights": [], "world_strength": 0.5}]})


def setup_attributes_read(source: str) -> set[str]:
    """Attributes read on ``setup``, ``cfg`` or ``self.cfg`` in ``source``."""
    def is_setup(node) -> bool:
        return (isinstance(node, ast.Name) and node.id in ("setup", "cfg")) or \
            (isinstance(node, ast.Attribute) and node.attr == "cfg")
    return {node.attr for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.Attribute) and is_setup(node.value)}


def test_setup_survives_the_json_pipe_with_its_schema_types():
    setup = junkshop_setup()
    back = WorkerSetup.from_message(json.loads(json.dumps(setup.to_message())))
    assert back == setup
    assert isinstance(back.render, RenderConfig) and back.render.samples == load_recipe("junkshop").render.samples
    assert back.labels_dir == "out/labels" and back.threads == 3


def test_message_carries_no_key_the_worker_does_not_read():
    package = Path(synthgen.__file__).parent
    read = set().union(*(setup_attributes_read((package / name).read_text()) for name in WORKER_SIDE))
    message = junkshop_setup().to_message()
    assert message["type"] == "setup"
    assert set(message) - {"type"} <= read, set(message) - {"type"} - read
    assert "recipe" not in message and "labels" not in message and "splits" not in message


def test_absolute_paths_keep_no_labels_as_none():
    setup = WorkerSetup.for_split(load_recipe("linemod"), Path("models"), 1, None, {}).with_absolute_paths()
    assert Path(setup.models_dir).is_absolute() and setup.labels_dir is None
