"""WarmupCosineLR (model/scheduler=cosine): its closed form, its resume and its errors."""

from __future__ import annotations

import io
import math

import pytest
import torch

from vimd.models.schedules import WarmupCosineLR


def make(total: int, warmup: int = 0, ratio: float = 0.1, lr: float = 1e-3):
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.AdamW([param], lr=lr)
    return optimizer, WarmupCosineLR(optimizer, total, warmup, ratio)


def rates(optimizer: torch.optim.Optimizer, scheduler: WarmupCosineLR, steps: int) -> list[float]:
    """The learning rate used by each of ``steps`` optimiser steps (stepped as Lightning does
    with interval=step: the scheduler after every optimiser step)."""
    out = []
    for _ in range(steps):
        out.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return out


def test_cosine_from_base_to_floor_then_constant() -> None:
    optimizer, scheduler = make(total=10, ratio=0.1)
    got = rates(optimizer, scheduler, 14)
    want = [1e-4 + 9e-4 * 0.5 * (1 + math.cos(math.pi * t / 10)) for t in range(10)]
    assert got[:10] == pytest.approx(want, rel=1e-9)
    assert got[0] == pytest.approx(1e-3) and got[5] == pytest.approx(5.5e-4)
    # past total_steps it stays at the floor (CosineAnnealingLR would climb back to 1e-3)
    assert got[10:] == pytest.approx([1e-4] * 4)
    assert all(a > b for a, b in zip(got[:10], got[1:11], strict=True))


def test_linear_warmup_then_cosine() -> None:
    optimizer, scheduler = make(total=12, warmup=4, ratio=0.0)
    got = rates(optimizer, scheduler, 13)
    assert got[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3])
    assert got[4] == pytest.approx(1e-3)  # the cosine starts at the base rate after warm-up
    assert got[8] == pytest.approx(5e-4)  # half-way through the 8 cosine steps
    assert got[12] == pytest.approx(0.0, abs=1e-12)


def test_resume_from_a_weights_only_state_dict_continues_exactly() -> None:
    optimizer, scheduler = make(total=20, warmup=3)
    reference = rates(optimizer, scheduler, 20)
    optimizer, scheduler = make(total=20, warmup=3)
    first = rates(optimizer, scheduler, 7)
    buffer = io.BytesIO()
    torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)  # what a Lightning checkpoint holds
    optimizer, scheduler = make(total=20, warmup=3)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    assert first + rates(optimizer, scheduler, 13) == pytest.approx(reference, rel=1e-12)


@pytest.mark.parametrize(
    ("total", "warmup", "ratio", "match"),
    [
        (-1, 0, 0.05, r"total_steps=-1.*trainer\.max_steps"),
        (0, 0, 0.05, "total_steps=0"),
        (10, 10, 0.05, "warmup_steps=10"),
        (10, -1, 0.05, "warmup_steps=-1"),
        (10, 0, 1.5, "final_lr_ratio=1.5"),
    ],
)
def test_bad_arguments_name_the_value(total: int, warmup: int, ratio: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make(total, warmup, ratio)
