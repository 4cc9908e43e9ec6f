"""Real-size configs of both models (random weights), one Physion sample at the paper's protocol:
proves the store's shapes at paper scale and reports the build's peak memory. `-m slow` only."""

from __future__ import annotations

import json
import resource
import subprocess
import sys

import numpy as np
import pytest

from thinkjepa_cache.formats.video import write_mp4
from thinkjepa_cache.store import Store

pytestmark = pytest.mark.integration


def qwen3vl_2b_config(vocab: dict[str, int]):
    """Qwen3-VL-2B-Thinking's architecture (REFERENCE section 1) around the local tokenizer's ids."""
    from transformers import Qwen3VLConfig

    return Qwen3VLConfig(
        text_config=dict(vocab_size=151936, hidden_size=2048, intermediate_size=6144, num_hidden_layers=28,
                         num_attention_heads=16, num_key_value_heads=8, head_dim=128, max_position_embeddings=262144,
                         rope_parameters={"rope_type": "default", "rope_theta": 5000000.0, "mrope_section": [24, 20, 20],
                                          "mrope_interleaved": True},
                         pad_token_id=vocab["<|endoftext|>"], eos_token_id=vocab["<|im_end|>"]),
        vision_config=dict(depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, patch_size=16,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=2048,
                           num_position_embeddings=2304, deepstack_visual_indexes=[5, 11, 17]),
        image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
        vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
        eos_token_id=vocab["<|im_end|>"], pad_token_id=vocab["<|endoftext|>"], tie_word_embeddings=True,
    )


@pytest.mark.slow
def test_one_sample_at_paper_scale(tmp_path):
    import torch
    from transformers import Qwen3VLForConditionalGeneration, VJEPA2Config, VJEPA2Model

    from thinkjepa_cache.encoders.tiny import build_tokenizer

    models = tmp_path / "models"
    torch.manual_seed(0)
    vj = VJEPA2Model(VJEPA2Config())  # the defaults are ViT-L: 24 x 1024, 16 heads, crop 256, tubelet 2
    assert (vj.config.hidden_size, vj.config.num_hidden_layers, vj.config.crop_size) == (1024, 24, 256)
    vj.save_pretrained(models / "vjepa")
    del vj
    tok = build_tokenizer(models / "vlm")
    torch.manual_seed(1)
    qw = Qwen3VLForConditionalGeneration._from_config(qwen3vl_2b_config(tok.get_vocab()), dtype=torch.bfloat16)
    n_params = sum(p.numel() for p in qw.parameters())
    assert 1.5e9 < n_params < 2.5e9, n_params
    qw.save_pretrained(models / "vlm")
    del qw

    root = tmp_path / "physion"
    frames = np.random.default_rng(0).integers(0, 255, (64, 256, 256, 3), dtype=np.uint8)
    (root / "Collide" / "mp4s-redyellow").mkdir(parents=True)
    write_mp4(root / "Collide" / "mp4s-redyellow" / "trial_0000_img.mp4", frames, 30)
    (root / "labels.csv").write_text(",ground truth outcome\ntrial_0000,True\n")
    (root / "manifest.jsonl").write_text(json.dumps({"sample_id": "Collide/trial_0000", "split": "test",
                                                      "video": "Collide/mp4s-redyellow/trial_0000_img.mp4", "label": 1}) + "\n")
    store = tmp_path / "paper.zarr"
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    proc = subprocess.run([sys.executable, "-m", "thinkjepa_cache", "build", "--dataset", "physion", "--root", str(root),
                           "--manifest", str(root / "manifest.jsonl"), "--models", str(models), "--store", str(store),
                           "--dtype", "bfloat16", "--decode-workers", "0", "--no-progress"], capture_output=True, text=True)
    peak_gib = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 2**20
    assert proc.returncode == 0, proc.stderr[-3000:]
    st = Store.open(store)
    assert st.shape("vjepa/past") == (1, 16, 256, 1024)  # 32 frames -> 16 tubelets x 256 patches
    assert st.shape("vjepa/future") == (1, 16, 256, 1024)
    assert st.shape("vlm/enc") == (1, 8, 1536, 2048) and st.shape("vlm/ar") == (1, 8, 16, 2048)
    n_enc = int(st.read("vlm/enc_len", 0))
    assert 1000 < n_enc <= 1536  # 16 temporal groups x 64 merged tokens + text (about 1166 in the release)
    ids = st.read("vlm/enc_ids", 0)[:n_enc]
    assert int((ids == json.loads((models / "vlm" / "config.json").read_text())["video_token_id"]).sum()) == 16 * 64
    assert np.isfinite(st.read("vlm/enc", 0)[:, :n_enc]).all() and np.isfinite(st.read("vjepa/past", 0)).all()
    print(f"\npaper-scale build of one sample: peak memory {peak_gib:.1f} GiB (RSS), VLM prefill {n_enc} tokens, "
          f"{n_params / 1e9:.2f}B VLM parameters")
    assert peak_gib < 20
