"""Robot colours, the same in the recording and the figures (no Rerun import)."""

from __future__ import annotations

import numpy as np

# One colour per robot (tab10 without its grey, which is kept for obstacles), cycled for n > 9.
PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207),
], dtype=np.uint8)  # fmt: skip
OBSTACLE_COLOR = (110, 110, 110)
TARGET_COLOR = (230, 171, 2)


def robot_colors(n: int) -> np.ndarray:
    """(n, 3) uint8: the colour of each robot, the same in the recording and the figures."""
    return PALETTE[np.arange(n) % len(PALETTE)]
