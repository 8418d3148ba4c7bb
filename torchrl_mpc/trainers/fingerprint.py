"""Which checkpoint a run may resume: the settings that define it must be the ones it was written with."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["RESUME_REMEDY", "check_fingerprint"]


RESUME_REMEDY = "use a fresh run_dir or run_name, or the same settings"


def check_fingerprint(saved: Mapping, mine: Mapping, source, *,
                      retired: Mapping[str, Mapping[str, Any]] | None = None,
                      introduced: Mapping[str, Mapping[str, Any]] | None = None,
                      remedy: str = RESUME_REMEDY) -> None:
    """Raise ``ValueError`` unless the checkpoint's settings ``saved`` match this run's ``mine`` on every key of ``mine``.

    The error names each differing setting by its dotted path down to the leaf (``network.num_cells``, not the
    whole ``network`` section), with both values, then ``remedy``: what the user can do about it.

    ``retired`` names settings a later version removed, with the value that reproduces today's behaviour
    (``{"online": {"actor_delay_steps": 0}}``): a checkpoint written with that value loads as if the setting
    had never existed; written with another value it is refused with a message naming the setting.
    ``introduced`` names settings a later version added, with the value that behaves as before they existed
    (``{"mpc": {"deadline_s": None}}``): a checkpoint written without one resumes while this run keeps that value.

    Examples:
        >>> check_fingerprint({"online": {"utd": 8, "delay": 0}}, {"online": {"utd": 8}}, "ckpt",
        ...                   retired={"online": {"delay": 0}})
        >>> check_fingerprint({"online": {"utd": 8, "delay": 5}}, {"online": {"utd": 8}}, "ckpt",
        ...                   retired={"online": {"delay": 0}})
        Traceback (most recent call last):
        ...
        ValueError: ckpt was written with online.delay=5, a setting this version no longer has (it runs as delay=0): ...
        >>> check_fingerprint({"network": {"num_cells": [256, 256], "depth": 2}},
        ...                   {"network": {"num_cells": [32, 32], "depth": 2}}, "ckpt")
        Traceback (most recent call last):
        ...
        ValueError: checkpoint was written with network.num_cells=[256, 256], this run has network.num_cells=[32, 32] (ckpt): ...
    """
    saved = {key: dict(value) if isinstance(value, Mapping) else value for key, value in saved.items()}
    for group, settings in (retired or {}).items():
        section = saved.get(group)
        if not isinstance(section, dict):
            continue
        for name, value in settings.items():
            if name not in section:
                continue
            written = section.pop(name)
            if written != value:
                raise ValueError(
                    f"{source} was written with {group}.{name}={written}, a setting this version no longer has "
                    f"(it runs as {name}={value}): resume it with the version that wrote it, or start a fresh run_name")
    saved = _with_introduced(saved, mine, introduced or {})
    differ = [d for key in mine for d in _differences(key, saved.get(key, _MISSING), mine[key])]
    if differ:
        shown = "; ".join(f"{key}={_show(there)}, this run has {key}={_show(here)}" for key, there, here in differ[:4])
        more = f" and {len(differ) - 4} more" if len(differ) > 4 else ""
        raise ValueError(f"checkpoint was written with {shown}{more} ({source}): {remedy}")


class _Missing:
    def __repr__(self) -> str:
        return "<not set>"


_MISSING = _Missing()


def _show(value) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def _differences(key: str, saved, mine) -> list[tuple[str, Any, Any]]:
    """The leaves under ``key`` where ``saved`` and ``mine`` differ, as ``(dotted key, saved, mine)``."""
    if isinstance(saved, Mapping) and isinstance(mine, Mapping):
        return [d for name in sorted(set(saved) | set(mine), key=str)
                for d in _differences(f"{key}.{name}", saved.get(name, _MISSING), mine.get(name, _MISSING))]
    return [] if saved == mine else [(key, saved, mine)]


def _with_introduced(saved: Mapping, mine: Mapping, introduced: Mapping) -> dict:
    """``saved`` with each ``introduced`` setting it lacks filled in, where this run has the neutral value
    (nested mappings in ``introduced`` follow nested sections)."""
    out = dict(saved)
    for name, value in introduced.items():
        own = mine.get(name) if isinstance(mine, Mapping) else None
        if isinstance(value, Mapping):
            if isinstance(out.get(name), Mapping) and isinstance(own, Mapping):
                out[name] = _with_introduced(out[name], own, value)
        elif name not in out and own == value:
            out[name] = value
    return out
