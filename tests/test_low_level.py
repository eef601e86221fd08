"""The low level's denoiser: prefix attention computes the conditioning once per call, with the same actions."""

import pytest
import torch
from helpers import make_tiny_policy, tiny_config, train_batch

from lerobot.policies.common.flow_matching import euler_integrate
from lerobot_hiervla.configuration_hiervla import HierVLAConfig
from lerobot_hiervla.low_level import FlowDenoiser, LowLevelPolicy

B, C, T, A, D = 3, 20, 10, 7, 64


def _denoiser(attention: str, seed: int = 0) -> FlowDenoiser:
    torch.manual_seed(seed)
    return FlowDenoiser(A, T, D, layers=3, heads=4, dropout=0.0, attention=attention).eval()


def _inputs(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, C, D, generator=g), torch.randn(B, T, A, generator=g), torch.rand(B, generator=g)


@torch.no_grad()
def test_cached_euler_step_equals_the_masked_full_sequence_forward():
    net = _denoiser("prefix")
    cond, x, t = _inputs()
    reference = net(cond, x, t)  # (B, T, A): the whole [cond | t | actions] sequence, prefix mask
    cached = net.forward_cached(net.prefix_cache(cond), x, t)
    torch.testing.assert_close(cached, reference, rtol=1e-5, atol=1e-5)
    # The cache does not depend on the actions: one cache serves every Euler step.
    cache = net.prefix_cache(cond)
    x2, t2 = torch.randn_like(x), torch.rand(B)
    torch.testing.assert_close(net.forward_cached(cache, x2, t2), net(cond, x2, t2), rtol=1e-5, atol=1e-5)


@torch.no_grad()
def test_prefix_conditioning_never_sees_the_actions_but_full_conditioning_does():
    cond, x, t = _inputs()
    for attention, should_change in (("prefix", False), ("full", True)):
        net = _denoiser(attention)
        seen = {}
        hook = net.blocks.layers[-1].register_forward_hook(lambda m, i, o: seen.__setitem__("h", o[:, :C]))
        net(cond, x, t)
        first = seen["h"].clone()
        net(cond, x + 1.0, t)
        hook.remove()
        changed = not torch.allclose(first, seen["h"], atol=1e-6)
        assert changed == should_change, attention
    with pytest.raises(RuntimeError, match="attention='prefix'"):
        _denoiser("full").prefix_cache(cond)


@pytest.mark.parametrize("attention", ["full", "prefix"])
@torch.no_grad()
def test_sampled_chunk_equals_euler_over_the_uncached_forward(attention):
    cfg = HierVLAConfig(low_level_dim=D, low_level_layers=2, low_level_heads=4, chunk_size=T,
                        low_level_attention=attention, device="cpu")
    torch.manual_seed(0)
    low = LowLevelPolicy(cfg, state_dim=11, action_dim=A).eval()
    cond = torch.randn(B, C, D)
    noise = torch.randn(B, T, A)
    chunk = low.sample(cond, noise=noise)
    reference = euler_integrate(lambda x, t: low.denoiser(cond, x, t), noise, cfg.num_denoise_steps)
    torch.testing.assert_close(chunk, reference, rtol=1e-5, atol=1e-5)


def test_prefix_low_level_trains(tiny_vlm, tiny_dataset, stage1_checkpoint):
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint), low_level_attention="prefix")
    policy = make_tiny_policy(cfg, tiny_dataset)
    batch = train_batch(cfg, tiny_dataset, [27, 28, 29, 3, 40])
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    losses = []
    for _ in range(30):
        torch.manual_seed(2)  # the same flow times and noise: the loss on a fixed problem must fall
        loss, logs = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(logs["flow_loss"])
    assert losses[-1] < 0.5 * losses[0]


def test_policy_with_prefix_attention_acts_as_with_the_uncached_denoiser(tiny_vlm, tiny_dataset, monkeypatch):
    from helpers import preprocess

    cfg = tiny_config(tiny_vlm, low_level_attention="prefix", chunk_size=4, n_action_steps=1)
    policy = make_tiny_policy(cfg, tiny_dataset).eval()
    batch = preprocess(cfg, tiny_dataset, torch.utils.data.default_collate([tiny_dataset[i] for i in (0, 40)]))
    obs = {k: v for k, v in batch.items() if k.startswith("observation")}

    def episode():
        policy.reset()
        return torch.stack([policy.select_action(dict(obs)) for _ in range(6)])  # (steps, B, A)

    cached = episode()
    low = policy.low_level
    monkeypatch.setattr(low, "sample", lambda cond, noise=None, denoiser=None: euler_integrate(
        lambda x, t: low.denoiser(cond, x, t), noise, cfg.num_denoise_steps))
    torch.testing.assert_close(episode(), cached, rtol=1e-5, atol=1e-5)  # same noise: the episode's own seed
