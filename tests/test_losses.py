"""The skill-space objective against direct computations, and its gradient's direction."""

import math

import torch
import torch.nn.functional as F

from lerobot_hiervla.losses import masked_flow_loss, trajectory_similarity, waypoint_losses, weighted_snn_loss


def direct_snn(z, w, temperature):
    b = z.shape[0]
    total = 0.0
    for i in range(b):
        num = sum(float(w[i, j]) * math.exp(-float(((z[i] - z[j]) ** 2).sum()) / temperature)
                  for j in range(b) if j != i)
        den = sum(math.exp(-float(((z[i] - z[k]) ** 2).sum()) / temperature) for k in range(b) if k != i)
        total += -math.log(num / den)
    return total / b


def test_snn_matches_direct_computation():
    torch.manual_seed(0)
    z = F.normalize(torch.randn(6, 5), dim=-1)
    w = torch.rand(6, 6)
    for temperature in (0.1, 0.5, 2.0):
        assert abs(float(weighted_snn_loss(z, w, temperature)) - direct_snn(z, w, temperature)) < 1e-4


def test_snn_binary_weights_is_classic_snn_and_nonnegative():
    torch.manual_seed(1)
    z = F.normalize(torch.randn(8, 4), dim=-1)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    w = (labels[:, None] == labels[None]).float()
    loss = weighted_snn_loss(z, w, 0.3)
    assert float(loss) >= 0
    assert abs(float(loss) - direct_snn(z, w, 0.3)) < 1e-4


def test_trajectory_similarity_values():
    base = torch.zeros(1, 10, 8)
    futures = torch.cat([base, base + 0.01, base + 1.0], dim=0)  # (3, H, S)
    w = trajectory_similarity(futures, bandwidth=0.5)
    assert w.shape == (3, 3)
    torch.testing.assert_close(torch.diagonal(w), torch.ones(3))
    assert w[0, 1] > 0.99 and w[0, 2] < w[0, 1]
    torch.testing.assert_close(w[0, 2], torch.exp(torch.tensor(-1.0 / 0.5)))
    torch.testing.assert_close(w, w.T)


def test_trajectory_similarity_counts_every_step_in_displacement_units():
    a = torch.zeros(2, 4, 2)
    a[1, 2:, 0] = 1.0  # differs only over the last two steps (e.g. one future rests past its episode end)
    w = trajectory_similarity(a, 1.0)
    torch.testing.assert_close(w[0, 1], torch.exp(torch.tensor(-(2 * 1.0) / 8)))  # mean over 4 steps x 2 dims
    scaled = trajectory_similarity(a, 1.0, scale=torch.tensor([0.5, 1.0]))  # gap of 1 = 2 displacement units
    torch.testing.assert_close(scaled[0, 1], torch.exp(torch.tensor(-(2 * 4.0) / 8)))


def test_snn_gradient_pulls_similar_futures_together():
    torch.manual_seed(0)
    futures = torch.zeros(4, 10, 3)
    futures[0:2] = torch.linspace(0, 1, 10)[None, :, None]  # samples 0 and 1 move the same way
    futures[2:4] = -torch.linspace(0, 1, 10)[None, :, None]  # 2 and 3 move the opposite way
    futures[1] += 0.02
    futures[3] += 0.02
    w = trajectory_similarity(futures, bandwidth=0.1)
    raw = torch.randn(4, 6, requires_grad=True)
    opt = torch.optim.SGD([raw], lr=0.5)

    def dist(z, i, j):
        return float(((z[i] - z[j]) ** 2).sum())

    z0 = F.normalize(raw, dim=-1).detach()
    for _ in range(50):
        loss = weighted_snn_loss(F.normalize(raw, dim=-1), w, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
    z1 = F.normalize(raw, dim=-1).detach()
    assert dist(z1, 0, 1) < dist(z0, 0, 1) and dist(z1, 2, 3) < dist(z0, 2, 3)
    assert dist(z1, 0, 2) > dist(z1, 0, 1) and dist(z1, 1, 3) > dist(z1, 2, 3)


def test_waypoint_losses_split_pose_and_gripper():
    pred = torch.zeros(2, 2, 8)
    target = torch.zeros(2, 2, 8)
    target[..., :6] = 1.0
    pose, grip = waypoint_losses(pred, target, pose_dims=6)
    assert float(pose) == 1.0 and float(grip) == 0.0


def test_padded_actions_do_not_move_the_flow_loss():
    torch.manual_seed(0)
    pred, target = torch.randn(3, 10, 7), torch.randn(3, 10, 7)
    pad = torch.zeros(3, 10, dtype=torch.bool)
    pad[:, 6:] = True
    garbage = target.clone()
    garbage[:, 6:] = 1e3
    a = masked_flow_loss(pred, target, pad)
    b = masked_flow_loss(pred, garbage, pad)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(masked_flow_loss(pred, target, None), masked_flow_loss(pred, garbage, None))
