"""The real cell's device types: each gripper model and camera type, registered by the name the config uses.

A driver registers itself where it is defined, with one decorator::

    @register_gripper("acme_pg50", stroke=0.050, label="Acme PG-50")
    class AcmeGripper(Gripper):
        def __init__(self, cfg: CellConfig, arm): ...

``gripper.model = "acme_pg50"`` in a config then validates, and :func:`make_gripper` checks ``gripper.max_width``
against the stroke and builds the driver. The built-in drivers' modules (:data:`DRIVERS`) are loaded when a name is first looked
up; a driver outside the package registers when its module is imported. Drivers import their SDK inside ``connect``
(or wherever they first need it), never at module level, so registering one needs no SDK.

This module imports no driver and no SDK.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable

from cell.errors import ConfigError


@dataclass(frozen=True)
class GripperType:
    """One ``gripper.model`` value: the driver that runs it and what the config is checked against."""

    model: str
    #: ``factory(cfg, arm)`` -> a :class:`cell.interfaces.Gripper` (a driver class, or a function).
    factory: Callable[[Any, Any], Any]
    #: Full opening of the fingers, m; ``gripper.max_width`` may not exceed it. None: no fixed stroke (the
    #: tool-IO gripper's opening is whatever ``gripper.max_width`` says).
    stroke: float | None
    #: The device's name in messages ("Robotiq 2F-85").
    label: str


@dataclass(frozen=True)
class CameraType:
    """One camera type: the driver that runs it."""

    name: str
    #: ``factory(cfg, **options)`` -> a :class:`cell.interfaces.Camera`.
    factory: Callable[..., Any]
    label: str


#: ``gripper.model`` -> its type, in registration order (the order messages list them in).
GRIPPERS: dict[str, GripperType] = {}
#: Camera type name -> its type.
CAMERAS: dict[str, CameraType] = {}
#: The camera of a real cell.
DEFAULT_CAMERA = "realsense"
#: ``gripper.model`` of the sim's gripper (no real driver).
SIM_GRIPPER = "sim"


def register_gripper(model: str, *, stroke: float | None, label: str):
    """Decorator: ``factory`` (a driver class or a function of ``(cfg, arm)``) runs ``gripper.model = model``."""
    if model == SIM_GRIPPER or not model or model != model.strip().lower():
        raise ValueError(f"gripper model name {model!r}: use a lower-case name other than {SIM_GRIPPER!r}")

    def register(factory):
        if model in GRIPPERS and GRIPPERS[model].factory is not factory:
            raise ValueError(f"gripper model {model!r} is registered already, by {GRIPPERS[model].factory!r}")
        GRIPPERS[model] = GripperType(model, factory, stroke, label)
        return factory

    return register


def register_camera(name: str, *, label: str):
    """Decorator: ``factory`` (a driver class or a function of ``(cfg, **options)``) is the camera ``name``."""

    def register(factory):
        if name in CAMERAS and CAMERAS[name].factory is not factory:
            raise ValueError(f"camera type {name!r} is registered already, by {CAMERAS[name].factory!r}")
        CAMERAS[name] = CameraType(name, factory, label)
        return factory

    return register


#: The built-in drivers' modules, in the order their device types are listed in messages. Each registers its
#: types on import and imports its SDK only when it connects. They are loaded by name the first time a name is
#: looked up (as an external planner is), so that the config schema can check ``gripper.model`` while this
#: module, on the ground floor, imports no backend (docs/architecture.md).
DRIVERS = ("cell.real.onrobot", "cell.real.robotiq", "cell.real.io_gripper", "cell.real.realsense")


def _builtins() -> None:
    for module in DRIVERS:
        importlib.import_module(module)


def gripper_models() -> tuple[str, ...]:
    """Every registered real gripper model, in registration order."""
    _builtins()
    return _in_driver_order(GRIPPERS)


def _in_driver_order(table: dict) -> tuple[str, ...]:
    """The names of ``table`` in :data:`DRIVERS` order (whichever module happened to be imported first), then
    those of drivers outside the package, in registration order."""
    def rank(item):
        i, (_, kind) = item
        module = getattr(kind.factory, "__module__", "")
        return (DRIVERS.index(module) if module in DRIVERS else len(DRIVERS), i)

    return tuple(name for _, (name, _) in sorted(enumerate(table.items()), key=rank))


def _names(names) -> str:
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def check_stroke(max_width: float, device: str, stroke: float) -> None:
    """``gripper.max_width`` must fit the device's stroke, or the planner would plan openings it cannot make."""
    if max_width > stroke + 1e-9:
        raise ConfigError(f"gripper.max_width {max_width:.3f} m is wider than the {device}'s {stroke:.3f} m "
                          f"stroke; set gripper.max_width <= {stroke:.3f}")


def make_gripper(cfg, arm):
    """The driver of ``cfg.gripper.model``, after checking ``gripper.max_width`` against its stroke. ``arm``: the
    connected-or-not arm driver (the tool-IO gripper drives the arm's outputs; the others ignore it)."""
    _builtins()
    model = cfg.gripper.model
    kind = GRIPPERS.get(model)
    if kind is None:
        raise ConfigError(f"gripper.model {model!r} has no real driver; choose {_names(_in_driver_order(GRIPPERS))} "
                          "for --backend real")
    if kind.stroke is not None:
        check_stroke(cfg.gripper.max_width, kind.label, kind.stroke)
    return kind.factory(cfg, arm)


def make_camera(cfg, name: str = DEFAULT_CAMERA, **options):
    """The camera driver registered as ``name`` (default: the RealSense), built from ``cfg``."""
    _builtins()
    kind = CAMERAS.get(name)
    if kind is None:
        raise ConfigError(f"camera type {name!r} has no driver; choose {_names(_in_driver_order(CAMERAS))}")
    return kind.factory(cfg, **options)
