"""The shared behaviour of the core's frozen settings dataclasses: names, from_dict, to_dict.

A settings class is a ``@dataclass(frozen=True)`` that also derives from :class:`Settings`
and names itself in ``label`` (the prefix of its error messages, e.g. ``"LWPR"``). It owns
the meaning, defaults and checks of its fields (its own ``check``); this base owns only how
they are listed, built from a mapping that may hold no unknown key, and written back.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import Any, ClassVar, TypeVar

from pushpredict_core.errors import ValidationError

S = TypeVar("S", bound="Settings")


class Settings:
    """Mixin of frozen settings dataclasses (see the module docstring)."""

    #: the prefix of error messages: who these settings belong to
    label: ClassVar[str] = "settings"

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The setting names, in the order of the fields."""
        return tuple(f.name for f in fields(cls))  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls: type[S], values: Mapping[str, Any], *, base: S | None = None) -> S:
        """Settings from ``values`` by name, the others from ``base`` (default: the class defaults).

        Unknown names are refused with one line naming them and the allowed ones; the values
        are not checked here (the class's ``check`` does that).
        """
        unknown = sorted(set(values) - set(cls.names()))
        if unknown:
            raise ValidationError(f"{cls.label}: unknown setting(s) {unknown} (allowed: {list(cls.names())})")
        return replace(base, **values) if base is not None else cls(**values)  # type: ignore[type-var]

    def to_dict(self) -> dict[str, Any]:
        """The settings by name, values as stored."""
        return {name: getattr(self, name) for name in self.names()}
