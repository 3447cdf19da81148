"""Errors that describe bad user input.

A `UsageError` carries a one-line message that names the bad value and what is
allowed; the command-line entry points print it and exit with status 2 instead
of showing a traceback.
"""

from __future__ import annotations


class UsageError(ValueError):
    """Bad input from a user: a name, range, path or file that cannot be used."""


def check_choice(kind: str, value: str, allowed: "list[str] | tuple[str, ...]") -> str:
    """Return `value` if it is one of `allowed`, else raise a `UsageError` listing them."""
    if value not in allowed:
        raise UsageError(f"unknown {kind} {value!r}; known: {', '.join(allowed)}")
    return value


def check_int_range(name: str, value: int, low: int | None = None, high: int | None = None) -> int:
    """Return `value` if it is an int in [low, high] (either bound may be open)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise UsageError(f"{name} must be an integer, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else str(low)
        hi = "inf" if high is None else str(high)
        raise UsageError(f"{name}={value} is out of range; allowed: {lo} to {hi}")
    return value


def check_float_range(name: str, value: float, low: float | None = None, high: float | None = None) -> float:
    """Return `value` as a float if it lies in [low, high]."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{name} must be a number, got {value!r}") from None
    if v != v or (low is not None and v < low) or (high is not None and v > high):
        raise UsageError(f"{name}={value} is out of range; allowed: {low} to {high}")
    return v
