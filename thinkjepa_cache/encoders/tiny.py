"""Tiny random-initialised V-JEPA 2 and Qwen3-VL of the real architectures, saved as ordinary model folders.

They are loaded back through the same `from_pretrained` path as the paper checkpoints, which makes
the whole pipeline run offline. The VLM keeps the paper model's 28 decoder layers (narrow), so the
pyramid layer list {0, 4, ..., 27} means the same thing for both. Made once, seeded, deterministic.

The tiny V-JEPA's patch filters are random but spatially smooth (each filter low-passed by a Gaussian,
`PATCH_FILTER_SIGMA` pixels), as a trained ViT's first-layer filters are: with i.i.d. pixel weights an
object moving two pixels inside a patch moves the patch's latent in a direction that is a high-frequency
function of where it was, and no predictor learns the pusher's dynamics from it (docs/planning.md,
"What carries motion").
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from ..infra.version import __version__

SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                  "<|image_pad|>", "<|video_pad|>", "<think>", "</think>"]

# The chat template shape of Qwen3-VL Thinking for one user turn: video placeholder, then text;
# the generation prompt opens the assistant turn with <think>.
CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for item in message['content'] %}{% if item['type'] == 'video' %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n<think>\n{% endif %}"
)

_CORPUS = [
    "Describe this video.", "The red object moves toward the yellow object and hits it.",
    "A ball rolls across the floor, stops, falls, slides, topples and bounces.",
    "seconds 0123456789 . < > the a an of on in to and is are was it this that with",
    "Dominoes fall one after another; a tower of blocks is unstable; a container holds a ball.",
]


# What the tiny models are made by: a folder made by another recipe is made again (READY.json records it).
TINY_RECIPE = 2  # 2: smooth patch filters
PATCH_FILTER_SIGMA = 4.0  # pixels


def tiny_home() -> Path:
    """Where tiny models live: $THINKJEPA_HOME/tiny-models/<version>, default ~/.cache/thinkjepa."""
    base = Path(os.environ.get("THINKJEPA_HOME", Path.home() / ".cache" / "thinkjepa"))
    return base / "tiny-models" / __version__


def build_tokenizer(out: Path):
    """A byte-level BPE with Qwen's special tokens, saved like a real Qwen tokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import Qwen2TokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=512, special_tokens=SPECIAL_TOKENS, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(_CORPUS * 20, trainer)
    hf = Qwen2TokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    hf.chat_template = CHAT_TEMPLATE
    hf.save_pretrained(out)
    return hf


def tiny_vjepa_config(crop_size: int = 64, patch_size: int = 16):
    from transformers import VJEPA2Config

    return VJEPA2Config(crop_size=crop_size, frames_per_clip=16, patch_size=patch_size, tubelet_size=2, hidden_size=96,
                        num_attention_heads=4, num_hidden_layers=2, mlp_ratio=2.0, pred_hidden_size=32,
                        pred_num_attention_heads=2, pred_num_hidden_layers=1, pred_num_mask_tokens=2)


def tiny_qwen_config(vocab: dict[str, int], hidden: int = 64, layers: int = 28):
    from transformers import Qwen3VLConfig

    return Qwen3VLConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=hidden // 4, max_position_embeddings=4096,
                         rope_parameters={"rope_type": "default", "rope_theta": 5000000.0, "mrope_section": [2, 3, 3],
                                          "mrope_interleaved": True},
                         pad_token_id=vocab["<|endoftext|>"], eos_token_id=vocab["<|im_end|>"]),
        vision_config=dict(depth=3, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=16, spatial_merge_size=2,
                           temporal_patch_size=2, out_hidden_size=hidden, num_position_embeddings=64,
                           deepstack_visual_indexes=[0, 1, 2]),
        image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
        vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
        eos_token_id=vocab["<|im_end|>"], pad_token_id=vocab["<|endoftext|>"], tie_word_embeddings=False,
    )


def smooth_patch_filters(model, sigma: float) -> None:
    """Low-pass each of V-JEPA 2's patch filters over its pixels (a separable Gaussian, edges replicated), keeping
    the filters' overall standard deviation: still random weights, now a smooth function of position."""
    w = model.encoder.embeddings.patch_embeddings.proj.weight  # [D, 3, tubelet, p, p]
    r = max(1, int(3 * sigma))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    g = torch.exp(-x**2 / (2 * sigma**2))
    g = g / g.sum()
    with torch.no_grad():
        v = w.reshape(-1, 1, *w.shape[-2:]).float()  # [D*3*tubelet, 1, p, p]
        v = torch.nn.functional.conv2d(torch.nn.functional.pad(v, (r, r, 0, 0), mode="replicate"), g.view(1, 1, 1, -1))
        v = torch.nn.functional.conv2d(torch.nn.functional.pad(v, (0, 0, r, r), mode="replicate"), g.view(1, 1, -1, 1))
        w.copy_((v * (w.std() / v.std())).reshape(w.shape))


def _recipe(marker: Path):
    """The recipe a READY.json records (None for one that is not a JSON object: that folder is made again)."""
    try:
        doc = json.loads(marker.read_text())
    except ValueError:
        return None
    return doc.get("recipe") if isinstance(doc, dict) else None


def tiny_vjepa(sigma: float = PATCH_FILTER_SIGMA, crop_size: int = 64, patch_size: int = 16):
    """The tiny V-JEPA 2 as make_tiny_models saves it (seed 0, patch filters low-passed by `sigma` pixels;
    0: the i.i.d. filters of a plain initialisation, for comparison); another crop or patch size for a probe."""
    from transformers import VJEPA2Model

    torch.manual_seed(0)
    model = VJEPA2Model(tiny_vjepa_config(crop_size, patch_size))
    if sigma > 0:
        smooth_patch_filters(model, sigma)
    return model


def make_tiny_models(root: Path | None = None, force: bool = False) -> tuple[Path, Path]:
    """Create (once) and return the folders of the tiny V-JEPA 2 and Qwen3-VL checkpoints."""
    from transformers import Qwen3VLForConditionalGeneration
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()

    root = Path(root) if root else tiny_home()
    vj, qw = root / "vjepa2-tiny", root / "qwen3vl-tiny"
    marker = root / "READY.json"
    if marker.is_file() and not force and _recipe(marker) == TINY_RECIPE:
        return vj, qw
    tmp = root.with_name(root.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    tiny_vjepa().save_pretrained(tmp / vj.name)
    tok = build_tokenizer(tmp / qw.name)
    torch.manual_seed(1)
    Qwen3VLForConditionalGeneration(tiny_qwen_config(tok.get_vocab())).save_pretrained(tmp / qw.name)
    (tmp / "READY.json").write_text(json.dumps({"thinkjepa": __version__, "recipe": TINY_RECIPE, "vjepa": vj.name, "vlm": qw.name}) + "\n")
    if root.exists():
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.replace(tmp, root)
    except OSError:  # another process made them first
        shutil.rmtree(tmp, ignore_errors=True)
    return vj, qw
