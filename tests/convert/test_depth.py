"""Depth maps per camera frame: file layout, formats, resizing, missing files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from explorevla_rl.convert.depth import DepthSource, depth_path_candidates, resize_depth


def test_npy_is_preferred_and_resized_nearest(tmp_path):
    (tmp_path / "log" / "CAM_F0").mkdir(parents=True)
    depth = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]], dtype=np.float32)
    np.save(tmp_path / "log" / "CAM_F0" / "t.npy", depth)
    Image.fromarray(np.full((2, 4), 9000, dtype=np.uint16)).save(tmp_path / "log" / "CAM_F0" / "t.png")
    out = DepthSource(tmp_path).load("log/CAM_F0/t.jpg", (1, 2))
    # nearest-exact: output pixel j of 2 samples input column floor((j + 0.5) * 2) -> columns 1 and 3, row 1
    # of 2 -> row floor(0.5 * 2) = 1
    assert out.dtype == np.float32 and out.tolist() == [[6.0, 8.0]]
    assert DepthSource(tmp_path).load("log/CAM_F0/t.jpg", (4, 8))[::2, ::2].tolist() == depth.tolist()


def test_png_is_millimetres_and_invalid_values_are_zero(tmp_path):
    Image.fromarray(np.array([[0, 1234, 65535]], dtype=np.uint16)).save(tmp_path / "a.png")
    out = DepthSource(tmp_path).load("a.jpg", (1, 3))
    np.testing.assert_allclose(out, [[0.0, 1.234, 65.535]], rtol=1e-6)
    np.save(tmp_path / "b.npy", np.array([[np.nan, -1.0, np.inf, 2.5]], dtype=np.float32))
    assert DepthSource(tmp_path).load("b.jpg", (1, 4)).tolist() == [[0.0, 0.0, 0.0, 2.5]]


def test_no_root_gives_none_and_missing_files_raise_or_zero(tmp_path):
    assert DepthSource(None).load("x/y.jpg", (2, 2)) is None
    with pytest.raises(FileNotFoundError,
                       match=r"no depth map for camera image 'x/y.jpg': looked for .*y\.npy and .*y\.png"):
        DepthSource(tmp_path).load("x/y.jpg", (2, 2))
    assert DepthSource(tmp_path, missing="zeros").load("x/y.jpg", (2, 3)).tolist() == [[0.0] * 3] * 2
    with pytest.raises(FileNotFoundError, match=r"depth folder .* does not exist"):
        DepthSource(tmp_path / "absent")
    with pytest.raises(ValueError, match="missing must be 'error' or 'zeros'"):
        DepthSource(tmp_path, missing="skip")


def test_bad_files_and_paths_are_named(tmp_path):
    np.save(tmp_path / "c.npy", np.zeros((2, 2, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"c\.npy: a \.npy depth map must be a 2-D float array"):
        DepthSource(tmp_path).load("c.jpg", (2, 2))
    Image.new("RGB", (2, 2)).save(tmp_path / "d.png")
    with pytest.raises(ValueError, match=r"d\.png: a \.png depth map must be 16-bit grayscale"):
        DepthSource(tmp_path).load("d.jpg", (2, 2))
    with pytest.raises(ValueError, match="must be relative to the sensor root"):
        depth_path_candidates(tmp_path, "../escape.jpg")


def test_resize_keeps_values_and_shape():
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert resize_depth(depth, (3, 4)).tolist() == depth.tolist()
    out = resize_depth(depth, (6, 8))
    assert out.shape == (6, 8) and set(out.ravel().tolist()) == set(depth.ravel().tolist())
