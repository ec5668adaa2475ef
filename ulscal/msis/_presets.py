"""One rule for the settings presets of the MSIS stages: a preset by name, or the settings object
itself, with some fields replaced — bad names and bad fields are the stage's typed error."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_P = TypeVar("_P", bound="DataclassInstance")


def preset_with(presets: Mapping[str, _P], preset: _P | str, overrides: dict[str, Any], cls: type[_P],
                error: type[Exception], what: str) -> _P:
    """``presets[preset]`` (or ``preset`` itself when it is a ``cls``) with ``overrides`` replaced.

    Raises
    ------
    error
        No preset of that name (the message lists them), or an override that is not a field.
    """
    if isinstance(preset, cls):
        base = preset
    else:
        base = presets.get(str(preset))
        if base is None:
            raise error(f"no {what} preset {preset!r}: choose one of {', '.join(presets)}")
    try:
        return replace(base, **overrides) if overrides else base
    except TypeError as e:
        raise error(str(e)) from None
