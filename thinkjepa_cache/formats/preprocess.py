"""Model input preprocessing in plain torch (no torchvision), batched, on the build device.

V-JEPA 2: resize the short side to int(crop * 256 / 224) (bilinear, antialiased), centre-crop to the
model's crop size, scale to [0, 1], ImageNet mean/std: as VJEPA2VideoProcessor does.
Qwen3-VL: frames resized to the pipeline's square frame_size, then Qwen's own smart_resize rule
(bicubic), scale, mean/std 0.5, and the processor's fixed patchify reshape/permute. Resizes round to
uint8 in between, as torchvision does on uint8 tensors.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
QWEN_MEAN = (0.5, 0.5, 0.5)
QWEN_STD = (0.5, 0.5, 0.5)


def _resize_uint8(x: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """[N, 3, H, W] uint8 -> uint8 at `size`, antialiased like torchvision's tensor resize."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    y = F.interpolate(x.float(), size=size, mode=mode, align_corners=False, antialias=True)
    return y.round_().clamp_(0, 255).to(torch.uint8)


def _normalize(x: torch.Tensor, mean, std) -> torch.Tensor:
    m = torch.tensor(mean, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, device=x.device).view(1, 3, 1, 1)
    return (x.float() / 255.0 - m) / s


def vjepa_pixels(frames: torch.Tensor, crop: int) -> torch.Tensor:
    """[B, T, H, W, 3] uint8 -> [B, T, 3, crop, crop] float32, V-JEPA 2's eval transform."""
    b, t, h, w, _ = frames.shape
    x = frames.reshape(b * t, h, w, 3).permute(0, 3, 1, 2)  # [B*T, 3, H, W]
    short = int(crop * 256 / 224)
    nh, nw = (short, int(short * w / h)) if h <= w else (int(short * h / w), short)
    x = _resize_uint8(x, (nh, nw), "bilinear")
    top, left = int(round((nh - crop) / 2.0)), int(round((nw - crop) / 2.0))
    x = x[:, :, top:top + crop, left:left + crop]
    return _normalize(x, IMAGENET_MEAN, IMAGENET_STD).reshape(b, t, 3, crop, crop)


def smart_resize(num_frames: int, height: int, width: int, temporal_factor: int, factor: int,
                 min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """Qwen3-VL's video resize rule: sides rounded to `factor`, total pixels of the clip within bounds."""
    if height < factor or width < factor:
        scale = max(factor / height, factor / width)
        height, width = int(height * scale), int(width * scale)
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    t_bar = math.ceil(num_frames / temporal_factor) * temporal_factor
    if t_bar * h_bar * w_bar > max_pixels:
        beta = math.sqrt((t_bar * height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif t_bar * h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (t_bar * height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def qwen_patchify(videos: torch.Tensor, patch: int, merge: int, temporal: int) -> torch.Tensor:
    """[B, T, C, H, W] -> [B, T/tp * gh * gw, C*tp*p*p], the Qwen3-VL video processor's layout."""
    b, t, c, h, w = videos.shape
    if pad := -t % temporal:  # repeat the last frame to fill the temporal patch
        videos = torch.cat((videos, videos[:, -1:].expand(-1, pad, -1, -1, -1)), dim=1)
        t += pad
    gt, gh, gw = t // temporal, h // patch, w // patch
    x = videos.reshape(b, gt, temporal, c, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.permute(0, 1, 4, 7, 5, 8, 3, 2, 6, 9)  # [B, gt, gh/m, gw/m, m, m, C, tp, p, p]
    return x.reshape(b, gt * gh * gw, c * temporal * patch * patch)


def qwen_pixels(frames: torch.Tensor, frame_size: int, patch: int, merge: int, temporal: int,
                min_pixels: int, max_pixels: int) -> tuple[torch.Tensor, tuple[int, int, int]]:
    """[B, T, H, W, 3] uint8 -> (pixel_values [B, S_vis, C*tp*p*p] float32, grid (gt, gh, gw))."""
    b, t, h, w, _ = frames.shape
    x = frames.reshape(b * t, h, w, 3).permute(0, 3, 1, 2)  # [B*T, 3, H, W]
    x = _resize_uint8(x, (frame_size, frame_size), "bicubic")
    rh, rw = smart_resize(t, frame_size, frame_size, temporal, patch * merge, min_pixels, max_pixels)
    x = _resize_uint8(x, (rh, rw), "bicubic")
    x = _normalize(x, QWEN_MEAN, QWEN_STD).reshape(b, t, 3, rh, rw)
    flat = qwen_patchify(x, patch, merge, temporal)
    return flat, ((t + (-t % temporal)) // temporal, rh // patch, rw // patch)
