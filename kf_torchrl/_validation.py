"""Argument checks shared by the configs and constructors of the library and the envs."""

from __future__ import annotations

import numbers


def positive_int(name: str, value, minimum: int = 1) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) of at least ``minimum``; else a ``ValueError``.

    Args:
        name: what the value is, as the message names it (an argument, ``"Config.field"``...).
        value: the value to check; Python and NumPy integers pass, bools and floats do not.
        minimum: the smallest value accepted: 1 (a positive int) unless told, 0 for a count that may be empty.

    Raises:
        ValueError: naming ``name``, the bound and the value given.

    Examples:
        >>> positive_int("heads", 4)
        4
        >>> positive_int("min_transitions", 0, minimum=0)
        0
        >>> positive_int("heads", 0)
        Traceback (most recent call last):
        ...
        ValueError: heads must be a positive int, got 0
        >>> positive_int("codebook_size", 1.0, minimum=2)
        Traceback (most recent call last):
        ...
        ValueError: codebook_size must be an int >= 2, got 1.0
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        bound = "a positive int" if minimum == 1 else f"an int >= {minimum}"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return int(value)
