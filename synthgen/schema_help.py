"""``--help`` text from a typed config schema: every dotted key with its default and its one-line doc.

The recipe schema (:mod:`synthgen.config`) and the trainers' schemas (``synthgen.trainers``) document each
key where they declare it, ``field(metadata={"help": ...})`` (:func:`documented` spells that shortly), and
print the same table from it::

    camera.width = 640    # image width (px)
"""

from __future__ import annotations

import copy
import dataclasses

import yaml
from omegaconf import DictConfig, OmegaConf


def config_keys(node, prefix: str = "", leaves_only: bool = False) -> list[str]:
    """Every dotted key of a config node (sections and leaves, or only leaves), in schema order.

    Example: ``config_keys(OmegaConf.structured(MySchema), leaves_only=True)  # ['data.root', 'lr', ...]``.
    """
    keys = []
    for k in node.keys():
        full = f"{prefix}{k}"
        child = node._get_node(k)
        if isinstance(child, DictConfig):
            if not leaves_only:
                keys.append(full)
            keys.extend(config_keys(child, full + ".", leaves_only))
        else:
            keys.append(full)
    return keys


def documented(default, text: str):
    """A dataclass field with ``default`` and the one-line help ``text``; a list or dict default is copied
    for each instance.

    Example: ``width: int = documented(640, "image width (px)")``.
    """
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata={"help": text})
    return dataclasses.field(default=default, metadata={"help": text})


def field_help(schema) -> dict[str, str]:
    """Dotted key -> ``field(metadata={"help": ...})`` text of a dataclass schema (recursively).

    Example: ``field_help(Recipe)["camera.width"]  # 'image width (px)'``.
    """
    out = {}

    def walk(cls, prefix):
        if not dataclasses.is_dataclass(cls):
            return
        for f in dataclasses.fields(cls):
            if f.metadata.get("help"):
                out[prefix + f.name] = str(f.metadata["help"])
            typ = f.type if not isinstance(f.type, str) else None
            if typ is None and f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
                try:
                    typ = type(f.default_factory())  # type: ignore[misc]
                except Exception:  # noqa: BLE001
                    typ = None
            walk(typ, prefix + f.name + ".")

    walk(schema if isinstance(schema, type) else type(schema), "")
    return out


def format_default(node, key: str) -> str:
    """The value of ``key`` in config ``node`` as one line of flow YAML; ``??? (required)`` when it is missing.

    Example: ``format_default(OmegaConf.structured(Recipe), "lights.types")  # '[point]'``.
    """
    if OmegaConf.is_missing(node, key):
        return "??? (required)"
    value = OmegaConf.select(node, key)
    if isinstance(value, (DictConfig,)) or OmegaConf.is_config(value):
        value = OmegaConf.to_container(value)
    text = yaml.safe_dump(value, default_flow_style=True, width=1 << 20).strip()
    return text[:-4].strip() if text.endswith("...") else text


def key_rows(schema, node, keys: list[str], prefix: str = "") -> list[tuple[str, str, str]]:
    """``(prefix + key, default, help)`` of each dotted key of ``keys``: the value read from config ``node``,
    the help text from dataclass ``schema`` (empty when it has none).

    Example: ``key_rows(Train, OmegaConf.structured(Train), ["lr"])  # [('lr', '0.0005', 'learning rate')]``.
    """
    helps = field_help(schema)
    return [(prefix + key, format_default(node, key), helps.get(key, "")) for key in keys]


def key_table(rows: list[tuple[str, str, str]]) -> list[str]:
    """One line ``  KEY = DEFAULT    # HELP`` per row of :func:`key_rows`, the ``=`` signs aligned.

    Example: ``print("\\n".join(key_table(key_rows(Train, base, ["lr", "epochs"]))))``.
    """
    width = max((len(key) for key, _, _ in rows), default=0)
    return [f"  {key.ljust(width)} = {default}" + (f"    # {text}" if text else "") for key, default, text in rows]
