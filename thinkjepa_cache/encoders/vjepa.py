"""Frozen V-JEPA 2 encoder through transformers: dense patch latents of one window per forward.

The past and the future windows are always separate forwards, so no past token attends to a future
frame. Output is `last_hidden_state` (after the encoder's final LayerNorm), reshaped per tubelet.
"""

from __future__ import annotations

import torch

from ..formats.preprocess import vjepa_pixels
from .resolve import weights_identity


class VJEPAEncoder:
    def __init__(self, name_or_path: str, device: torch.device, dtype: torch.dtype):
        from transformers import VJEPA2Model

        self.model = VJEPA2Model.from_pretrained(name_or_path, dtype=dtype).to(device).eval()
        cfg = self.model.config
        self.device, self.dtype = device, dtype
        self.crop, self.patch, self.tubelet, self.dim = cfg.crop_size, cfg.patch_size, cfg.tubelet_size, cfg.hidden_size
        self.patches = (cfg.crop_size // cfg.patch_size) ** 2
        self.identity = weights_identity(name_or_path, cfg)

    def pixels(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, T, H, W, 3] uint8 -> [B, T, 3, crop, crop] in the model's dtype on its device."""
        return vjepa_pixels(frames.to(self.device), self.crop).to(self.dtype)

    @torch.inference_mode()
    def encode_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        """[B, T, 3, crop, crop] -> [B, T/tubelet, P, D]."""
        b, t = pixels.shape[:2]
        out = self.model(pixel_values_videos=pixels, skip_predictor=True).last_hidden_state  # [B, T/2*P, D]
        return out.reshape(b, t // self.tubelet, self.patches, self.dim)  # [B, T/2, P, D]

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, T, H, W, 3] uint8 frames of one window -> [B, T/tubelet, P, D] latents."""
        return self.encode_pixels(self.pixels(frames))
