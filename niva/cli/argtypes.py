"""Argument types that reject impossible counts at parse time (``--workers 0``, ``--max-scenarios -1``).

Why at parse time: a count of 0 or -1 otherwise runs a job that does nothing and exits 0 (or fails minutes later
deep inside a pool). ``argparse`` turns the ``ArgumentTypeError`` into one usage line and exit 2, the CLI's
convention for a user error (see :mod:`niva.errors`).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable


def int_at_least(minimum: int, why: str = "") -> Callable[[str], int]:
    """An ``argparse`` type: an integer ``>= minimum`` (``why`` is added to the error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}{f' ({why})' if why else ''}, got {value}")
        return value

    parse.__name__ = f"int>={minimum}"  # argparse names the type in its messages
    return parse


def _float_bound(minimum: float, strict: bool, why: str = "") -> Callable[[str], float]:
    """An ``argparse`` type: a finite float ``> minimum`` (``strict``) or ``>= minimum``."""
    relation = ">" if strict else ">="

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        inside = value > minimum if strict else value >= minimum
        if not inside or value != value or value in (float("inf"),):
            raise argparse.ArgumentTypeError(f"must be a finite number {relation} {minimum}"
                                             f"{f' ({why})' if why else ''}, got {text}")
        return value

    parse.__name__ = f"float{relation}{minimum}"
    return parse


def float_above(minimum: float, why: str = "") -> Callable[[str], float]:
    """An ``argparse`` type: a finite float ``> minimum``."""
    return _float_bound(minimum, True, why)


def float_at_least(minimum: float, why: str = "") -> Callable[[str], float]:
    """An ``argparse`` type: a finite float ``>= minimum``."""
    return _float_bound(minimum, False, why)


def float_between(low: float, high: float, why: str = "") -> Callable[[str], float]:
    """An ``argparse`` type: a finite float in ``[low, high]``."""
    at_least = float_at_least(low, why)

    def parse(text: str) -> float:
        value = at_least(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high}{f' ({why})' if why else ''}, got {text}")
        return value

    parse.__name__ = f"float in [{low}, {high}]"
    return parse


def correlation(text: str) -> float:
    """An ``argparse`` type: a lag-one correlation in [0, 1) (1 would never change the noise: ``--noise fixed``)."""
    value = float_at_least(0.0)(text)
    if value >= 1.0:
        raise argparse.ArgumentTypeError(f"must be < 1 (one noise vector per rollout: --noise fixed), got {text}")
    return value


positive = int_at_least(1)
non_negative = int_at_least(0)
non_negative_float = float_at_least(0.0)
BOOTSTRAP_MIN = 100  # fewer resamples leave a 95% percentile interval with under 3 samples per tail
bootstrap_count = int_at_least(BOOTSTRAP_MIN, "resamples for a 95% CI")
