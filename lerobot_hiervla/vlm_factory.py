"""Build SmolVLM-family VLM folders offline: the published SmolVLM2-500M architecture and a tiny one.

Nothing here downloads. A folder written by :func:`write_vlm_folder` holds `config.json` and a tokenizer
(plus weights when asked) and loads with `AutoModelForImageTextToText` / `AutoTokenizer` exactly like a
hub snapshot, so `HierVLAConfig.vlm_model_name` can point at it. Used by `make quickstart` (tiny VLM with
weights), the real-architecture test and the benchmarks (config only, random weights at real size).
"""

from __future__ import annotations

import json
from pathlib import Path

SMOLVLM2_500M_ID = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
SMOLVLM2_500M_IMAGE_TOKEN_ID = 49190


def smolvlm2_500m_config():
    """The published SmolVLM2-500M architecture (SigLIP 768-d x 12 @512/16, Llama 960-d x 32)."""
    from transformers import SmolVLMConfig

    return SmolVLMConfig(
        image_token_id=SMOLVLM2_500M_IMAGE_TOKEN_ID,
        scale_factor=4,
        pad_token_id=2,
        vision_config=dict(
            hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
            image_size=512, patch_size=16,
        ),
        text_config=dict(
            model_type="llama", hidden_size=960, intermediate_size=2560, num_hidden_layers=32,
            num_attention_heads=15, num_key_value_heads=5, head_dim=64, vocab_size=49280,
            rope_theta=100000.0, max_position_embeddings=8192, rms_norm_eps=1e-5, pad_token_id=2,
            tie_word_embeddings=False,
        ),
    )


def tiny_smolvlm_config(vocab_size: int = 272, image_token_id: int = 258):
    """A SmolVLM with the real classes at toy size: 64 px images, 16 image tokens each, 4 LM layers."""
    from transformers import SmolVLMConfig

    return SmolVLMConfig(
        image_token_id=image_token_id,
        scale_factor=2,
        pad_token_id=0,
        vision_config=dict(
            hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
            image_size=64, patch_size=8,
        ),
        text_config=dict(
            model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=4,
            num_attention_heads=4, num_key_value_heads=2, head_dim=16, vocab_size=vocab_size,
            max_position_embeddings=512, rms_norm_eps=1e-5, pad_token_id=0, tie_word_embeddings=False,
        ),
    )


def byte_level_tokenizer():
    """An offline tokenizer: 256 byte tokens + specials, no merges, wrapped as a fast tokenizer.

    Token ids: 0 <pad>, 1 <s>, 2 </s>, 3..258 the bytes... (see vocab below). Named tokens must go
    through `extra_special_tokens` to survive save/load (transformers 5).
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<s>", "</s>", "<unk>", "<image>", "<fake_token_around_image>",
                "<global-img>", "<end_of_utterance>"]
    byte_tokens = list(pre_tokenizers.ByteLevel.alphabet())
    byte_tokens.sort()
    vocab = {tok: i for i, tok in enumerate(specials + byte_tokens)}
    core = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    core.decoder = decoders.ByteLevel()
    return PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token="<pad>", bos_token="<s>", eos_token="</s>", unk_token="<unk>",
        extra_special_tokens={
            "image_token": "<image>", "fake_image_token": "<fake_token_around_image>",
            "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>",
        },
    )


def write_vlm_folder(path: str | Path, config, tokenizer, *, with_weights: bool, seed: int = 0) -> Path:
    """Write `config.json` + tokenizer (+ random-init weights when `with_weights`) to `path`.

    A config-only folder is for `HierVLAConfig(load_vlm_weights=False)`: the architecture is read from
    it and initialised at random (benchmarks, architecture tests). With weights, it is a complete local
    VLM that loads like a hub snapshot.
    """
    import torch
    from transformers import AutoModelForImageTextToText

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(path)
    if with_weights:
        torch.manual_seed(seed)
        model = AutoModelForImageTextToText.from_config(config)
        model.save_pretrained(path)
    else:
        config.save_pretrained(path)
    return path


def build_tiny_vlm(path: str | Path, seed: int = 0) -> Path:
    """A complete tiny SmolVLM folder (weights, config, byte-level tokenizer), made offline."""
    tokenizer = byte_level_tokenizer()
    image_token_id = tokenizer.convert_tokens_to_ids("<image>")
    config = tiny_smolvlm_config(vocab_size=len(tokenizer), image_token_id=image_token_id)
    return write_vlm_folder(path, config, tokenizer, with_weights=True, seed=seed)


def build_smolvlm2_500m_config_folder(path: str | Path) -> Path:
    """The real SmolVLM2-500M architecture as a config-only folder (random weights when built).

    The tokenizer is the offline byte-level one: the real vocabulary (49280) is kept in the model so
    every parameter has its published shape; the byte tokenizer only uses ids below 264.
    """
    return write_vlm_folder(path, smolvlm2_500m_config(), byte_level_tokenizer(), with_weights=False)


def describe(path: str | Path) -> dict:
    with open(Path(path) / "config.json") as f:
        return json.load(f)
