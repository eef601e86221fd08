"""The LeRobot plugin contract: discovery, registration, factories, eval-style processor reload."""

import importlib.metadata
import subprocess
import sys

import torch
from helpers import make_tiny_policy, preprocess, tiny_config


def test_distribution_name_is_discoverable():
    dist = importlib.metadata.distribution("lerobot_policy_hiervla")
    name = dist.metadata["Name"]
    assert name == "lerobot_policy_hiervla"  # underscores: a hyphenated name is never imported by LeRobot
    assert name.startswith("lerobot_policy_")


def test_register_third_party_plugins_registers_hiervla():
    # A fresh interpreter: the registry must be filled by LeRobot's own discovery, not by our imports.
    code = (
        "import logging, sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "assert 'hiervla' not in PreTrainedConfig.get_known_choices()\n"
        "register_third_party_plugins()\n"
        "assert 'hiervla' in PreTrainedConfig.get_known_choices(), PreTrainedConfig.get_known_choices()\n"
        "assert 'lerobot_policy_hiervla' in sys.modules\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "print(get_policy_class('hiervla').__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "HierVLAPolicy"


def test_get_policy_class_and_processor_factory(tiny_vlm, tiny_dataset):
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_hiervla.modeling_hiervla import HierVLAPolicy
    from lerobot_hiervla.processor_hiervla import HierVLAInputCheckStep

    assert get_policy_class("hiervla") is HierVLAPolicy
    cfg = tiny_config(tiny_vlm)
    make_tiny_policy(cfg, tiny_dataset)  # fills input/output features like lerobot-train
    pre, post = make_pre_post_processors(cfg, dataset_stats=tiny_dataset.meta.stats)
    from lerobot.processor import TokenizerProcessorStep

    assert any(isinstance(s, HierVLAInputCheckStep) for s in pre.steps)
    assert any(isinstance(s, TokenizerProcessorStep) for s in pre.steps)
    assert [type(s).__name__ for s in post.steps] == ["UnnormalizerProcessorStep", "DeviceProcessorStep"]


def test_processors_reload_like_lerobot_eval(tiny_vlm, tiny_dataset, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    cfg = tiny_config(tiny_vlm)
    make_tiny_policy(cfg, tiny_dataset)
    pre, post = make_pre_post_processors(cfg, dataset_stats=tiny_dataset.meta.stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    # Exactly the overrides lerobot-eval passes (lerobot_eval.py): a missing step name would KeyError.
    pre2, post2 = make_pre_post_processors(
        cfg, pretrained_path=str(tmp_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"},
                                "rename_observations_processor": {"rename_map": {}}},
    )
    raw = torch.utils.data.default_collate([tiny_dataset[i] for i in (0, 40)])
    a, b = pre(dict(raw)), pre2(dict(raw))
    for key in ("observation.state", "observation.language.tokens", "observation.images.image"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    act = torch.randn(2, 7)
    torch.testing.assert_close(post(act), post2(act), rtol=0, atol=0)


def test_preprocessor_tokenises_task(tiny_vlm, tiny_dataset):
    cfg = tiny_config(tiny_vlm)
    make_tiny_policy(cfg, tiny_dataset)
    raw = torch.utils.data.default_collate([tiny_dataset[0], tiny_dataset[35]])
    batch = preprocess(cfg, tiny_dataset, raw)
    tokens = batch["observation.language.tokens"]
    assert tokens.shape == (2, cfg.tokenizer_max_length)
    assert not torch.equal(tokens[0], tokens[1])  # two different instructions
    assert "index" in batch  # kept for the future-state lookup


def test_cached_tokenizer_matches_lerobots_and_memoises(tiny_vlm):
    from lerobot.processor import TokenizerProcessorStep

    from lerobot_hiervla.processor_hiervla import CachedTokenizerStep

    kw = dict(tokenizer_name=str(tiny_vlm), max_length=16, padding="max_length", padding_side="right")
    cached, plain = CachedTokenizerStep(**kw), TokenizerProcessorStep(**kw)
    texts = ["put the bowl on the plate", "open the drawer"]
    first = cached._tokenize_text(texts)
    for key in ("input_ids", "attention_mask"):
        assert torch.equal(first[key], plain._tokenize_text(texts)[key])
    assert cached._tokenize_text(list(texts)) is first  # a repeat is a lookup, not a tokenisation
    assert cached._tokenize_text(texts[:1]) is not first
