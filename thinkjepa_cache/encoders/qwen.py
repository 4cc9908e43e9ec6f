"""Frozen Qwen3-VL thinker through transformers: greedy thinking, then one teacher-forced forward.

Prompt: the tokenizer's chat template with one video (the observed VLM frames, with per-frame
timestamps in Qwen's `<t seconds>` format) and the pipeline's prompt, expanded exactly as
Qwen3VLProcessor expands a video. Greedy generation up to max_new_tokens (stops at EOS) gives the
thinking tokens; one forward over prompt + generated ids with output_hidden_states gives both streams.

"Layer l" is the raw output of decoder layer l, captured by a forward hook on that layer, as the
public release caches it: for the last layer (27 in the paper model) that is before the final
RMSNorm, and for layers 0-2 before deepstack adds the vision features to the next layer's input
(transformers' hidden_states[l + 1] agrees for every layer but the last, which it returns normed).
"enc" states are those at the prompt positions; "ar" states those of the generated tokens that were
fed back into the model: greedy generation of n tokens feeds back the first n - 1 (the last, EOS or
the max_new_tokens-th, is never an input), so "ar" holds n - 1 states, as the release's 15 for
max_new_tokens = 16. The generated text keeps all n tokens.
With vlm.keep_vision the vision tower's merged tokens and deepstack features of that same forward
are kept too (a forward hook on the tower). With vlm.deepstack = false a forward hook zeroes the
tower's deepstack features, so decoder layers 0-2 add nothing (generation and the stored forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..formats.pipeline import VLMSection
from ..formats.preprocess import qwen_pixels, smart_resize
from ..infra.errors import SampleError, UserError
from .resolve import weights_identity


@dataclass
class VLMOutput:
    enc: torch.Tensor  # [L, S, Dc] prefill states at the pipeline's layers
    ar: torch.Tensor  # [L, A, Dc] states of the generated tokens
    enc_ids: torch.Tensor  # [S]
    ar_ids: torch.Tensor  # [A]
    text: str
    vision: torch.Tensor | None = None  # [S_vis, Dc] the vision tower's merged tokens (vlm.keep_vision)
    deepstack: torch.Tensor | None = None  # [K, S_vis, Dc] its deepstack features


def _without_deepstack(module, args, out):
    """Forward hook on the vision tower: its deepstack features become zeros, so adding them is a no-op."""
    out.deepstack_features = [torch.zeros_like(f) for f in out.deepstack_features]
    return out


def frame_timestamps(indices: np.ndarray, fps: float, temporal: int) -> list[float]:
    """Qwen's per-temporal-patch timestamps: mean time of the first and last frame of each group."""
    idx = list(indices.tolist())
    if len(idx) % temporal:
        idx += [idx[-1]] * (temporal - len(idx) % temporal)
    t = [i / fps for i in idx]
    return [(t[i] + t[i + temporal - 1]) / 2 for i in range(0, len(t), temporal)]


