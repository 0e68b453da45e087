"""Arm backends of the ``arm_driver`` node, chosen by name (parameter ``backend``).

Built in: ``fake`` (:class:`pushpredict_ros.backends.fake.FakeBackend`). ``katana`` maps to
``pushpredict_ros.backends.katana:KatanaArmBackend``, an adapter of
:mod:`pushpredict_ros.katana.backend` to :class:`~pushpredict_ros.backends.base.ArmBackend`
(added by a later issue). A backend may also be named directly as ``package.module:Class``, and
:func:`register_backend` adds names at run time. Modules are imported only when chosen, so a
missing optional dependency of one backend never breaks another.
"""

from __future__ import annotations

import importlib
from typing import Any

from pushpredict_core.errors import ValidationError
from pushpredict_ros.backends.base import ArmBackend

BACKENDS: dict[str, str] = {
    "fake": "pushpredict_ros.backends.fake:FakeBackend",
    "katana": "pushpredict_ros.backends.katana:KatanaArmBackend",
}


def register_backend(name: str, target: str) -> None:
    """Make ``name`` select the class ``target`` (``package.module:Class``)."""
    if ":" not in target:
        raise ValidationError(
            f"backend '{name}': target must be 'package.module:Class', got '{target}'"
        )
    BACKENDS[name] = target


def backend_class(name: str) -> type[ArmBackend]:
    """The backend class called ``name`` (a registered name or ``package.module:Class``).

    Raises
    ------
    ValidationError
        If the name is unknown, its module cannot be imported, or it is not an ArmBackend.
    """
    target = BACKENDS.get(name, name if ":" in name else "")
    if not target:
        raise ValidationError(
            f"backend: unknown backend '{name}' (known: {', '.join(sorted(BACKENDS))}, "
            "or 'package.module:Class')"
        )
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValidationError(f"backend '{name}': cannot import {module_name} ({exc})") from exc
    cls: Any = getattr(module, cls_name, None)
    if not (isinstance(cls, type) and issubclass(cls, ArmBackend)):
        raise ValidationError(f"backend '{name}': {target} is not an ArmBackend subclass")
    return cls


def backend_settings(name: str) -> list[str]:
    """The names of the keyword settings of backend ``name``'s constructor."""
    import inspect

    params = inspect.signature(backend_class(name).__init__).parameters.values()
    return [p.name for p in params if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def make_backend(name: str, **settings: Any) -> ArmBackend:
    """Construct backend ``name`` with keyword settings.

    Raises
    ------
    ValidationError
        If the backend is unknown (:func:`backend_class`) or a setting is not one of its
        constructor's (:func:`backend_settings`), naming the unknown settings.
    """
    cls = backend_class(name)
    accepted = backend_settings(name)
    unknown = sorted(set(settings) - set(accepted))
    if unknown:
        raise ValidationError(
            f"backend '{name}': unknown setting(s) {unknown} (its settings: {', '.join(accepted)})"
        )
    return cls(**settings)
