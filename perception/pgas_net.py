"""PGAs-Net: the GQ-CNN backbone with its gripper-depth input removed, scoring depth tiles as Potential Grasp
Areas (paper IV-B3).

Input: tiles as :func:`perception.pga_rule.tile_input` makes them, at training and at run time alike: float32
``(B, 1, S, S)`` (S = ``cfg.perception.tile_pixels``, 32 by default), depth minus the tile's median over 5 cm,
clipped to [-3, 3]. Layers: conv 9×9 → conv 5×5 → max-pool 2 → conv 3×3 → conv 3×3 → max-pool 2 → fc 1024 →
fc 1024 → one logit (binary: PGA or not). ReLU after every hidden layer, dropout before the last layer in
training only.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cell.errors import InputError

#: Channels of the four convolutions (GQ-CNN 4.0 uses 16 throughout; the paper keeps its backbone).
CHANNELS = (16, 16, 16, 16)


class PGAsNet(nn.Module):
    def __init__(self, tile_pixels: int = 32, fc: int = 1024, dropout: float = 0.2):
        super().__init__()
        if tile_pixels % 4:
            raise InputError(f"tile_pixels must be a multiple of 4 (two 2x pools), got {tile_pixels}")
        self.tile_pixels = tile_pixels
        c1, c2, c3, c4 = CHANNELS
        self.features = nn.Sequential(
            nn.Conv2d(1, c1, 9, padding=4), nn.ReLU(inplace=True),
            nn.Conv2d(c1, c2, 5, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(c2, c3, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(c3, c4, 3, padding=1), nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
        )
        flat = c4 * (tile_pixels // 4) ** 2
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(flat, fc), nn.ReLU(inplace=True),
            nn.Linear(fc, fc), nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(fc, 1),
        )

    def forward(self, tiles: torch.Tensor) -> torch.Tensor:
        """Logits ``(B,)`` of "this tile is a PGA"."""
        return self.head(self.features(tiles)).squeeze(1)


def check_tiles(tiles: np.ndarray | torch.Tensor, tile_pixels: int) -> torch.Tensor:
    """Validate a batch of tiles and return it as a float32 ``(B, 1, S, S)`` tensor."""
    t = torch.as_tensor(np.asarray(tiles) if not isinstance(tiles, torch.Tensor) else tiles, dtype=torch.float32)
    if t.ndim == 3:
        t = t.unsqueeze(1)
    if t.ndim != 4 or t.shape[1] != 1 or t.shape[2] != tile_pixels or t.shape[3] != tile_pixels:
        raise InputError(f"PGAs-Net takes tiles of shape (B, 1, {tile_pixels}, {tile_pixels}) or "
                         f"(B, {tile_pixels}, {tile_pixels}), got {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise InputError("PGAs-Net got an empty batch of tiles")
    if not torch.isfinite(t).all():
        raise InputError("PGAs-Net tiles contain NaN or inf: make them with perception.pga_rule.tile_input, "
                         "which fills invalid depth")
    return t
