"""Argument checks shared by every layer, so that the same mistake gets the same message.

Each check names the caller (``where``: a public function or command name, never a file path)
and the argument, and raises `ValueError`; the CLI turns that into its own error and exit status.
"""

from __future__ import annotations

import numbers


def positive_int(value, name: str, *, where: str, minimum: int = 1) -> int:
    """``int(value)`` when it is an integer >= `minimum` (bools are rejected), else ValueError."""
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not ok and hasattr(value, "dtype") and getattr(value, "shape", None) == ():
        ok = str(value.dtype).startswith(("int", "uint"))
    if not ok or int(value) < minimum:
        wanted = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{where}: {name} must be {wanted}, got {value!r}")
    return int(value)


def one_of(value, choices, name: str, *, where: str):
    """``value`` when it is one of ``choices``, else ValueError naming the known ones."""
    if value not in choices:
        raise ValueError(f"{where}: unknown {name} {value!r}; known: {', '.join(map(str, choices))}")
    return value
