"""Finding planner plugins: the entry-point group ``scand.planners``.

Every installed distribution may register planners there (``name = "module:Class"``); the
built-in ones live in the ``plugins`` package. Plugins are imported when listed or chosen.
A plugin that fails to import, or is not a planner class, is reported by name with its error
and does not stop the others from loading. Only registered names can be chosen: nothing
outside the installed entry points (a module path from the network, say) is ever imported.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from scand.cell import Cell
from scand.planning.interface import Planner, PlannerError

GROUP = "scand.planners"


@dataclass(frozen=True)
class PluginInfo:
    """One registered planner: its entry point and, once loaded, its class or its error."""

    name: str
    value: str
    distribution: str | None
    cls: type | None = None
    error: str | None = None

    @property
    def description(self) -> str:
        """The plugin's one-line description, or its error."""
        if self.cls is None:
            return f"BROKEN: {self.error}"
        return str(self.cls.description)


def _entry_points() -> dict[str, EntryPoint]:
    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=GROUP):
        found.setdefault(ep.name, ep)
    return found


def planner_type_error(obj: object) -> str | None:
    """Why ``obj`` is not a planner class (see :class:`Planner`), or None."""
    if not isinstance(obj, type):
        return f"registered object is a {type(obj).__name__}, not a class"
    missing = [a for a in ("step", "reset") if not callable(getattr(obj, a, None))]
    if missing:
        return f"class {obj.__name__} has no {' or '.join(missing)} method"
    if not isinstance(getattr(obj, "description", None), str):
        return f"class {obj.__name__} has no string 'description'"
    return None


def _load(name: str, ep: EntryPoint) -> PluginInfo:
    dist = ep.dist.name if ep.dist is not None else None
    try:
        obj = ep.load()
    except Exception as exc:  # any import-time failure of a plugin is that plugin's problem
        return PluginInfo(name, ep.value, dist, None, f"cannot import {ep.value}: "
                                                      f"{type(exc).__name__}: {exc}")
    problem = planner_type_error(obj)
    if problem is not None:
        return PluginInfo(name, ep.value, dist, None, problem)
    return PluginInfo(name, ep.value, dist, obj, None)


def discover() -> dict[str, PluginInfo]:
    """Every registered planner, loaded, sorted by name; broken ones carry their error."""
    return {name: _load(name, ep) for name, ep in sorted(_entry_points().items())}


def names() -> list[str]:
    """The names of the registered planners (without importing them)."""
    return sorted(_entry_points())


def load(name: str) -> type:
    """The planner class registered as ``name``; PlannerError names what went wrong."""
    eps = _entry_points()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise PlannerError(f"unknown planner {name!r} (installed: {known})")
    info = _load(name, eps[name])
    if info.cls is None:
        raise PlannerError(f"planner {name!r} is broken: {info.error}")
    return info.cls


def create(name: str, cell: Cell, options: Mapping[str, Any] | None = None) -> Planner:
    """An instance of planner ``name`` for ``cell`` with its ``options``."""
    cls = load(name)
    try:
        return cls(cell, dict(options or {}))
    except (TypeError, ValueError) as exc:
        raise PlannerError(f"planner {name!r}: {exc}") from exc
