"""``--help`` text from a typed config schema: every dotted key with its default and its one-line doc.

The recipe schema (:mod:`synthgen.generate.config`) and the trainers' schemas (``synthgen.trainers``) document each
key where they declare it, ``field(metadata={"help": ...})`` (:func:`documented` spells that shortly), and
print the same table from it::

    camera.width = 640    # image width (px)

Both also word their config mistakes here (:func:`did_you_mean`, :func:`config_error_message`), so a recipe
and a trainer name a bad key and suggest the closest one the same way.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError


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


def did_you_mean(key: str, known: list[str]) -> str:
    """`` (did you mean 'KEY'?)`` naming the key of ``known`` closest to the mistyped ``key``, or ``""``.

    The closest dotted key (difflib, cutoff 0.5); else a key with the same last part (``lr`` for
    ``optim.lr``); else the key closest to that last part (cutoff 0.6).

    Example: ``did_you_mean("render.sampels", ["render.samples", "seed"])  # " (did you mean 'render.samples'?)"``.
    """
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.5)
    leaf = key.rsplit(".", 1)[-1]
    if not close:
        close = [k for k in known if k.rsplit(".", 1)[-1] == leaf][:1]
    if not close:
        close = difflib.get_close_matches(leaf, known, n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def config_error_message(exc: OmegaConfBaseException, known: list[str]) -> str:
    """One line for an OmegaConf merge error: ``unknown key 'K' (did you mean ...)``, ``bad value for 'K': ...``
    or ``invalid 'K': ...``; ``known`` are the schema's dotted keys (:func:`config_keys`).

    Example: ``config_error_message(exc, config_keys(base))  # "unknown key 'train.lrr' (did you mean 'train.lr'?)"``.
    """
    key = str(exc.full_key or getattr(exc, "key", "") or "?")
    if isinstance(exc, ConfigKeyError) or "not in" in str(exc):
        return f"unknown key '{key}'{did_you_mean(key, known)}"
    detail = str(exc).splitlines()[0]
    if isinstance(exc, ValidationError):
        return f"bad value for '{key}': {detail}"
    return f"invalid '{key}': {detail}"
