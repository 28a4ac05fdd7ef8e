"""Tiny critics whose best action is known in advance."""
import torch
from torch import nn


class QuadraticCritic(nn.Module):
    """``Q(s, a) = -||a - c(s)||^2`` with ``c(s) = s[..., :A]``: the argmax is the first A features."""

    def __init__(self, action_dim: int):
        super().__init__()
        self.action_dim = action_dim
        self.embed_calls = 0
        self.dummy = nn.Parameter(torch.zeros(()))  # a parameter, so it can live in a LossModule

    def scorer(self, observation, dtype=None):
        embedding = self.embed_state(observation)
        return lambda a: self.value_from_embedding(embedding, a).squeeze(-1)

    def embed_state(self, observation):
        self.embed_calls += 1
        return observation[..., : self.action_dim] + 0 * self.dummy

    def value_from_embedding(self, embedding, action):
        if action.dim() == embedding.dim() + 1:
            embedding = embedding.unsqueeze(-2)
        return -(action - embedding).pow(2).sum(-1, keepdim=True)

    def forward(self, observation, action):
        return self.value_from_embedding(self.embed_state(observation), action)
