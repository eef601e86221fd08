"""The robot state as HierVLA's modules see it: a continuous rotation, normalised by the policy itself.

LIBERO's `observation.state` is (EEF xyz, EEF axis-angle, 2 gripper joints). An axis-angle vector is
a poor space to compare or regress in: a top-down gripper sits near angle pi, where one orientation has
two vectors (axis * pi and -axis * pi), and a sign flip of the quaternion between frames makes the
vector jump by up to 2 pi while the hand barely turns. So every state HierVLA uses — the current state,
the EEF history, the future states behind the trajectory similarity and the waypoint targets — is mapped
from the raw state to

    features = [(xyz - c_pos) / s_pos,  (rot6d - c_rot) / s_rot,  (rest - c_rest) / s_rest]   (..., S + 3)

with rot6d the first two columns of the rotation matrix (continuous and one-to-one; Zhou et al. 2019).
Differences of features (waypoint minus current state, future minus current) are then continuous too.

The centres and scales are fitted once on the training dataset's states (mean and std, with floors so a
nearly constant dimension — a top-down hand's rotation — is not blown up into noise) and saved with the
policy: training and inference normalise with the same numbers, whatever the dataset's own statistics
are, so the preprocessor leaves `observation.state` raw (normalisation mode IDENTITY).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

POSITION_SCALE_FLOOR = 0.01  # 1 cm: position dims that barely move are not amplified past this
ROTATION_SCALE_FLOOR = 0.1  # rot6d entries; 0.1 ~ a 6 deg turn counts as one unit at most
OTHER_SCALE_FLOOR = 1e-3  # gripper joints (m) and any other state dims
ROTATION_MODES = ("axis_angle", "none")


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula. (..., 3) axis * angle (rad) -> (..., 3, 3) rotation matrices."""
    angle = axis_angle.norm(dim=-1, keepdim=True)  # (..., 1)
    small = angle < 1e-8
    axis = axis_angle / torch.where(small, torch.ones_like(angle), angle)  # (..., 3); any axis at angle 0
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).view(*axis.shape[:-1], 3, 3)
    sin, cos = torch.sin(angle)[..., None], torch.cos(angle)[..., None]  # (..., 1, 1)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + sin * k + (1 - cos) * (k @ k)


def matrix_to_rot6d(matrix: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns, stacked."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


class StateFeatures(nn.Module):
    """Raw state (..., S) -> normalised continuous features (..., F); F = S + 3 with an axis-angle.

    Args:
        state_dim: S.
        pose_dims: how many leading state dims are the EEF pose (LIBERO: 6 = xyz + axis-angle).
        rotation: "axis_angle" (dims 3:6 of the pose are an axis-angle vector) or "none" (every dim is
            treated as Euclidean, for robots whose state has no rotation vector).
    """

    def __init__(self, state_dim: int, pose_dims: int, rotation: str = "axis_angle"):
        super().__init__()
        if rotation not in ROTATION_MODES:
            raise ValueError(f"state_rotation={rotation!r}; choose one of {ROTATION_MODES}.")
        if rotation == "axis_angle" and pose_dims != 6:
            raise ValueError(
                f"state_rotation='axis_angle' needs eef_pose_dims=6 (xyz + axis-angle), got {pose_dims}; "
                "set --policy.state_rotation=none for a state without an axis-angle orientation."
            )
        self.state_dim, self.rotation = state_dim, rotation
        self.raw_pose_dims = pose_dims
        self.pose_dims = pose_dims + 3 if rotation == "axis_angle" else pose_dims  # pose features
        self.dim = state_dim + 3 if rotation == "axis_angle" else state_dim
        self.register_buffer("center", torch.zeros(self.dim))
        self.register_buffer("scale", torch.ones(self.dim))
        self.register_buffer("fitted", torch.tensor(False))

    def unnormalised(self, raw: Tensor) -> Tensor:
        """(..., S) -> (..., F) continuous features before centring and scaling."""
        raw = raw.float()
        if self.rotation == "none":
            return raw
        rot6d = matrix_to_rot6d(axis_angle_to_matrix(raw[..., 3:6]))  # (..., 6)
        return torch.cat([raw[..., :3], rot6d, raw[..., 6:]], dim=-1)

    def floors(self) -> Tensor:
        floors = torch.full((self.dim,), OTHER_SCALE_FLOOR)
        if self.rotation == "axis_angle":
            floors[:3] = POSITION_SCALE_FLOOR
            floors[3:9] = ROTATION_SCALE_FLOOR
        return floors

    @torch.no_grad()
    def fit(self, raw_states: Tensor) -> None:
        """Centres = mean, scales = max(std, floor), over (N, S) raw states of the training data."""
        if raw_states.ndim != 2 or raw_states.shape[-1] != self.state_dim or len(raw_states) < 1:
            raise ValueError(f"fit needs (N, {self.state_dim}) raw states, got {tuple(raw_states.shape)}.")
        feats = self.unnormalised(raw_states.double().float())
        self.center.copy_(feats.mean(0))
        std = feats.std(0, unbiased=False) if len(feats) > 1 else torch.zeros(self.dim)
        self.scale.copy_(torch.maximum(std, self.floors()))
        self.fitted.fill_(True)

    def forward(self, raw: Tensor) -> Tensor:
        """(..., S) raw states -> (..., F) normalised features, on the buffers' device."""
        return (self.unnormalised(raw.to(self.center.device)) - self.center) / self.scale
