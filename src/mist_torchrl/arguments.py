"""Argument checks the library's constructors share. Each raises a ``ValueError`` that names the argument the way a
recipe's config names its key (``gate='x' is out of range: ...``), so a recipe can run the library's own check and
prefix its config section, instead of repeating the rule."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["check_choice"]


def check_choice(name: str, value, choices: Sequence[str]) -> None:
    """``ValueError`` ``"<name>=<value> is out of range: valid choices: ..."`` unless ``value`` is one of ``choices``."""
    if isinstance(value, bool) or value not in choices:
        raise ValueError(f"{name}={value!r} is out of range: valid choices: {', '.join(choices)}")
