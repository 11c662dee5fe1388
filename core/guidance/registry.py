"""Guidance sources by name: each a ``Guidance`` class with its own ``Config`` dataclass.

A source registers itself where it is defined (``@register("mesh")`` on its class), and
every module of this package is imported the first time a source is looked up, so a new
source is one new file here (and its Blender side one entry in ``scene/sources.py``).
A registered class builds itself from the plain data the scene layer reads
(``from_inputs(inputs, style, device)``), so the worker that runs a generation needs no
switch on the kind of source.
"""
from __future__ import annotations

import dataclasses
import importlib
import pkgutil

__all__ = ["register", "unregister", "source", "names", "build", "configure"]

_SOURCES: dict[str, type] = {}
_discovered = False


def register(name: str):
    """Class decorator: ``name`` -> the class (which must have a ``Config`` dataclass)."""
    def add(cls):
        if not dataclasses.is_dataclass(getattr(cls, "Config", None)):
            raise TypeError(f"guidance {cls.__name__} needs a Config dataclass to be registered")
        if _SOURCES.get(name, cls) is not cls:
            raise ValueError(f"a guidance named {name!r} is registered already ({_SOURCES[name].__name__})")
        _SOURCES[name] = cls
        return cls
    return add


def unregister(name: str) -> None:
    _SOURCES.pop(name, None)


def _discover() -> None:
    """Import every module of ``core.guidance``: each registers the sources it defines."""
    global _discovered
    if not _discovered:
        package = importlib.import_module(__package__)
        for info in pkgutil.iter_modules(package.__path__):
            importlib.import_module(f"{__package__}.{info.name}")
        _discovered = True


def names() -> tuple[str, ...]:
    _discover()
    return tuple(_SOURCES)


def source(name: str) -> type:
    """The guidance class registered as ``name``; ValueError names the known ones."""
    _discover()
    if name not in _SOURCES:
        raise ValueError(f"unknown guidance source {name!r}; known: {sorted(_SOURCES)}")
    return _SOURCES[name]


def build(name: str, inputs: dict, style: str, device: str = "cpu", progress=None):
    """A guidance of source ``name`` from plain ``inputs`` (arrays, strings), drawing in
    ``style`` on ``device`` (sources that render on the CPU ignore it); ``progress(phase,
    done, total)`` hears of its preparation where the source reports one."""
    return source(name).from_inputs(inputs, style=style, device=device, progress=progress)


def configure(config_type: type, config, settings: dict):
    """``config`` (default: ``config_type()``) with the fields in ``settings`` replaced: the
    keyword form of a guidance's constructor; an unknown name is a TypeError, as for any
    keyword."""
    base = config_type() if config is None else config
    if not isinstance(base, config_type):
        raise TypeError(f"config must be a {config_type.__name__}, got {type(base).__name__}")
    return dataclasses.replace(base, **settings) if settings else base
