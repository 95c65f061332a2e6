"""Depth targets for the world model's stage 1: one depth-map file per camera image, read and resized.

The paper ran a monocular depth model offline over the camera frames; `DepthSource` reads such maps from a
folder that mirrors the sensor tree (layout in ``docs/depth_maps.md``): for the image ``<rel>/<name>.jpg``
the depth map is ``<root>/<rel>/<name>.npy`` (float32 metres, ``[H, W]``) or, if there is no ``.npy``,
``<root>/<rel>/<name>.png`` (16-bit, millimetres). Values that are not finite or not positive (and PNG
zeros) mean "no depth" and come out as 0. Maps are resized to the scene's image size with nearest-exact
sampling, so depths never blend across object edges.

Example:
    >>> import tempfile, numpy as np
    >>> from pathlib import Path
    >>> from explorevla_rl.convert.depth import DepthSource
    >>> root = Path(tempfile.mkdtemp())
    >>> (root / "log" / "CAM_F0").mkdir(parents=True)
    >>> np.save(root / "log" / "CAM_F0" / "a.npy", np.full((4, 8), 12.5, dtype=np.float32))
    >>> DepthSource(root).load("log/CAM_F0/a.jpg", (2, 4)).tolist()
    [[12.5, 12.5, 12.5, 12.5], [12.5, 12.5, 12.5, 12.5]]
    >>> DepthSource(None).load("log/CAM_F0/a.jpg", (2, 4)) is None
    True
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

import numpy as np
import torch
from PIL import Image

__all__ = ["DEPTH_SUFFIXES", "DepthSource", "depth_path_candidates", "resize_depth"]

#: file suffixes tried, in order, for each camera image (``.npy`` float32 metres, ``.png`` uint16 millimetres)
DEPTH_SUFFIXES = (".npy", ".png")
_PNG_SCALE_M = 1e-3  # one 16-bit PNG unit is one millimetre


def depth_path_candidates(root: str | os.PathLike, relative_image_path: str) -> list[Path]:
    """The depth files looked for, in order, for the camera image at ``relative_image_path``."""
    rel = PurePosixPath(relative_image_path)
    if rel.is_absolute() or ".." in rel.parts:
        raise ValueError(
            f"camera image path {relative_image_path!r} must be relative to the sensor root, without '..'"
        )
    return [Path(root) / rel.with_suffix(suffix) for suffix in DEPTH_SUFFIXES]


def resize_depth(depth_m: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """Nearest-exact resize of a depth map to ``image_hw`` (no blending across edges).

    Shapes:
        depth_m [h, w] -> [H, W] float32
    """
    h, w = image_hw
    t = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))[None, None]  # [1, 1, h, w]
    if tuple(t.shape[-2:]) != (h, w):
        t = torch.nn.functional.interpolate(t, size=(h, w), mode="nearest-exact")
    return t[0, 0].numpy()


class DepthSource:
    """Depth maps for camera frames, from a folder mirroring the sensor tree (or none at all).

    Args:
        root: the depth folder; ``None`` means no depth maps (`load` returns ``None`` and the converter
            writes zeros).
        missing: what `load` does when neither file exists: ``"error"`` (default) raises
            ``FileNotFoundError`` naming the files it looked for; ``"zeros"`` returns a map of zeros.

    Example:
        >>> import tempfile, numpy as np
        >>> from PIL import Image
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp())
        >>> Image.fromarray(np.array([[1500, 0]], dtype=np.uint16)).save(root / "b.png")
        >>> DepthSource(root).load("b.jpg", (1, 2)).tolist()
        [[1.5, 0.0]]
        >>> DepthSource(root, missing="zeros").load("c.jpg", (1, 2)).tolist()
        [[0.0, 0.0]]
    """

    def __init__(self, root: str | os.PathLike | None, *, missing: str = "error") -> None:
        if missing not in ("error", "zeros"):
            raise ValueError(f"missing must be 'error' or 'zeros', got {missing!r}")
        self.root = None if root is None else Path(root)
        self.missing = missing
        if self.root is not None and not self.root.is_dir():
            raise FileNotFoundError(
                f"depth folder {self.root} does not exist: pass the folder of depth maps that mirrors the "
                "sensor tree (docs/depth_maps.md), or leave --depth out to write zero depth"
            )

    def __repr__(self) -> str:
        root = None if self.root is None else str(self.root)
        return f"DepthSource(root={root!r}, missing={self.missing!r})"

    def load(self, relative_image_path: str, image_hw: tuple[int, int]) -> np.ndarray | None:
        """Depth in metres ``[H, W]`` float32 for one camera image, resized to ``image_hw``.

        Returns ``None`` when the source has no root. Raises ``FileNotFoundError`` (``missing="error"``)
        when no file exists, ``ValueError`` naming the file when it is not a 2-D depth map.
        """
        if self.root is None:
            return None
        candidates = depth_path_candidates(self.root, relative_image_path)
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            if self.missing == "zeros":
                return np.zeros(image_hw, dtype=np.float32)
            raise FileNotFoundError(
                f"no depth map for camera image {relative_image_path!r}: looked for "
                f"{' and '.join(str(p) for p in candidates)}. Write one file per frame (docs/depth_maps.md), "
                "or convert without --depth"
            )
        return resize_depth(_read_depth_m(path), image_hw)


def _read_depth_m(path: Path) -> np.ndarray:
    """A depth file as float32 metres ``[h, w]``; non-finite and non-positive values become 0."""
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: not a readable .npy depth map ({err})") from err
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(
                f"{path}: a .npy depth map must be a 2-D float array of metres [H, W], got {depth.dtype} "
                f"of shape {depth.shape}"
            )
        depth = depth.astype(np.float32)
    else:
        with Image.open(path) as image:
            if image.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise ValueError(
                    f"{path}: a .png depth map must be 16-bit grayscale in millimetres, got PIL mode "
                    f"{image.mode!r}"
                )
            depth = np.asarray(image, dtype=np.float32) * np.float32(_PNG_SCALE_M)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
    return depth.astype(np.float32)
