"""Node parameters as one typed, frozen config object per node.

A node's parameters are the fields of a frozen dataclass (a :class:`NodeConfig`): each field
has its default, a description, and whether it may change while the node runs::

    @dataclass(frozen=True)
    class RecorderConfig(NodeConfig):
        rate: float = setting(15.0, "Hz: episode sample rate")
        settle_timeout: float = setting(5.0, "s to wait ...", runtime=True)

        def check(self) -> RecorderConfig: ...   # ValidationError naming the field

:func:`declare_config` declares every field as a ROS parameter (fields that are not
``runtime`` are read-only, so ``ros2 param set`` refuses them with a reason instead of
accepting a change the node would ignore), reads the values into the config and checks it.
:func:`watch_config` checks every run-time change as a whole (``replace(config, ...).check()``)
before it is accepted, and hands the new config to the node.  :func:`unknown_overrides`
finds parameters given to a node that it does not have (a typo in a launch file).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import MISSING, Field, dataclass, field, fields, replace
from typing import Any, TypeVar

from pushpredict_core.errors import ValidationError

C = TypeVar("C", bound="NodeConfig")


def setting(default: Any, doc: str, *, runtime: bool = False, fixed: str = "") -> Any:
    """A config field: its default, its description, and whether it may change at run time.

    ``fixed`` says why a field that is not ``runtime`` is read at start-up only, or what to do
    instead (e.g. "load another model with the load_model service"); it ends the parameter's
    description, which ``ros2 param describe`` shows.
    """
    if isinstance(default, list):
        default = tuple(default)
    if runtime and fixed:
        raise TypeError("setting: a runtime field is not fixed")
    return field(default=default, metadata={"doc": doc, "runtime": runtime, "fixed": fixed})


@dataclass(frozen=True)
class NodeConfig:
    """Base of node configs: frozen, typed fields made with :func:`setting`."""

    def check(self: C) -> C:
        """Validate every field; raise :class:`ValidationError` naming the field. Returns ``self``."""
        return self

    @classmethod
    def runtime(cls) -> frozenset[str]:
        """Names of the fields that may change while the node runs."""
        return frozenset(f.name for f in fields(cls) if f.metadata.get("runtime", False))

    @classmethod
    def from_values(cls: type[C], values: dict[str, Any]) -> C:
        """A checked config from parameter values by name; unknown names are refused."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValidationError(f"unknown parameter(s) {unknown} (known: {sorted(known)})")
        typed = {name: _typed(known[name], value) for name, value in values.items()}
        return cls(**typed).check()


def _typed(f: Field[Any], value: Any) -> Any:
    """A parameter value as the field's type (ROS arrays arrive as lists or array.array)."""
    if isinstance(f.default, tuple) and not isinstance(value, str):
        return tuple(value)
    return value


def declare_config(node: Any, cls: type[C]) -> C:
    """Declare ``cls``'s fields as parameters of ``node`` and return their checked values."""
    from rcl_interfaces.msg import ParameterDescriptor

    values: dict[str, Any] = {}
    for f in fields(cls):
        if f.default is MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: a node setting needs a default")
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        runtime = bool(f.metadata.get("runtime", False))
        fixed = str(f.metadata.get("fixed", ""))
        note = "" if runtime else " (read at start-up" + (f": {fixed})" if fixed else ")")
        descriptor = ParameterDescriptor(
            description=str(f.metadata.get("doc", "")) + note, read_only=not runtime
        )
        values[f.name] = node.declare_parameter(f.name, default, descriptor).value
    try:
        return cls.from_values(values)
    except ValidationError as exc:
        raise ValidationError(f"parameter {exc}") from exc


def watch_config(node: Any, current: Callable[[], C], apply: Callable[[C], None]) -> None:
    """Accept a run-time parameter change only if the whole new config checks; then ``apply`` it.

    Parameters the config does not own (e.g. ``use_sim_time``) are left to rclpy.  Read-only
    fields are refused by rclpy itself (their descriptors say so), before this check runs.
    ``apply`` may refuse a checked change that the node cannot make (e.g. a setting its
    hardware backend does not have) by raising :class:`ValidationError` *before* it changes
    anything.  A refused change leaves the node with its old config; changes are checked and
    applied one at a time (a lock), so two concurrent changes never lose one another.
    """
    import threading

    from rcl_interfaces.msg import SetParametersResult

    lock = threading.Lock()

    def on_set(params: list[Any]) -> Any:
        with lock:
            cfg = current()
            names = {f.name: f for f in fields(cfg)}
            changes = {p.name: _typed(names[p.name], p.value) for p in params if p.name in names}
            if not changes:
                return SetParametersResult(successful=True)
            try:
                new = replace(cfg, **changes).check()
                apply(new)
            except (ValidationError, TypeError, ValueError) as exc:
                return SetParametersResult(successful=False, reason=f"parameter {exc}")
        node.get_logger().info(
            "parameters set at run time: " + ", ".join(f"{k}={v!r}" for k, v in sorted(changes.items()))
        )
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)


def unknown_overrides(node: Any) -> list[str]:
    """Names of the parameter values given to ``node`` (``--params-file``, ``-p``, the
    ``parameter_overrides`` argument) that it never declared, sorted."""
    # rclpy keeps the overrides in Node._parameter_overrides (no public accessor in jazzy).
    given: Iterable[str] = getattr(node, "_parameter_overrides", {}).keys()
    return sorted(name for name in given if not node.has_parameter(name))


def unknown_parameters_message(node: Any, unknown: list[str]) -> str:
    """One line naming the unknown parameters, with the closest known name of each."""
    import difflib

    known = sorted(node.list_parameters([], 0).names)
    parts = []
    for name in unknown:
        close = difflib.get_close_matches(name, known, n=1)
        parts.append(f"'{name}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
    return f"unknown parameter(s) {', '.join(parts)}; it has {', '.join(known)}"


# -- checks shared by the configs ------------------------------------------------------------
def check_number(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    """``value`` as a float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``), else a ValidationError."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and (value > lo if lo_open else value >= lo) and value <= hi:
        return float(value)
    left = "(" if lo_open else "["
    raise ValidationError(f"{name}: must be a number in {left}{lo:g}, {hi:g}], got {value!r}")


def check_count(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int in ``[lo, hi]``, else a ValidationError."""
    if isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi:
        return value
    raise ValidationError(f"{name}: must be a whole number in [{lo}, {hi}], got {value!r}")


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    """``value`` if it is one of ``choices``, else a ValidationError listing them."""
    options = tuple(choices)
    if value in options:
        return str(value)
    raise ValidationError(f"{name}: {value!r} unknown (expected one of {', '.join(map(repr, options))})")


def check_text(name: str, value: Any, *, max_len: int = 4096) -> str:
    """``value`` as a non-empty string of at most ``max_len`` characters, else a ValidationError."""
    if isinstance(value, str) and 0 < len(value) <= max_len:
        return value
    raise ValidationError(f"{name}: must be a non-empty text of at most {max_len} characters, got {value!r}")
