"""Replay buffer: preallocated tensors, uniform sampling from its own generator."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from td3lab.algo.td3 import Batch
from td3lab.checks import check_generator, is_count, need

FIELDS = Batch._fields  # one row of the buffer: what a batch holds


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
        # On the CPU, NumPy views of the same memory: `add` writes a row without making a
        # tensor per field. The tensors stay the buffer; they are never replaced (a
        # checkpoint is loaded into them in place).
        self._rows = (
            tuple(t.numpy() for t in self.fields()) if torch.device(device).type == "cpu" else None
        )

    def fields(self) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, name) for name in FIELDS)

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
        # index_select, not t[idx]: the same rows, several times faster from a large buffer.
        return Batch(*(t.index_select(0, idx) for t in self.fields()))

    def __len__(self) -> int:
        return self.size

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions (the filled rows only), the write position and the
        sampling generator."""
        n = self.size
        return {
            **{name: getattr(self, name)[:n] for name in FIELDS},
            "pos": self.pos,
            "generator": self.generator.get_state(),
        }

    def check_state_dict(
        self,
        state: Any,
        size: int | None = None,
        pos: int | None = None,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """`state` against this buffer: names, shapes, dtypes, finite values, actions in
        [-1, 1], terminated 0 or 1, a position the fill allows and, given `size` and `pos`,
        the loop's; given `bounds` (the observation space's low and high), observations
        within them where they are finite; a generator state the sampler can take."""
        need(
            isinstance(state, dict) and set(state) == {*FIELDS, "pos", "generator"},
            "replay buffer state is not td3lab's",
        )
        n = self._check_tensors(state)
        need(
            bool((state["actions"].abs() <= 1).all()),
            "buffer.actions holds actions outside [-1, 1]",
        )
        if bounds is not None:
            _check_observations(state, bounds)
        terminated = state["terminated"]
        need(
            bool(((terminated == 0) | (terminated == 1)).all()),
            "buffer.terminated is not 0 or 1",
        )
        self._check_position(state["pos"], n, size, pos)
        check_generator(state["generator"], self.generator, "the buffer's generator")

    def _check_tensors(self, state: dict[str, Any]) -> int:
        """Every field a finite tensor of this buffer's shape and dtype, with as many rows
        as `obs`, at most the capacity; returns that number of rows."""
        first = state["obs"]
        need(
            isinstance(first, torch.Tensor) and first.dim() >= 1,
            "buffer.obs is not a tensor",
        )
        n = first.shape[0]
        need(
            n <= self.capacity,
            f"the buffer holds {n} rows, more than its {self.capacity}",
        )
        for name in FIELDS:
            t, like = state[name], getattr(self, name)
            shape = (n, *like.shape[1:])
            need(
                isinstance(t, torch.Tensor) and tuple(t.shape) == shape and t.dtype == like.dtype,
                f"buffer.{name} is not {shape} {like.dtype}",
            )
            need(
                bool(torch.isfinite(t).all()),
                f"buffer.{name} holds NaN or infinite values",
            )
        return n

    def _check_position(self, at: Any, n: int, size: int | None, pos: int | None) -> None:
        """The write position `at` one the fill of `n` rows allows and, given `size` and
        `pos`, the loop's."""
        need(
            is_count(at, 0, self.capacity - 1) and (n == self.capacity or at == n),
            f"buffer position {at!r} is impossible with {n} rows",
        )
        need(
            size is None or n == size,
            f"the buffer holds {n} rows, not {size}, at this step",
        )
        need(
            pos is None or at == pos,
            f"buffer position {at} should be {pos} at this step",
        )

    def load_state_dict(self, state: dict[str, Any], check: bool = True) -> None:
        """Load `state`, checked first (`check_state_dict`) unless the caller has."""
        if check:
            self.check_state_dict(state)
        n, pos, generator = state["obs"].shape[0], state["pos"], state["generator"]
        for name in FIELDS:
            getattr(self, name)[:n] = state[name].to(self.device)
        self.size, self.pos = n, pos
        self.generator.set_state(generator)


def _check_observations(state: dict[str, Any], bounds: tuple[np.ndarray, np.ndarray]) -> None:
    """Observations within the space's `bounds` (low, high), with a margin of the space's
    own width. A finite but absurd value (1e38) would overflow the first layer into inf and
    NaN: an observation is what the environment's space allows, where it says, with a
    margin since environments do not always keep to their declared bounds (BipedalWalker
    does not clip its joint speeds)."""
    low, high = (np.asarray(b, dtype=np.float64) for b in bounds)
    with np.errstate(invalid="ignore", over="ignore"):
        width = np.maximum(high - low, 1.0)
    low, high = (torch.as_tensor(x, dtype=torch.float32) for x in (low - width, high + width))
    for name in ("obs", "next_obs"):
        t = state[name]
        need(
            bool(((t >= low) & (t <= high)).all()),
            f"buffer.{name} holds values far outside the observation space",
        )