class QwenThinker:
    def __init__(self, name_or_path: str, cfg: VLMSection, device: torch.device, dtype: torch.dtype):
        from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration

        self.model = Qwen3VLForConditionalGeneration.from_pretrained(name_or_path, dtype=dtype).to(device).eval()
        self.tok = AutoTokenizer.from_pretrained(name_or_path)
        c = self.model.config
        self.cfg, self.device, self.dtype = cfg, device, dtype
        v = c.vision_config
        self.patch, self.merge, self.temporal = v.patch_size, v.spatial_merge_size, v.temporal_patch_size
        self.dim = c.text_config.hidden_size
        self.num_layers = c.text_config.num_hidden_layers
        bad = [l for l in cfg.layers if l >= self.num_layers]
        if bad:
            raise UserError(f"vlm.layers {bad} out of range: {name_or_path} has {self.num_layers} decoder layers (0-{self.num_layers - 1})")
        self.video_id = c.video_token_id
        self.eos = {c.text_config.eos_token_id} if isinstance(c.text_config.eos_token_id, int) else set(c.text_config.eos_token_id or [])
        self.eos |= {self.tok.eos_token_id} if self.tok.eos_token_id is not None else set()
        self.pad_id = self.tok.pad_token_id if self.tok.pad_token_id is not None else 0
        self.identity = weights_identity(name_or_path, c)
        self._templates: dict[str, str] = {}
        self.template = self.template_for(cfg.prompt)
        self.special_ids = {  # stored in the store's attributes so the trainer can filter tokens by id
            "think": [i for i in self.tok.convert_tokens_to_ids(["<think>", "</think>"]) if i is not None],
            "video": [self.video_id],
            "vision_markers": [i for i in self.tok.convert_tokens_to_ids(["<|vision_start|>", "<|vision_end|>"]) if i is not None],
        }
        if not cfg.deepstack:
            self.model.model.visual.register_forward_hook(_without_deepstack)
        self.wrapper = "<|vision_start|><|video_pad|><|vision_end|>"
        if self.template.count(self.wrapper) != 1:
            raise UserError(f"{name_or_path}: its chat template does not render one video placeholder "
                            f"({self.wrapper}) for a video message; use a Qwen3-VL checkpoint's tokenizer")

    def template_for(self, prompt: str) -> str:
        """The chat template text for one prompt (one video, then the prompt), cached per prompt."""
        if prompt not in self._templates:
            messages = [{"role": "user", "content": [{"type": "video"}, {"type": "text", "text": prompt}]}]
            self._templates[prompt] = self.tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return self._templates[prompt]

    def vision_shape(self, num_frames: int) -> tuple[int, int]:
        """(merged vision tokens per clip, deepstack levels) for clips of num_frames VLM frames."""
        gt, gh, gw = self.grid(num_frames)
        return gt * gh * gw // self.merge ** 2, len(self.model.config.vision_config.deepstack_visual_indexes)

    def pixels(self, frames: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int, int]]:
        """[B, T, H, W, 3] uint8 -> ([B, S_vis, C*tp*p*p], grid) in the model's dtype."""
        c = self.cfg
        px, grid = qwen_pixels(frames.to(self.device), c.frame_size, self.patch, self.merge, self.temporal,
                               c.min_pixels, c.max_pixels)
        return px.to(self.dtype), grid

    def grid(self, num_frames: int) -> tuple[int, int, int]:
        """(gt, gh, gw) for a clip of num_frames VLM frames; frames are resized to a fixed square first."""
        c = self.cfg

        rh, rw = smart_resize(num_frames, c.frame_size, c.frame_size, self.temporal, self.patch * self.merge,
                              c.min_pixels, c.max_pixels)
        return (num_frames + (-num_frames % self.temporal)) // self.temporal, rh // self.patch, rw // self.patch

    def check_prompt(self, indices: np.ndarray, fps: float, prompt: str | None = None) -> None:
        """A SampleError when this clip's prefill would exceed vlm.max_enc_tokens (never truncated)."""
        self._check_length(len(self.prompt_ids(indices, fps, self.grid(len(indices)), prompt)))

    def _check_length(self, n: int) -> None:
        if n > self.cfg.max_enc_tokens:
            raise SampleError(f"VLM prompt has {n} tokens > vlm.max_enc_tokens={self.cfg.max_enc_tokens}; "
                              "raise it in the pipeline (tokens are never truncated)")

    def prompt_ids(self, indices: np.ndarray, fps: float, grid: tuple[int, int, int], prompt: str | None = None) -> list[int]:
        """Chat prompt with the video expanded per temporal patch: <t seconds><vision_start>pads<vision_end>."""
        gt, gh, gw = grid
        per_frame = gh * gw // (self.merge ** 2)
        video = "".join(f"<{t:.1f} seconds><|vision_start|>" + "<|video_pad|>" * per_frame + "<|vision_end|>"
                        for t in frame_timestamps(indices, fps, self.temporal)[:gt])
        template = self.template if prompt is None else self.template_for(prompt)
        return self.tok(template.replace(self.wrapper, video), add_special_tokens=False)["input_ids"]

    @torch.inference_mode()
    def generate(self, frames: torch.Tensor, indices: list[np.ndarray], fps: list[float], texts: list[str | None],
                 max_new_tokens: int) -> dict:
        """Greedy generation for a batch of observed VLM frames [B, T, H, W, 3] uint8 with per-clip prompts
        (None: the pipeline's). Returns the left-padded prompt ids and mask, the generated sequences, each
        clip's generated length (up to and including EOS) and the vision inputs, for a teacher-forced pass."""
        b = frames.shape[0]
        px, grid = self.pixels(frames)
        prompts = [self.prompt_ids(indices[i], fps[i], grid, texts[i]) for i in range(b)]
        for p in prompts:
            self._check_length(len(p))
        width = max(len(p) for p in prompts)
        ids = torch.full((b, width), self.pad_id, dtype=torch.long)
        mask = torch.zeros((b, width), dtype=torch.long)
        for i, p in enumerate(prompts):  # left padding, so every prompt ends where generation starts
            ids[i, width - len(p):] = torch.tensor(p)
            mask[i, width - len(p):] = 1
        ids, mask = ids.to(self.device), mask.to(self.device)
        grid_thw = torch.tensor([grid] * b, device=self.device)
        pixel_values = px.reshape(-1, px.shape[-1])  # [B*S_vis, C*tp*p*p]
        mm = (ids == self.video_id).int() * 2  # token types: 0 text, 2 video
        gen = self.model.generate(input_ids=ids, attention_mask=mask, pixel_values_videos=pixel_values,
                                  video_grid_thw=grid_thw, mm_token_type_ids=mm, max_new_tokens=max_new_tokens,
                                  do_sample=False, num_beams=1, pad_token_id=self.pad_id)
        lengths = []
        for row in gen[:, width:].tolist():
            stop = next((k for k, t in enumerate(row) if t in self.eos), None)
            lengths.append(len(row) if stop is None else stop + 1)
        return {"gen": gen, "mask": mask, "width": width, "prompts": prompts, "lengths": lengths,
                "pixel_values": pixel_values, "grid_thw": grid_thw}

    def generate_text(self, frames: torch.Tensor, indices: list[np.ndarray], fps: list[float], prompt: str,
                      max_new_tokens: int) -> list[str]:
        """The decoded generations (special tokens kept) of one prompt over a batch of clips."""
        g = self.generate(frames, indices, fps, [prompt] * frames.shape[0], max_new_tokens)
        w = g["width"]
        return [self.tok.decode(g["gen"][i, w:w + n].tolist(), skip_special_tokens=False) for i, n in enumerate(g["lengths"])]

    @torch.inference_mode()
    def run(self, frames: torch.Tensor, indices: list[np.ndarray], fps: list[float],
            texts: list[str | None] | None = None) -> list[VLMOutput]:
        """Batch of observed VLM frames [B, T, H, W, 3] uint8 -> one VLMOutput per clip (`texts`: per-clip
        prompts, None for the pipeline's)."""
        b = frames.shape[0]
        g = self.generate(frames, indices, fps, texts or [None] * b, self.cfg.max_new_tokens)
        gen, mask, width, prompts, lengths = g["gen"], g["mask"], g["width"], g["prompts"], g["lengths"]
        pixel_values, grid_thw = g["pixel_values"], g["grid_thw"]
        fed = [n - 1 for n in lengths]  # generated tokens that were fed back: all but the last
        text_ids = gen[:, :width + max(lengths)]
        gen = gen[:, :width + max(fed)]
        full_mask = torch.cat([mask, torch.zeros_like(gen[:, width:])], dim=1)
        for i, n in enumerate(fed):
            full_mask[i, width:width + n] = 1
        full = torch.where(full_mask.bool(), gen, torch.full_like(gen, self.pad_id))
        mm_full = (full == self.video_id).int() * 2
        self.model.model.rope_deltas = None  # positions are recomputed for the new sequence
        seen: list = []
        layer_out: dict[int, torch.Tensor] = {}

        def keep_layer(l: int):
            def hook(mod, args, out):
                layer_out[l] = out[0] if isinstance(out, (tuple, list)) else out  # [B, W+A, Dc] raw layer output
            return hook

        decoder = self.model.model.language_model.layers
        hooks = [decoder[l].register_forward_hook(keep_layer(l)) for l in sorted(set(self.cfg.layers))]
        if self.cfg.keep_vision:
            hooks.append(self.model.model.visual.register_forward_hook(lambda mod, args, out: seen.append(out)))
        try:
            self.model(input_ids=full, attention_mask=full_mask, pixel_values_videos=pixel_values,
                       video_grid_thw=grid_thw, mm_token_type_ids=mm_full, use_cache=False)
        finally:
            for h in hooks:
                h.remove()
        vision = deepstack = None
        if seen:  # the tower's output (transformers splits it per video in place after the call)
            per_video = lambda x: torch.stack(list(x)) if isinstance(x, (tuple, list)) else x.reshape(b, -1, self.dim)  # noqa: E731
            vision = per_video(seen[-1].pooler_output)  # [B, S_vis, Dc]
            deepstack = torch.stack([per_video(f) for f in seen[-1].deepstack_features], dim=1)  # [B, K, S_vis, Dc]
        hs = torch.stack([layer_out[l] for l in self.cfg.layers], dim=1)  # [B, L, W+A, Dc]
        results = []
        for i in range(b):
            s0 = width - len(prompts[i])
            results.append(VLMOutput(
                enc=hs[i, :, s0:width], ar=hs[i, :, width:width + fed[i]],
                enc_ids=full[i, s0:width], ar_ids=full[i, width:width + fed[i]],
                text=self.tok.decode(text_ids[i, width:width + lengths[i]].tolist(), skip_special_tokens=False),
                vision=None if vision is None else vision[i], deepstack=None if deepstack is None else deepstack[i]))
        return results
