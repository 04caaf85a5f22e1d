"""PointMassEnv: a batched reach-the-target task cheap enough for tests and overhead benchmarks."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["PointMassEnv"]


class PointMassEnv(EnvBase):
    """A point in ``[-1, 1]^D`` that must reach a random target.

    ``control="absolute"`` commands the next position (``x <- a``, joint-position style);
    ``control="delta"`` commands a displacement (``x <- x + a``, end-effector delta style).
    The observation is ``[x, target]`` (``2 D``); ``"executed_action"`` echoes what the env
    received, so an aggregation transform on top can be checked step by step. ``("next",
    "success")`` is set when ``|x - target| < tolerance``; an episode ends on success (if
    ``end_on_success``) and is truncated at ``max_steps``. Resets are seeded through
    :meth:`set_seed`; targets and starts are uniform in ``[-0.8, 0.8]^D``.

    Args:
        dim: ``D``.

    Keyword Args:
        control: ``"absolute"`` or ``"delta"``.
        batch_size: the env batch shape.
        max_steps: truncation. Defaults to 200.
        tolerance: success radius. Defaults to 0.05.
        end_on_success: end the episode at success. Defaults to True.
        delta_limit: bound of a delta action. Defaults to 0.1.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = PointMassEnv(3, control="delta", batch_size=[2])
        >>> check_env_specs(env)
        >>> env.rollout(4)["next", "observation"].shape
        torch.Size([2, 4, 6])
    """

    def __init__(
        self,
        dim: int,
        *,
        control: str = "absolute",
        batch_size: torch.Size | list[int] = (),
        max_steps: int = 200,
        tolerance: float = 0.05,
        end_on_success: bool = True,
        delta_limit: float = 0.1,
    ) -> None:
        if control not in ("absolute", "delta"):
            raise ValueError(f"control must be 'absolute' or 'delta', got {control!r}.")
        super().__init__(batch_size=torch.Size(batch_size))
        self.dim, self.control = int(dim), control
        self.max_steps, self.tolerance = int(max_steps), float(tolerance)
        self.end_on_success = bool(end_on_success)
        bs = self.batch_size
        limit = delta_limit if control == "delta" else 1.0
        self.action_spec = Bounded(-limit, limit, shape=(*bs, dim))
        # success is an observation, not a done flag: rollouts stop on every done key
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 2 * dim)),
            executed_action=Unbounded(shape=(*bs, dim)),
            step_count=Unbounded(shape=(*bs, 1), dtype=torch.int64),
            success=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            shape=bs,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*bs, 1), dtype=torch.bool),
            shape=bs,
        )
        self._generator = torch.Generator().manual_seed(0)
        self._position = torch.zeros(*bs, dim)
        self._target = torch.zeros(*bs, dim)
        self._steps = torch.zeros(*bs, 1, dtype=torch.int64)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(*self.batch_size, 1, dtype=torch.bool) if reset is None else reset
        fresh = (torch.rand(2, *self.batch_size, self.dim, generator=self._generator) - 0.5) * 1.6
        rows = mask.expand_as(self._position)
        self._position = torch.where(rows, fresh[0], self._position)
        self._target = torch.where(rows, fresh[1], self._target)
        self._steps = torch.where(mask, 0, self._steps)
        return self._observe(executed=torch.zeros_like(self._position), reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if self.control == "delta":
            self._position = self._position + action
        else:
            self._position = action.clone()
        self._steps = self._steps + 1
        distance = (self._position - self._target).norm(dim=-1, keepdim=True)
        return self._observe(executed=action, reward=-distance)

    def _observe(self, executed: torch.Tensor, reward: torch.Tensor | None) -> TensorDictBase:
        distance = (self._position - self._target).norm(dim=-1, keepdim=True)
        success = distance < self.tolerance
        if reward is None:  # a reset: nothing has ended yet
            terminated = truncated = torch.zeros_like(success)
        else:
            terminated = success & self.end_on_success
            truncated = self._steps >= self.max_steps
        out = TensorDict(
            {
                "observation": torch.cat([self._position, self._target], dim=-1),
                "executed_action": executed.clone(),
                "step_count": self._steps.clone(),
                "success": success,
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            batch_size=self.batch_size,
        )
        if reward is not None:
            out.set("reward", reward)
        return out
