"""Stage 2's weight average (ema_decay): its update rule, that it never trains, that actions come from it, and
that one checkpoint holds both the average and the live weights."""

import pytest
import torch
from helpers import make_tiny_policy, preprocess, tiny_config, train_batch

from lerobot_hiervla.ema import WARMUP

FRAMES = [0, 3, 17, 29, 30, 44, 61, 77, 90, 95, 110, 119]
AVERAGED = ("waypoint_decoder", "low_level")


def _trained_policy(tiny_vlm, tiny_dataset, stage1_checkpoint, steps, decay=0.5):
    """A stage-2 policy after `steps` AdamW steps (lr 1e-2, so live and average part visibly), and the average
    computed by hand from the live weights after every step."""
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint), ema_decay=decay)
    policy = make_tiny_policy(cfg, tiny_dataset)
    live = lambda: {f"{m}.{k}": v.detach().clone() for m in AVERAGED  # noqa: E731
                    for k, v in getattr(policy, m).state_dict().items()}
    expected = live()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    policy.train()
    for n in range(steps):
        loss, _ = policy.forward(train_batch(cfg, tiny_dataset, FRAMES))
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()  # what lerobot-train calls after each optimizer step
        d = min(decay, (1 + n) / (WARMUP + n))
        params = {f"{m}.{k}" for m in AVERAGED for k, _ in getattr(policy, m).named_parameters()}
        expected = {k: (d * expected[k] + (1 - d) * v) if k in params else v for k, v in live().items()}
    return cfg, policy, expected


def test_weight_average_follows_its_rule_and_never_trains(tiny_vlm, tiny_dataset, stage1_checkpoint):
    from safetensors.torch import load_file

    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint), ema_decay=0.5)
    fresh = make_tiny_policy(cfg, tiny_dataset)
    stage1 = load_file(str(stage1_checkpoint / "model.safetensors"))
    for k, v in fresh.weight_average["waypoint_decoder"].state_dict().items():  # starts at stage 1's decoder
        torch.testing.assert_close(v, stage1[f"waypoint_decoder.{k}"], rtol=0, atol=0)

    _, policy, expected = _trained_policy(tiny_vlm, tiny_dataset, stage1_checkpoint, steps=12)
    assert int(policy.weight_average.updates) == 12
    moved = 0
    for m in AVERAGED:
        shadow, live = policy.weight_average[m].state_dict(), getattr(policy, m).state_dict()
        for k, v in shadow.items():
            torch.testing.assert_close(v, expected[f"{m}.{k}"], rtol=1e-5, atol=1e-6, msg=f"{m}.{k}")
            moved += not torch.equal(v, live[k])
    assert moved > 10  # the average lags the live weights
    bn = [k for k in shadow if k.endswith("running_mean")]
    assert bn and all(torch.equal(shadow[k], live[k]) for k in bn)  # statistics copied, not averaged
    trainable = {id(p) for p in policy.get_optim_params()}
    averaged = list(policy.weight_average.parameters())
    assert averaged and not any(p.requires_grad or id(p) in trainable for p in averaged)
    assert policy.training and not policy.weight_average.shadow.training  # acting never moves its BN statistics
    policy.eval()
    before = {k: v.clone() for k, v in policy.weight_average.state_dict().items()}
    policy.update()  # outside training: nothing moves
    assert all(torch.equal(v, before[k]) for k, v in policy.weight_average.state_dict().items())


