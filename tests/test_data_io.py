"""The one depth-PNG encoder of vimd.data.io and its overflow policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vimd.data.io import DatasetError, encode_depth_png, read_depth, write_depth_png


def test_encoding_rounds_and_marks_missing_values() -> None:
    depth = np.array([[0.0, 1.0, 1.0 / 512.0, np.nan], [np.inf, -np.inf, 2.5, 4.0]], np.float32)
    np.testing.assert_array_equal(
        encode_depth_png(depth), [[0, 256, 0, 0], [0, 0, 640, 1024]]
    )  # round half to even: 0.5 -> 0
    np.testing.assert_array_equal(encode_depth_png(depth, "png_mm")[1], [0, 0, 2500, 4000])
    assert encode_depth_png(depth).dtype == np.uint16


@pytest.mark.parametrize("kind", ["png256", "png_mm"])
def test_overflow_raises_by_default_and_clips_on_request(kind: str) -> None:
    depth = np.array([[-1.0, 1.0, 300.0]], np.float32)
    with pytest.raises(DatasetError, match=f"out of the 16-bit range of {kind}"):
        encode_depth_png(depth, kind)
    scale = 256 if kind == "png256" else 1000
    np.testing.assert_array_equal(encode_depth_png(depth, kind, "clip"), [[0, scale, 65535]])
    with pytest.raises(ValueError, match="overflow"):
        encode_depth_png(depth, kind, "wrap")  # type: ignore[arg-type]


def test_write_and_read_back(tmp_path: Path) -> None:
    depth = np.random.default_rng(0).uniform(0.1, 9.0, (6, 7)).astype(np.float32)
    path = write_depth_png(tmp_path / "sub" / "d.png", depth, "png256")
    np.testing.assert_allclose(read_depth(path, "png256"), depth, atol=1 / 512 + 1e-6)
    with pytest.raises(DatasetError, match=r"d\.png: depth out of the 16-bit range"):
        write_depth_png(tmp_path / "d.png", depth * 100, "png256")
    with pytest.raises(DatasetError, match="cannot write depth kind 'npy'"):
        write_depth_png(tmp_path / "d.png", depth, "npy")
