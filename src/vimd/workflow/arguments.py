"""argparse types of the console commands' numeric flags: a number within its range.

``type=whole_number(1)`` makes argparse refuse ``--stream-cache 0`` in its own one line
(``vimd-infer: error: argument --stream-cache: 0 is not a whole number >= 1``, exit 2)
instead of the command running as another value or failing deep inside with a traceback.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def whole_number(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{value} is not a whole number >= {minimum}")
        return value

    parse.__name__ = f"whole number >= {minimum}"
    return parse


def real_number(minimum: float, *, inclusive: bool = True) -> Callable[[str], float]:
    """An argparse type: a finite float ``>= minimum`` (``> minimum`` unless ``inclusive``)."""
    relation = ">=" if inclusive else ">"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value) or value < minimum or (not inclusive and value == minimum):
            raise argparse.ArgumentTypeError(
                f"{text} is not a finite number {relation} {minimum:g}"
            )
        return value

    parse.__name__ = f"number {relation} {minimum:g}"
    return parse
