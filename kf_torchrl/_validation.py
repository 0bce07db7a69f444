"""Argument checks shared by the configs and constructors of the library and the envs."""

from __future__ import annotations

import math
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


def finite_float(name: str, value, minimum: float | None = None, inclusive: bool = True) -> float:
    """``value`` as a ``float`` if it is a finite real number (not a bool), at least ``minimum`` (above it unless
    ``inclusive``); else a ``ValueError``.

    Args:
        name: what the value is, as the message names it.
        value: the value to check; Python and NumPy reals pass, bools, strings and NaN or infinite values do not.
        minimum: the bound, if any: 0 with ``inclusive`` for a weight, 0 without it for a rate or a scale.
        inclusive: whether ``minimum`` itself is accepted.

    Raises:
        ValueError: naming ``name``, the bound and the value given.

    Examples:
        >>> finite_float("lr", 1e-3, minimum=0, inclusive=False)
        0.001
        >>> finite_float("commitment_weight", 0, minimum=0)
        0.0
        >>> finite_float("lr", 0.0, minimum=0, inclusive=False)
        Traceback (most recent call last):
        ...
        ValueError: lr must be finite and > 0, got 0.0
        >>> finite_float("step_penalty", float("nan"))
        Traceback (most recent call last):
        ...
        ValueError: step_penalty must be a finite number, got nan
    """
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    below = real and minimum is not None and (value < minimum if inclusive else value <= minimum)
    if not real or not math.isfinite(value) or below:
        bound = "a finite number" if minimum is None else f"finite and {'>=' if inclusive else '>'} {minimum:g}"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return float(value)
