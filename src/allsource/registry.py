"""Sensor-type registry. Every type is found through the `allsource.sensors`
entry point, each entry naming a SensorPlugin subclass: the built-in types
through allsource's own (pyproject.toml), a third-party type through its
package's. The class carries everything of its type: the factors, and where
it has them its simulator model, rig-template entry and bag mapping."""

from __future__ import annotations

import importlib
import logging
from importlib.metadata import entry_points
from typing import Callable

from .api import RosMapping, SensorPlugin

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "allsource.sensors"
_OWN_DISTRIBUTION = "allsource"


def _load(target: str) -> type[SensorPlugin]:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _is_own(ep) -> bool:
    return ep.dist is not None and ep.dist.name == _OWN_DISTRIBUTION


class SensorRegistry:
    """`discover`: the types of the entry points; False: none, register() them."""

    def __init__(self, discover: bool = True):
        self._targets: dict[str, str] = {}   # type name -> "module:Class", imported when asked for
        self._classes: dict[str, type[SensorPlugin]] = {}
        if discover:
            found = entry_points(group=ENTRY_POINT_GROUP)
            if not found:
                raise RuntimeError(f"no sensor types: nothing is registered under the {ENTRY_POINT_GROUP!r} "
                                   "entry points, so allsource runs from a tree that was never installed "
                                   "(run `pip install -e .` in it)")
            # allsource's own first: a plugin of the same name replaces the built-in type
            for ep in sorted(found, key=lambda ep: not _is_own(ep)):
                if ep.name in self._targets:
                    log.warning("sensor plugin %r from %s shadows an existing type", ep.name, ep.value)
                self._targets[ep.name] = ep.value

    def register(self, cls: type[SensorPlugin]) -> type[SensorPlugin]:
        """Register a plugin class at run time (usable as a decorator)."""
        if not (isinstance(cls, type) and issubclass(cls, SensorPlugin)):
            raise TypeError(f"{cls!r} is not a SensorPlugin subclass")
        self._classes[cls.type_name] = cls
        self._targets.setdefault(cls.type_name, f"{cls.__module__}:{cls.__name__}")
        return cls

    def names(self) -> list[str]:
        return sorted(self._targets)

    def get(self, type_name: str) -> type[SensorPlugin]:
        if type_name not in self._classes:
            target = self._targets[type_name]  # KeyError for unknown types
            cls = _load(target)
            if not (isinstance(cls, type) and issubclass(cls, SensorPlugin)):
                raise TypeError(f"entry point {type_name!r} -> {target} is not a SensorPlugin")
            self._classes[type_name] = cls
        return self._classes[type_name]

    def _known(self, type_name: str) -> type[SensorPlugin]:
        try:
            return self.get(type_name)
        except KeyError:
            raise ValueError(f"unknown sensor type {type_name!r} (known: {', '.join(self.names())})") from None

    def simulator(self, type_name: str) -> Callable[..., list]:
        """The type's simulator model (SensorPlugin.simulate)."""
        model = self._known(type_name).simulate
        if model is None:
            raise ValueError(f"sensor type {type_name!r} has no simulator model")
        return model

    def template_rate(self, type_name: str) -> float:
        """The type's typical rate for the rig template (SensorPlugin.template_rate_hz)."""
        rate = self._known(type_name).template_rate_hz
        if rate is None:
            raise ValueError(f"sensor type {type_name!r} has no rig-template entry")
        return rate

    def ros(self, type_name: str) -> RosMapping:
        """How ROS messages feed the type (SensorPlugin.ros)."""
        mapping = self._known(type_name).ros
        if mapping is None:
            raise ValueError(f"sensor type {type_name!r} has no bag mapping (it cannot be read from a bag)")
        return mapping

    def ros_types(self) -> dict[str, RosMapping]:
        """Every type that has a bag mapping, by name."""
        out = {}
        for t in self.names():
            mapping = self.get(t).ros
            if mapping is not None:
                out[t] = mapping
        return out


_DEFAULT: SensorRegistry | None = None


def default_registry() -> SensorRegistry:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = SensorRegistry()
    return _DEFAULT
