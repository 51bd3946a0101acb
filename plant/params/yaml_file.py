"""Read one YAML file and report what goes wrong with the file named: the one home of the
read-and-parse step behind every YAML loader of the project (parameters, sensors, preview,
daemon config, fault schedules, campaign and trade-off specs).

Each caller keeps its own error type (``ParamsError``, ``ConfigError``, ...) and names what the
file is ("parameter file", "config", ...); the messages are::

    {source}: cannot read {what} ({strerror})
    {source}: not valid YAML ({error})
    {source}: {not_mapping}            (only when not_mapping is given)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml


def read_yaml(path: str | Path | None, error: type[Exception], what: str = "", *,
              text: str | None = None, source: str | None = None,
              not_mapping: str | None = None) -> Any:
    """Parse the YAML of ``path`` (or the ``text`` given for it).

    Args:
        path: the file to read; may be None when ``text`` is given.
        error: the exception class raised, built with the message alone.
        what: what the file is, for the "cannot read" message ("" for just "cannot read").
        text: YAML text already in hand (then ``path`` is not read).
        source: the name in the messages (default ``str(path)``).
        not_mapping: when given, a top level that is neither empty nor a mapping raises
            ``error(f"{source}: {not_mapping}")``.

    Returns:
        The parsed document (None for an empty one).
    """
    src = source if source is not None else str(path)
    if text is None:
        if path is None:
            raise error(f"{src}: give a path or the YAML text")
        try:
            text = Path(path).read_text()
        except OSError as exc:
            label = f"cannot read {what}" if what else "cannot read"
            raise error(f"{src}: {label} ({exc.strerror})") from exc
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise error(f"{src}: not valid YAML ({exc})") from exc
    if not_mapping is not None and raw is not None and not isinstance(raw, dict):
        raise error(f"{src}: {not_mapping}")
    return raw
