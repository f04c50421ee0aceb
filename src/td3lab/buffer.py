"""Replay buffer: preallocated tensors, uniform sampling from its own generator."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class ReplayBuffer:
    """A ring of `capacity` transitions, allocated once.

    Stores `terminated`, never `truncated`: a time-limit cut is not a terminal state, so
    its target still bootstraps from the next state. Actions are stored in the actor's
    [-1, 1] space.
    """

    def __init__(
        self, capacity: int, obs_dim: int, act_dim: int, device: torch.device, seed: int
    ) -> None:
        self.capacity = capacity
        self.device = device
        self.obs = torch.zeros((capacity, obs_dim), dtype=torch.float32, device=device)
        self.next_obs = torch.zeros((capacity, obs_dim), dtype=torch.float32, device=device)
        self.actions = torch.zeros((capacity, act_dim), dtype=torch.float32, device=device)
        self.rewards = torch.zeros(capacity, dtype=torch.float32, device=device)
        self.terminated = torch.zeros(capacity, dtype=torch.float32, device=device)
        self.pos = 0
        self.size = 0
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)
        # On the CPU, NumPy views of the same memory: `add` writes a row without a tensor
        # per field (15 µs -> 3 µs a step). The tensors stay the buffer; they are never
        # replaced (a checkpoint is loaded into them in place).
        self._rows = (
            tuple(t.numpy() for t in self.fields()) if torch.device(device).type == "cpu" else None
        )

    def fields(self) -> tuple[torch.Tensor, ...]:
        return (self.obs, self.actions, self.rewards, self.next_obs, self.terminated)

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        i = self.pos
        if self._rows is not None:
            o, a, r, n, t = self._rows
            o[i], a[i], r[i], n[i], t[i] = obs, action, reward, next_obs, terminated
            self.pos = (i + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)
            return
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.actions[i] = torch.as_tensor(action, dtype=torch.float32)
        self.rewards[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.terminated[i] = float(terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        idx = torch.randint(
            0, self.size, (batch_size,), device=self.device, generator=self.generator
        )
        # index_select, not t[idx]: the same rows, 5x faster for a 1M-row buffer on a CPU.
        return Batch(*(t.index_select(0, idx) for t in self.fields()))

    def __len__(self) -> int:
        return self.size
