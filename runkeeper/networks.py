"""The shared backbones of Sec. IV-D: MLP [256, 256] ReLU for RAM / low-dimensional inputs, and the
CNN conv(32, 8x8/4) -> conv(64, 4x4/2) -> conv(64, 3x3/1) -> FC-512 for images.  Every algorithm
builds its heads on ``encoder(obs_space, kind)`` so that all methods share one backbone per task;
``ActorCritic`` is the backbone with linear policy and value heads that A2C, PPO and RND-PPO share.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
from gymnasium import spaces


def layer_init(layer: nn.Module, std: float = float(np.sqrt(2)), bias: float = 0.0) -> nn.Module:
    """Orthogonal weights with gain ``std`` and constant bias (the usual PPO/A2C initialisation)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


class Flatten01(nn.Module):
    """Flatten the observation; uint8 inputs (RAM, boards) are scaled to [0, 1]."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], -1).float() * self.scale


class MLPEncoder(nn.Module):
    def __init__(self, obs_space: spaces.Box, hidden=(256, 256), ortho: bool = True):
        super().__init__()
        scale = 1.0 / 255.0 if obs_space.dtype == np.uint8 else 1.0
        layers: list[nn.Module] = [Flatten01(scale)]
        d = int(np.prod(obs_space.shape))
        for h in hidden:
            lin = nn.Linear(d, h)
            layers += [layer_init(lin) if ortho else lin, nn.ReLU()]
            d = h
        self.net = nn.Sequential(*layers)
        self.out_dim = d

    def forward(self, x):
        return self.net(x)


class CNNEncoder(nn.Module):
    """HWC uint8 images -> 512 features.  Inputs must be at least 36 x 36 pixels."""

    def __init__(self, obs_space: spaces.Box, ortho: bool = True):
        super().__init__()
        h, w, c = obs_space.shape
        if min(h, w) < 36:
            raise ValueError(f"CNN backbone needs images of at least 36x36 pixels, got {h}x{w}; use the MLP")
        init = layer_init if ortho else (lambda m, *a, **k: m)
        self.conv = nn.Sequential(
            init(nn.Conv2d(c, 32, 8, stride=4)), nn.ReLU(),
            init(nn.Conv2d(32, 64, 4, stride=2)), nn.ReLU(),
            init(nn.Conv2d(64, 64, 3, stride=1)), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n = self.conv(torch.zeros(1, c, h, w)).shape[1]
        self.fc = nn.Sequential(init(nn.Linear(n, 512)), nn.ReLU())
        self.out_dim = 512

    def forward(self, x):
        x = x.permute(0, 3, 1, 2).float() / 255.0
        return self.fc(self.conv(x))


def encoder(obs_space: spaces.Space, kind: str, ortho: bool = True) -> nn.Module:
    """The backbone of Sec. IV-D for this observation space; ``kind`` is the task's ``network``."""
    if not isinstance(obs_space, spaces.Box):
        raise ValueError(f"observation space {obs_space} is not a Box; wrap the env to give arrays")
    if kind == "cnn":
        return CNNEncoder(obs_space, ortho)
    return MLPEncoder(obs_space, ortho=ortho)


class ActorCritic(nn.Module):
    """Backbone -> a policy head and ``value_heads`` value heads (Sec. IV-D: "linear heads (pi/V)").

    Discrete actions: the policy head gives logits.  Continuous: it gives the Gaussian mean, and a
    state-independent ``log_std`` parameter the spread.  Orthogonal init with the usual gains
    (sqrt 2 in the body, 0.01 for the policy head, 1 for the value head).
    """

    def __init__(self, obs_space: spaces.Box, action_space: spaces.Space, network: str, value_heads: int = 1):
        super().__init__()
        self.body = encoder(obs_space, network)
        self.discrete = isinstance(action_space, spaces.Discrete)
        n_out = int(action_space.n) if self.discrete else int(np.prod(action_space.shape))
        self.actor = layer_init(nn.Linear(self.body.out_dim, n_out), std=0.01)
        self.critic = layer_init(nn.Linear(self.body.out_dim, value_heads), std=1.0)
        self.value_heads = value_heads
        if not self.discrete:
            self.log_std = nn.Parameter(torch.zeros(n_out))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits or Gaussian mean ``[B, A]``, value ``[B]`` or ``[B, value_heads]``)."""
        h = self.body(obs)
        v = self.critic(h)
        return self.actor(h), (v.squeeze(-1) if self.value_heads == 1 else v)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)[1]

    def dist(self, head: torch.Tensor) -> torch.distributions.Distribution:
        """pi_theta(.|s) from the policy head's output, without torch's argument validation: a NaN
        weight then shows up as a non-finite loss, which the guard names, not as a ValueError."""
        if self.discrete:
            return torch.distributions.Categorical(logits=head, validate_args=False)
        std = self.log_std.expand_as(head).exp()
        return torch.distributions.Independent(torch.distributions.Normal(head, std, validate_args=False), 1,
                                               validate_args=False)

    def greedy(self, action_space: spaces.Space, device):
        """The evaluation policy (Sec. V-C): argmax of the logits, or the Gaussian mean; no prior."""
        from runkeeper.envs import env_action, obs_tensor

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                head, _ = self(obs_tensor(obs, device))
            return head.argmax(-1).cpu().numpy() if self.discrete else env_action(head, action_space)
        return act
