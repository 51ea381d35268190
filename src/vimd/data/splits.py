"""Validation carved deterministically out of the training sequences."""

from __future__ import annotations

import math

import numpy as np

from vimd.data.frame import Frame


def split_validation(
    sequences: dict[str, list[Frame]], mode: str, fraction: float, seed: int
) -> tuple[dict[str, list[Frame]], dict[str, list[Frame]]]:
    """Carve a deterministic validation subset from the training sequences.

    * ``"sequence"``: hold out ``ceil(fraction * n)`` whole sequences (at least one when
      ``fraction > 0`` and there are two or more), chosen by a seeded permutation of the sorted
      names; no frame of a validation sequence is seen in training.
    * ``"frames"``: the last ``fraction`` of every sequence's frames (a contiguous block, so the
      two splits only touch at one boundary).

    Returns:
        ``(train, val)``.
    """
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {fraction}")
    if mode == "sequence":
        names = sorted(sequences)
        n_val = min(len(names) - 1, math.ceil(fraction * len(names))) if fraction > 0 else 0
        order = np.random.default_rng(seed).permutation(len(names))
        val_names = {names[i] for i in order[:n_val]}
        return (
            {k: v for k, v in sequences.items() if k not in val_names},
            {k: v for k, v in sequences.items() if k in val_names},
        )
    if mode == "frames":
        train, val = {}, {}
        for name, frames in sequences.items():
            n_val = int(round(fraction * len(frames)))
            train[name] = frames[: len(frames) - n_val]
            if n_val:
                val[name] = frames[len(frames) - n_val :]
        return train, val
    raise ValueError(f"val_split must be 'sequence', 'frames', 'test' or 'none', got {mode!r}")
