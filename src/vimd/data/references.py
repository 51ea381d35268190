"""Reference selection: which frames of a sequence are targets and which are their references.

Reference offsets (``references``, default ``[-1, 1]``) count frames of a *filtered* index that
keeps a frame when the camera moved more than ``min_translation`` (0.10 m) since the last kept
one (the VIMD research code's keyframe filter).

* ``targets="keyframes"`` (training default): each kept frame is a target with references at
  the given offsets of the filtered index. Targets whose references fall outside the sequence
  are skipped (counted by the caller).
* ``targets="all"`` (evaluation default, so the VI-Depth protocol sees every listed test frame):
  every frame is a target; the reference at offset ``-k`` is the ``k``-th frame of the same
  filter grown backwards from the target (``+k`` forwards). Near a sequence end the missing
  direction falls back to further frames of the other direction (``fallback``); a target
  without enough moving frames is skipped.
* :func:`within_motion_limits` skips targets whose references are farther than
  ``max_translation`` / ``max_rotation_deg`` (TartanAir: 0.8 m / 12 deg).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from vimd.ops.geometry import relative_pose, rotation_angle_deg

Targets = Literal["keyframes", "all"]


def keyframe_chain(positions: np.ndarray, min_translation: float) -> list[int]:
    """Indices kept by the filter "moved more than ``min_translation`` since the last kept one".

    Args:
        positions: ``(N, 3)`` camera centres in order.
    """
    kept = [0]
    for i in range(1, len(positions)):
        if np.linalg.norm(positions[i] - positions[kept[-1]]) > min_translation:
            kept.append(i)
    return kept


def _directional_chain(
    positions: np.ndarray, start: int, step: int, count: int, min_translation: float
) -> list[int]:
    """Up to ``count`` frames from ``start`` in direction ``step``, each moved > threshold."""
    out: list[int] = []
    anchor = start
    i = start + step
    while 0 <= i < len(positions) and len(out) < count:
        if np.linalg.norm(positions[i] - positions[anchor]) > min_translation:
            out.append(i)
            anchor = i
        i += step
    return out


def select_references(
    positions: np.ndarray,
    offsets: list[int],
    min_translation: float,
    targets: Targets,
    fallback: bool = True,
) -> tuple[list[tuple[int, list[int]]], int]:
    """Pair targets with references inside one sequence.

    Args:
        positions: ``(N, 3)`` camera centres of the sequence, in time order.
        offsets: non-zero reference offsets in the filtered index, e.g. ``[-1, 1]``.
        min_translation: the filter threshold in metres.
        targets: ``"keyframes"`` or ``"all"`` (see the module docstring).
        fallback: for ``"all"``, take missing references from the other direction.

    Returns:
        ``[(target, [ref per offset]), ...]`` and the number of targets skipped.
    """
    if any(o == 0 for o in offsets):
        raise ValueError(f"reference offsets must be non-zero, got {offsets}")
    n = len(positions)
    pairs: list[tuple[int, list[int]]] = []
    skipped = 0
    if targets == "keyframes":
        kept = keyframe_chain(positions, min_translation)
        for k, i in enumerate(kept):
            idx = [k + o for o in offsets]
            if all(0 <= j < len(kept) for j in idx):
                pairs.append((i, [kept[j] for j in idx]))
            else:
                skipped += 1
        return pairs, skipped
    if targets != "all":
        raise ValueError(f"targets must be 'keyframes' or 'all', got {targets!r}")
    need = max((abs(o) for o in offsets), default=0) + len(offsets)
    for i in range(n):
        chains = {
            -1: _directional_chain(positions, i, -1, need, min_translation),
            1: _directional_chain(positions, i, 1, need, min_translation),
        }
        used: set[tuple[int, int]] = set()
        refs: list[int] = []
        ok = True
        for o in offsets:
            d, k = (1 if o > 0 else -1), abs(o)
            if len(chains[d]) >= k and (d, k) not in used:
                used.add((d, k))
                refs.append(chains[d][k - 1])
                continue
            # Fallback: further frames in the same direction, then the other direction.
            candidates = [(d, j) for j in range(k + 1, len(chains[d]) + 1)]
            candidates += [(-d, j) for j in range(1, len(chains[-d]) + 1)]
            alternatives = [c for c in candidates if c not in used] if fallback else []
            if not alternatives:
                ok = False
                break
            used.add(alternatives[0])
            alt_d, alt_k = alternatives[0]
            refs.append(chains[alt_d][alt_k - 1])
        if ok:
            pairs.append((i, refs))
        else:
            skipped += 1
    return pairs, skipped


def within_motion_limits(
    target_pose: np.ndarray,
    reference_poses: list[np.ndarray],
    max_translation: float | None,
    max_rotation_deg: float | None,
) -> bool:
    """Whether every reference is within ``max_translation`` (m) and ``max_rotation_deg`` of
    the target (camera-to-world poses; ``None`` turns a limit off)."""
    for ref_pose in reference_poses:
        T = relative_pose(ref_pose, target_pose)
        if max_translation is not None and np.linalg.norm(T[:3, 3]) > max_translation:
            return False
        if max_rotation_deg is not None and rotation_angle_deg(T) > max_rotation_deg:
            return False
    return True
