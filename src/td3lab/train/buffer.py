"""Replay buffer: preallocated tensors, uniform sampling from its own generator, or LAP's
sampling in proportion to stored priorities (TD7)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from td3lab.algo.td3 import Batch
from td3lab.checks import check_generator, is_count, need

FIELDS = Batch._fields  # one row of the buffer: what a batch holds
# LAP's sampling draws a block of this many priorities in proportion to the block's sum,
# then a transition in the block in proportion to its priority: p_i / Σp either way, at
# the cost of a cumsum of the block sums (kept) and of B blocks, not a cumsum of the whole
# buffer (about √(capacity / B) minimises their sum; docs/td7.md has the measurements).
BLOCK = 64


class ReplayBuffer:
    """A ring of `capacity` transitions, allocated once.

    Stores `terminated`, never `truncated`: a time-limit cut is not a terminal state, so
    its target still bootstraps from the next state. Actions are stored in the actor's
    [-1, 1] space.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        seed: int,
        prioritized: bool = False,
    ) -> None:
        """`prioritized`: LAP's priorities and sampling (TD7); else uniform sampling."""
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
        self.prioritized = prioritized
        # The indices of the last batch sampled, for `update_priority`.
        self.indices: torch.Tensor | None = None
        if prioritized:
            # Zeros past the capacity, to whole blocks; `priority` is the buffer's part.
            blocks = -(-capacity // BLOCK)
            self._blocks = torch.zeros(blocks * BLOCK, dtype=torch.float32, device=device)
            self.priority = self._blocks[:capacity]
            self.max_priority = torch.ones((), dtype=torch.float32, device=device)
            # Each block's sum, recomputed from its priorities whenever one changes (the
            # blocks `add` wrote to since the last batch wait in `_dirty`).
            self._sums = torch.zeros(blocks, dtype=torch.float32, device=device)
            self._dirty: set[int] = set()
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
            if self.prioritized:
                self.priority[i] = self.max_priority
                self._dirty.add(i // BLOCK)
            self.pos = (i + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)
            return
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.actions[i] = torch.as_tensor(action, dtype=torch.float32)
        self.rewards[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.terminated[i] = float(terminated)
        if self.prioritized:
            self.priority[i] = self.max_priority
            self._dirty.add(i // BLOCK)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """A batch drawn with replacement, uniformly or (prioritized) in proportion to the
        priorities; its indices stay in `indices`."""
        if self.prioritized:
            idx = self._sample_prioritized(batch_size)
        else:
            idx = torch.randint(
                0, self.size, (batch_size,), device=self.device, generator=self.generator
            )
        self.indices = idx
        # index_select, not t[idx]: the same rows, several times faster from a large buffer.
        return Batch(*(t.index_select(0, idx) for t in self.fields()))

    def _sample_prioritized(self, batch_size: int) -> torch.Tensor:
        """Indices with P(i) = p_i / Σp: a block of `BLOCK` with probability its sum over
        Σp, then i in it with probability p_i over the block's sum (two uniform draws per
        index from the buffer's generator). Each level is the reference's cumsum and
        searchsorted (the first cumulative sum ≥ u·total), over the filled blocks."""
        if self._dirty:
            self._resum(torch.tensor(sorted(self._dirty), device=self.device))
            self._dirty.clear()
        u = torch.rand((2, batch_size), device=self.device, generator=self.generator)
        sums = torch.cumsum(self._sums[: -(-self.size // BLOCK)], 0)
        block = torch.searchsorted(sums, u[0] * sums[-1])
        rows = torch.cumsum(self._blocks.view(-1, BLOCK).index_select(0, block), 1)
        within = torch.searchsorted(rows, (u[1] * rows[:, -1]).unsqueeze(1)).squeeze(1)
        return block * BLOCK + within

    def _resum(self, blocks: torch.Tensor) -> None:
        """The sums of `blocks` (indices), from their priorities: the one way a block's sum
        is computed, so that it never depends on the order of the writes (or a resume)."""
        self._sums[blocks] = self._blocks.view(-1, BLOCK).index_select(0, blocks).sum(dim=1)

    def update_priority(self, indices: torch.Tensor, priority: torch.Tensor) -> None:
        """LAP: the sampled transitions' new priorities; the max priority (what new
        transitions get) rises to their max. A repeated index keeps its last value."""
        priority = priority.detach().to(self.priority.dtype)
        # Every write of a repeated index carries that index's last value: index_put_ keeps
        # any one of repeated writes where it runs in parallel (CUDA; a CPU on large
        # writes), and a resumed run would then differ.
        order = torch.sort(indices, stable=True)
        last = torch.searchsorted(order.values, order.values, right=True) - 1
        self.priority[order.values] = priority[order.indices[last]]
        self._resum(indices // BLOCK)  # a block twice: the same sum twice (no unique: no sync)
        torch.maximum(self.max_priority, priority.max(), out=self.max_priority)

    def reset_max_priority(self) -> None:
        """LAP, at each target update: the max priority becomes the max of those stored."""
        self.max_priority.copy_(self.priority[: self.size].max())

    def __len__(self) -> int:
        return self.size

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions (the filled rows only), the write position and the
        sampling generator; with LAP the stored priorities and the max priority."""
        n = self.size
        state = {
            **{name: getattr(self, name)[:n] for name in FIELDS},
            "pos": self.pos,
            "generator": self.generator.get_state(),
        }
        if self.prioritized:
            state |= {"priority": self.priority[:n], "max_priority": self.max_priority}
        return state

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
        lap = {"priority", "max_priority"} if self.prioritized else set()
        need(
            isinstance(state, dict) and set(state) == {*FIELDS, "pos", "generator", *lap},
            "replay buffer state is not td3lab's",
        )
        n = self._check_tensors(state)
        if self.prioritized:
            self._check_priorities(state, n)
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

    def _check_priorities(self, state: dict[str, Any], n: int) -> None:
        """LAP's priorities: one finite, non-negative float32 per row; the max priority a
        finite positive 0-d float32, at least every stored priority (it only rises with
        them and falls to their max)."""
        p, top = state["priority"], state["max_priority"]
        need(
            isinstance(p, torch.Tensor) and tuple(p.shape) == (n,) and p.dtype == torch.float32,
            f"buffer.priority is not ({n},) torch.float32",
        )
        need(bool(torch.isfinite(p).all()), "buffer.priority holds NaN or infinite values")
        need(bool((p >= 0).all()), "buffer.priority holds negative values")
        need(
            isinstance(top, torch.Tensor) and top.shape == () and top.dtype == torch.float32,
            "buffer.max_priority is not a 0-d torch.float32",
        )
        need(
            bool(torch.isfinite(top)) and float(top) > 0,
            f"buffer.max_priority {float(top)!r} is not a positive number",
        )
        need(
            n == 0 or float(top) >= float(p.max()),
            "buffer.max_priority is below a stored priority",
        )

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
        if self.prioritized:
            self.priority.zero_()
            self.priority[:n] = state["priority"].to(self.device)
            self.max_priority.copy_(state["max_priority"])
            self._resum(torch.arange(self._sums.shape[0], device=self.device))
            self._dirty.clear()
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