def test_actions_come_from_the_average_and_one_checkpoint_holds_both(tiny_vlm, tiny_dataset, stage1_checkpoint,
                                                                     tmp_path):
    from lerobot.configs import PreTrainedConfig

    from lerobot_hiervla.modeling_hiervla import HierVLAPolicy

    cfg, policy, _ = _trained_policy(tiny_vlm, tiny_dataset, stage1_checkpoint, steps=4)
    policy.eval().save_pretrained(tmp_path / "ckpt")
    loaded = HierVLAPolicy.from_pretrained(tmp_path / "ckpt")
    a, b = policy.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and "weight_average.updates" in a
    assert all(torch.equal(a[k], b[k]) for k in a)

    batch = preprocess(cfg, tiny_dataset, torch.utils.data.default_collate([tiny_dataset[i] for i in [5, 60]]))
    obs = {k: v for k, v in batch.items() if k.startswith("observation")}

    def act(p):
        p.eval().reset()
        torch.manual_seed(3)
        return p.select_action(obs)

    live_cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt")
    live_cfg.act_with_ema = False
    live = HierVLAPolicy.from_pretrained(tmp_path / "ckpt", config=live_cfg)
    with_average = act(loaded)
    assert not torch.allclose(with_average, act(live))  # the two weights act differently ...
    for m in AVERAGED:  # ... and the live policy given the average's weights acts exactly as the average
        getattr(live, m).load_state_dict(live.weight_average[m].state_dict())
    assert torch.equal(act(live), with_average)


def test_ema_decay_is_validated():
    from lerobot_hiervla.configuration_hiervla import HierVLAConfig

    with pytest.raises(ValueError, match=r"ema_decay=1.0 must be in \[0, 1\)"):
        HierVLAConfig(stage="control", skill_checkpoint="stage1/pretrained_model", ema_decay=1.0)
    with pytest.raises(ValueError, match="ema_decay=0.99 .*stage='skill'.*--policy.ema_decay=0"):
        HierVLAConfig(stage="skill", ema_decay=0.99)


def test_stage2_keeps_and_acts_with_the_average_by_default(tiny_vlm, tiny_dataset, stage1_checkpoint, tmp_path):
    from lerobot.configs import PreTrainedConfig

    from lerobot_hiervla.configuration_hiervla import STAGE2_EMA_DECAY, HierVLAConfig

    assert HierVLAConfig(stage="skill").ema_decay == 0.0  # stage 1 trains the high level: nothing to average
    assert HierVLAConfig(stage="joint", skill_horizon=1).ema_decay == 0.0
    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint))
    assert cfg.ema_decay == STAGE2_EMA_DECAY == 0.999 and cfg.act_with_ema
    policy = make_tiny_policy(cfg, tiny_dataset)
    assert policy.weight_average is not None and policy.weight_average.decay == 0.999
    decoder, low_level = policy.acting_modules()
    assert decoder is policy.weight_average["waypoint_decoder"] and low_level is policy.weight_average["low_level"]
    cfg._save_pretrained(tmp_path)  # the checkpoint records the value it trained with, not "default"
    assert PreTrainedConfig.from_pretrained(tmp_path).ema_decay == 0.999

    off = make_tiny_policy(tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint),
                                       ema_decay=0.0), tiny_dataset)
    assert off.weight_average is None and off.acting_modules() == (off.waypoint_decoder, off.low_level)


def test_a_checkpoint_saved_before_the_field_loads_without_an_average(tiny_vlm, tiny_dataset, stage1_checkpoint,
                                                                      tmp_path):
    """A stage-2 checkpoint whose config.json has no `ema_decay` trained without an average; the field's
    default must not make its (strict) load look for one."""
    import json

    from lerobot_hiervla.modeling_hiervla import HierVLAPolicy

    cfg = tiny_config(tiny_vlm, stage="control", skill_checkpoint=str(stage1_checkpoint), ema_decay=0.0)
    policy = make_tiny_policy(cfg, tiny_dataset)
    policy.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    del saved["ema_decay"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    loaded = HierVLAPolicy.from_pretrained(tmp_path)
    assert loaded.config.ema_decay == 0.0 and loaded.weight_average is None
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in loaded.state_dict().items())
    with pytest.raises(RuntimeError, match="weight_average"):  # a checkpoint that claims one must hold it
        saved["ema_decay"] = 0.999
        (tmp_path / "config.json").write_text(json.dumps(saved))
        HierVLAPolicy.from_pretrained(tmp_path)
