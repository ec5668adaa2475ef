"""One rule for the settings presets of the MSIS stages: a preset by name, or the settings object
itself, with some fields replaced — bad names and bad fields are the stage's typed error."""

from __future__ import annotations

from dataclasses import replace


def preset_with(presets: dict, preset, overrides: dict, cls: type, error: type, what: str):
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
