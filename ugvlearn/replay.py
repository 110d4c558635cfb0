"""SAC's replay: a flat buffer of transitions and, for recurrent agents, windows of steps.

Read :class:`ReplayBuffer` (``add``, then ``sample``), then
:class:`SequenceReplayBuffer.sample_sequences`. Both hand a batch over in the one layout
``sac.compute_losses`` takes: a time-major window ``obs (W, B, ...)`` and per-transition
``action, reward, terminated, mask (T, B)`` with ``T = W - 1``; a feed-forward batch is a
window of two steps (o, o'). ``state`` / ``load_state`` are what a checkpoint keeps.
"""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    """Flat replay of transitions, storing every observation once.

    Storage is a stream of observation *slots*: slot i holds ``obs[i]`` and, if
    ``valid[i]``, the transition taken from it (``action, reward, terminated, truncated``);
    its next observation is ``obs[i + 1]``. When an episode ends its final observation gets a
    slot of its own with ``valid=False`` (no action from it), and the next episode begins in
    the slot after (``start=True``). The slot at the write head holds the latest observation
    and is never valid, so a transition never joins data either side of the write position.
    Memory: one observation per step (+1 per episode), in ``obs_dtype`` (e.g. int8 for the
    {-1, 0, 1} rover observations; ``add`` refuses values the dtype cannot hold exactly).

    Args:
        capacity: number of slots (about the number of steps kept).
        obs_shape: shape of one observation.  action_dim: size of the action vector.
        obs_dtype: storage dtype of observations.  rng: for sampling.
    """

    def __init__(self, capacity: int, obs_shape, action_dim: int, *, obs_dtype=np.float32,
                 rng: np.random.Generator):
        if capacity < 3:
            raise ValueError("capacity must be at least 3")
        self.capacity = capacity
        self.obs_shape = tuple(obs_shape)
        self.obs = np.zeros((capacity, *self.obs_shape), dtype=obs_dtype)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.truncated = np.zeros(capacity, dtype=bool)
        self.valid = np.zeros(capacity, dtype=bool)  # slot holds a transition (has an action)
        self.start = np.zeros(capacity, dtype=bool)  # first observation of an episode
        self.episode = np.full(capacity, -1, dtype=np.int64)  # episode id of each slot
        self.time = np.full(capacity, -1, dtype=np.int64)  # global write counter of each slot
        self.rng = rng
        self.head = -1  # slot holding the latest observation
        self.n_slots = 0  # slots written so far (<= capacity)
        self._writes = 0
        self._episodes = 0
        self._in_episode = False

    def state(self) -> tuple[dict, dict]:
        """Everything needed to continue exactly: (arrays, JSON-able scalars incl. the RNG)."""
        arrays, scalars = {}, {}
        for k, v in vars(self).items():
            if isinstance(v, np.ndarray):
                arrays[k] = v
            elif isinstance(v, np.random.Generator):
                scalars[k] = {"__rng__": v.bit_generator.state}
            elif isinstance(v, (bool, int, float, str, tuple)) or v is None:
                scalars[k] = list(v) if isinstance(v, tuple) else v
        return arrays, scalars

    def load_state(self, arrays: dict, scalars: dict) -> None:
        """Restore what :meth:`state` returned; a shape mismatch is a ``ValueError``."""
        for k, v in arrays.items():
            if getattr(self, k).shape != v.shape:
                raise ValueError(f"replay state: '{k}' has shape {v.shape}, the buffer "
                                 f"expects {getattr(self, k).shape} (a different config?)")
        for k, v in arrays.items():
            getattr(self, k)[...] = v
        for k, v in scalars.items():
            if isinstance(v, dict) and "__rng__" in v:
                getattr(self, k).bit_generator.state = v["__rng__"]
            else:
                setattr(self, k, tuple(v) if isinstance(getattr(self, k), tuple) else v)

    def __len__(self) -> int:
        """Number of valid transitions stored."""
        return int(self.valid.sum())

    def _check_obs(self, obs) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape != self.obs_shape:
            raise ValueError(f"observation shape {obs.shape} != buffer's {self.obs_shape}")
        stored = obs.astype(self.obs.dtype)
        if stored.dtype != obs.dtype and not np.array_equal(stored, obs):
            raise ValueError(f"observation values are not exact in {self.obs.dtype}")
        return stored

    def _write_obs(self, obs: np.ndarray, start: bool) -> None:
        self.head = (self.head + 1) % self.capacity
        i = self.head
        self.obs[i] = obs
        self.valid[i] = False
        self.start[i] = start
        self.episode[i] = self._episodes
        self.time[i] = self._writes
        self.terminated[i] = self.truncated[i] = False
        self.reward[i] = 0.0
        self.action[i] = 0.0
        self._writes += 1
        self.n_slots = min(self.n_slots + 1, self.capacity)

    def add(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        """Store one transition (Gymnasium's step outputs). ``obs`` is written only at an
        episode start; inside an episode it is the previous call's ``next_obs``."""
        next_obs = self._check_obs(next_obs)  # both checked before anything is written
        if not self._in_episode:
            obs = self._check_obs(obs)
            self._episodes += 1
            self._write_obs(obs, start=True)
            self._in_episode = True
        i = self.head
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated
        self._write_obs(next_obs, start=False)  # moves the head; slot i is now complete
        self.valid[i] = True
        if terminated or truncated:
            self._in_episode = False

    def _sample_valid(self, n: int) -> np.ndarray:
        """n uniform indices of valid transitions (rejection sampling over written slots)."""
        if len(self) == 0:
            raise ValueError("the buffer holds no transition yet")
        idx = self.rng.integers(0, self.n_slots, size=n)
        bad = ~self.valid[idx]
        while bad.any():
            idx[bad] = self.rng.integers(0, self.n_slots, size=int(bad.sum()))
            bad = ~self.valid[idx]
        return idx

    def sample(self, batch_size: int, dtype=np.float32) -> dict:
        """A batch of transitions as a two-step window (T = 1), the layout ``update`` takes.

        Returns a dict: obs (2, N, *obs_shape) (obs[0] = o, obs[1] = o'), action (1, N, A),
        reward (1, N), terminated (1, N), starts (2, N) bool, mask (1, N) and index (2, N).
        """
        idx = self._sample_valid(batch_size)
        return self._window(np.stack([idx, (idx + 1) % self.capacity]), 0, dtype)

    def _window(self, index: np.ndarray, burn_in: int, dtype) -> dict:
        """Gather a (W, B) array of slot indices into a batch dict."""
        T = index.shape[0] - 1
        tr = index[:-1]
        mask = self.valid[tr].astype(dtype)
        mask[:burn_in] = 0.0
        starts = self.start[index].copy()
        starts[0] = True  # every window starts from a zero hidden state
        return {"obs": self.obs[index].astype(dtype), "action": self.action[tr].astype(dtype),
                "reward": self.reward[tr].astype(dtype),
                "terminated": self.terminated[tr].astype(dtype), "starts": starts,
                "mask": mask.reshape(T, -1), "index": index}


class SequenceReplayBuffer(ReplayBuffer):
    """Replay of windows of consecutive steps, for recurrent agents (same storage).

    ``sample_sequences(B, seq_len, burn_in)`` draws B windows of ``W = burn_in + seq_len + 1``
    consecutive slots, uniformly among the windows that lie wholly in the written data in
    time order, i.e. that do not contain the write position (where the newest slot meets the
    oldest). A window may run across an episode boundary: the episode's final-observation slot
    is masked out (it has no action) and the next slot has ``starts=True``, so the GRUs zero
    their hidden state there. The first ``burn_in`` transitions are masked out too.
    """

    def sample_sequences(self, batch_size: int, seq_len: int, burn_in: int = 0,
                         dtype=np.float32) -> dict:
        """Returns the dict of :meth:`ReplayBuffer.sample` with T = burn_in + seq_len."""
        W = burn_in + seq_len + 1
        n_windows = self.n_slots - W + 1
        if n_windows < 1 or len(self) == 0:
            raise ValueError(f"the buffer holds {self.n_slots} slots, fewer than a window "
                             f"of {W}")
        oldest = 0 if self.n_slots < self.capacity else (self.head + 1) % self.capacity
        first = (oldest + self.rng.integers(0, n_windows, size=batch_size)) % self.capacity
        index = (first[None, :] + np.arange(W)[:, None]) % self.capacity
        return self._window(index, burn_in, dtype)
