"""Generated photo-like images for tests (tests never read ../shared)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def photo(seed: int, width: int = 640, height: int = 400) -> np.ndarray:
    """A photo-like (H, W, 3) uint8 BGR image: sky-to-ground gradient, a few objects, texture."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, height, dtype=np.float32)[:, None, None]
    top, bottom = rng.uniform(60, 255, 3), rng.uniform(0, 160, 3)
    image = np.broadcast_to(top * (1 - y) + bottom * y, (height, width, 3)).copy()
    for _ in range(4):
        x0, y0 = int(rng.integers(0, width - 60)), int(rng.integers(height // 4, height - 60))
        w, h = int(rng.integers(30, width // 3)), int(rng.integers(30, height // 2))
        cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), rng.uniform(0, 255, 3).tolist(), -1)
    image += rng.normal(0, 6, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_photos(folder: Path, count: int, start_seed: int = 0) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        path = folder / f"photo_{i:02d}.jpg"
        cv2.imwrite(str(path), photo(start_seed + i), [cv2.IMWRITE_JPEG_QUALITY, 90])
        paths.append(path)
    return paths


def write_messy_folder(folder: Path) -> Path:
    """Six good photos plus the messy cases a real collection has: 11 files, 2 unusable."""
    write_photos(folder, 6)
    cv2.imwrite(str(folder / "gray.png"), cv2.cvtColor(photo(10), cv2.COLOR_BGR2GRAY))
    rgba = cv2.cvtColor(photo(11, 320, 200), cv2.COLOR_BGR2BGRA)  # 1.9x to the crop: within images.max_upscale
    rgba[:, :100, 3] = 0
    cv2.imwrite(str(folder / "rgba.png"), rgba)
    cv2.imwrite(str(folder / "deep.png"), photo(12, 500, 400).astype(np.uint16) * 257)
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely not a JPEG")
    cv2.imwrite(str(folder / "tiny.png"), cv2.resize(photo(13), (12, 9), interpolation=cv2.INTER_AREA))
    return folder
