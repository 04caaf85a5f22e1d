"""torchrl's contracts for our transforms and loss, after its own test classes.

torchrl's ``TransformBase`` (test_transforms.py) runs each transform alone, in a Compose, in
single, serial and parallel envs, in a model and in a replay buffer; ``LossModuleTestBase``
(test_cost.py) checks a loss's keys (``default_keys``, ``set_keys``, unknown keys),
``reset_parameters_recursive`` and its reductions. The same checks for ours, each against
what the piece documents: NTA and TemporalEnsemble execute chunks in envs only,
SpeedCandidates makes training targets in buffers and models and leaves an env alone.
"""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from autospeed_rl.envs import PointMassEnv
from autospeed_rl.modules import RatioHead, make_chunk_policy
from autospeed_rl.objectives import AutoSpeedLoss, ScoreCache
from autospeed_rl.transforms import NonlinearTemporalAggregation, SpeedCandidates, TemporalEnsemble

H, D, OBS = 4, 2, 5
RATIOS = [0.8, 1.0, 2.0]
CHUNK, RATIO = ("vla_action", "chunk"), ("autospeed", "ratio")
EXECUTORS = {
    "nta": lambda: NonlinearTemporalAggregation(H),
    "temporal_ensemble": lambda: TemporalEnsemble(H),
}


def point_mass(batch_size=()):
    return PointMassEnv(D, batch_size=batch_size, end_on_success=False)


def chunk_step(env, td, value):
    td.set(CHUNK, torch.full((*env.batch_size, H, D), value))
    td.set(RATIO, torch.ones(*env.batch_size, 1))
    return env.step(td)


@pytest.mark.parametrize("name", EXECUTORS)
class TestExecutors:
    def test_single_trans_env_check(self, name):
        check_env_specs(TransformedEnv(point_mass(), EXECUTORS[name]()))

    def test_serial_trans_env_check(self, name):
        env = SerialEnv(2, lambda: TransformedEnv(point_mass(), EXECUTORS[name]()))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_trans_serial_env_check(self, name):
        env = TransformedEnv(SerialEnv(2, point_mass), EXECUTORS[name]())
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_transform_compose(self, name):
        env = TransformedEnv(point_mass(), Compose(EXECUTORS[name]()))
        check_env_specs(env)
        td = chunk_step(env, env.reset(), 0.25)
        torch.testing.assert_close(td["next", "executed_action"], torch.full((D,), 0.25))

    def test_transform_env(self, name):
        env = TransformedEnv(point_mass(batch_size=(3,)), EXECUTORS[name]())
        td = chunk_step(env, env.reset(), 0.5)
        torch.testing.assert_close(td["next", "executed_action"], torch.full((3, D), 0.5))

    def test_transform_no_env(self, name):
        transform = EXECUTORS[name]()
        td = TensorDict({CHUNK: torch.full((H, D), 0.1), RATIO: torch.ones(1)}, [])
        out = transform.inv(td)  # alone, as the env would call it before its step
        torch.testing.assert_close(out["action"], torch.full((D,), 0.1))

    def test_transform_inverse(self, name):
        # the chunk is the input the policy writes; the base env sees only "action"
        env = TransformedEnv(point_mass(), EXECUTORS[name]())
        assert CHUNK in env.full_action_spec.keys(True, True)
        assert "action" in env.base_env.full_action_spec.keys(True, True)
        assert env.rand_action(env.reset())[CHUNK].shape == (H, D)

    def test_transform_rb(self, name):
        transform = EXECUTORS[name]()
        buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=transform)
        data = TensorDict({CHUNK: torch.zeros(3, H, D), RATIO: torch.ones(3, 1)}, [3])
        with pytest.raises(RuntimeError, match="no replay-buffer use"):
            buffer.extend(data)
        assert len(buffer) == 0  # nothing aggregated, nothing stored

    def test_transform_model(self, name):
        with pytest.raises(RuntimeError, match="no replay-buffer use"):
            nn.Sequential(EXECUTORS[name]())(TensorDict({CHUNK: torch.zeros(H, D)}, []))

    def test_clone_starts_fresh(self, name):
        env = TransformedEnv(point_mass(), EXECUTORS[name]())
        td = chunk_step(env, env.reset(), 0.5)
        clone = env.transform.clone()
        other = TransformedEnv(point_mass(batch_size=(2,)), clone)  # another batch size
        out = chunk_step(other, other.reset(), -0.5)
        torch.testing.assert_close(out["next", "executed_action"], torch.full((2, D), -0.5))
        # the original is untouched: its second step averages 0.5 with its first 0.5
        td = chunk_step(env, td["next"].exclude(CHUNK), 0.5)
        torch.testing.assert_close(td["next", "executed_action"], torch.full((D,), 0.5))


class TestSpeedCandidates:
    def window(self, batch=(6,)):
        transform = SpeedCandidates(RATIOS, H)
        return transform, torch.randn(*batch, transform.window_length, D)

    def test_transform_no_env(self):
        transform, window = self.window()
        out = transform(TensorDict({CHUNK: window}, [6]))
        assert out["autospeed", "candidates"].shape == (6, len(RATIOS), H, D)
        assert out["autospeed", "feasible"].all()  # no bounds given

    def test_transform_compose(self):
        transform, window = self.window()
        alone = transform(TensorDict({CHUNK: window}, [6]))
        composed = Compose(transform.clone())(TensorDict({CHUNK: window}, [6]))
        assert (alone == composed).all()

    def test_transform_model(self):
        transform, window = self.window()
        out = nn.Sequential(transform)(TensorDict({CHUNK: window}, [6]))
        assert out["autospeed", "candidates"].shape == (6, len(RATIOS), H, D)

    def test_transform_rb(self):
        transform, window = self.window(batch=(10,))
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(10), transform=transform, batch_size=4
        )
        buffer.extend(TensorDict({CHUNK: window}, [10]))
        assert buffer[:][CHUNK].shape == (10, transform.window_length, D)  # stored as is
        sample = buffer.sample()
        assert sample["autospeed", "candidates"].shape == (4, len(RATIOS), H, D)

    def test_transform_env(self):
        # a data transform: on an env it leaves everything alone, as ActionChunkTransform
        transform, _ = self.window()
        env = TransformedEnv(point_mass(), transform)
        check_env_specs(env)
        rollout = env.rollout(3)
        assert ("autospeed", "candidates") not in rollout.keys(True)


class TestAutoSpeedLoss:
    def loss(self, **kwargs):
        torch.manual_seed(0)
        policy = make_chunk_policy(OBS, D, H)
        return AutoSpeedLoss(
            policy, RatioHead(policy.feature_dim, RATIOS), ratios=RATIOS, horizon=H, **kwargs
        )

    def batch(self, batch=(5,), keys=None):
        keys = keys or {}
        gen = torch.Generator().manual_seed(1)
        return TensorDict(
            {
                "observation": torch.randn(*batch, OBS, generator=gen),
                keys.get("candidates", ("autospeed", "candidates")): torch.randn(
                    *batch, len(RATIOS), H, D, generator=gen
                ),
                keys.get("feasible", ("autospeed", "feasible")): torch.ones(
                    *batch, len(RATIOS), dtype=torch.bool
                ),
            },
            list(batch),
        )

    def test_tensordict_keys(self):
        loss_fn = self.loss()
        assert isinstance(loss_fn.default_keys, type)  # a class, as torchrl's tests expect
        defaults = loss_fn.default_keys()
        for key, value in vars(defaults).items():
            assert getattr(loss_fn.tensor_keys, key) == value

    def test_set_keys_changes_what_is_read(self):
        reference = self.loss()(self.batch())
        renamed = self.loss()
        keys = {"candidates": ("data", "targets"), "feasible": ("data", "ok")}
        renamed.set_keys(**keys)
        out = renamed(self.batch(keys=keys))
        torch.testing.assert_close(out["loss_policy"], reference["loss_policy"])
        assert ("data", "targets") in renamed.in_keys

    def test_tensordict_keys_unknown(self):
        with pytest.raises(ValueError, match="feasable is not an accepted tensordict key"):
            self.loss().set_keys(feasable=("autospeed", "feasible"))

    def test_reset_parameters_recursive(self):
        loss_fn = self.loss()
        before = [p.detach().clone() for p in loss_fn.parameters()]
        loss_fn.reset_parameters_recursive()
        after = list(loss_fn.parameters())
        assert len(before) == len(after) and any(
            not torch.equal(a, b) for a, b in zip(before, after, strict=True) if a.numel() > 1
        )

    @pytest.mark.parametrize("reduction", [None, "none", "mean", "sum"])
    def test_reductions(self, reduction):
        loss_fn = self.loss(reduction=reduction)
        out = loss_fn(self.batch())
        per_sample = self.loss(reduction="none")(self.batch())
        for key in ("loss_policy", "loss_ratio"):
            expected = {
                None: per_sample[key].mean(),
                "mean": per_sample[key].mean(),
                "sum": per_sample[key].sum(),
                "none": per_sample[key],
            }[reduction]
            torch.testing.assert_close(out[key], expected)

    def test_unbatched_sample(self):
        batched = self.loss(reduction="none")(self.batch(batch=(1,)))
        single = self.loss(reduction="none")(self.batch(batch=(1,))[0])
        for key in ("loss_policy", "loss_ratio", "selected_index"):
            torch.testing.assert_close(single[key], batched[key][0])

    @pytest.mark.parametrize("stage", ["select", "follow"])
    def test_out_keys_are_what_forward_writes(self, stage):
        loss_fn = self.loss(stage=stage)
        assert set(loss_fn(self.batch()).keys()) == set(loss_fn.out_keys)
        loss_fn.stage = "select" if stage == "follow" else "follow"  # and after a change
        assert set(loss_fn(self.batch()).keys()) == set(loss_fn.out_keys)

    def test_a_selection_of_out_keys_outlives_a_stage_change(self):
        loss_fn = self.loss().select_out_keys("loss_policy", "selected_ratio")
        loss_fn.stage = "follow"  # as the schedule sets it, every step
        batch = self.batch()
        assert set(loss_fn(batch).keys()) == {"loss_policy", "selected_ratio"}
        by_keys = loss_fn(
            observation=batch["observation"],
            autospeed_candidates=batch["autospeed", "candidates"],
        )
        assert len(by_keys) == 2

    def test_a_score_cache_adds_its_key_and_outputs(self):
        loss_fn = self.loss(score_cache=ScoreCache(10, len(RATIOS), every=2))
        batch = self.batch().set("sample_row", torch.arange(5))
        loss_fn.set_keys(row="sample_row")
        assert "sample_row" in loss_fn.in_keys
        out = loss_fn(batch)
        assert set(out.keys()) == set(loss_fn.out_keys) >= {"scored_fraction", "stale_agreed"}
        assert loss_fn.score_cache.scored(torch.arange(5)).all()

    @pytest.mark.parametrize(
        "cast", [torch.half, torch.bfloat16, torch.double], ids=["half", "bfloat16", "double"]
    )
    def test_ratios_stay_exact_under_a_cast(self, cast):
        # the spec's values as float32 (numpy's rounding of the Python floats), not the
        # values the loss held before the cast
        exact = np.asarray(RATIOS, dtype=np.float32).tolist()
        loss_fn = self.loss().to(cast)
        assert loss_fn.ratios.dtype == torch.float32 and loss_fn.ratios.tolist() == exact
        in_params = loss_fn.ratio_head_params.get(("module", "ratios"))
        assert in_params.dtype == torch.float32 and in_params.tolist() == exact
        assert "ratio_head_params.module.ratios" in dict(loss_fn.named_buffers())
        head = RatioHead(16, RATIOS).to(cast)
        features = torch.randn(7, 16, dtype=cast)
        ratio = head(TensorDict({"features": features}, [7]))["autospeed", "ratio"]
        assert ratio.dtype == torch.float32 and set(ratio.flatten().tolist()) <= set(exact)

    def test_the_loss_runs_in_double_with_its_ratios_exact(self):
        out = self.loss().double()(self.batch().double())
        assert out["loss_policy"].dtype == torch.float64
        exact = np.asarray(RATIOS, dtype=np.float32)
        np.testing.assert_array_equal(
            out["selected_ratio"].numpy(), exact[out["selected_index"].numpy()]
        )

    @pytest.mark.parametrize("stage", ["select", "follow"])
    def test_tensordict_free_call(self, stage):
        # torchrl's losses take their inputs as keyword tensors too (tensordict's dispatch:
        # a nested key's parts joined with "_"), and return the out_keys as a tuple; an
        # observation as wide as the ratio set must not be read as a batch dim
        def loss():
            torch.manual_seed(0)
            policy = make_chunk_policy(len(RATIOS), D, H)
            head = RatioHead(policy.feature_dim, RATIOS)
            return AutoSpeedLoss(policy, head, ratios=RATIOS, horizon=H, stage=stage)

        batch = self.batch()
        batch["observation"] = batch["observation"][:, : len(RATIOS)]
        by_keys = loss()(
            observation=batch["observation"],
            autospeed_candidates=batch["autospeed", "candidates"],
            autospeed_feasible=batch["autospeed", "feasible"],
        )
        reference = loss()(batch)
        assert set(reference.keys()) == set(loss().out_keys)
        assert isinstance(by_keys, tuple) and len(by_keys) == len(loss().out_keys)
        for key, value in zip(loss().out_keys, by_keys, strict=True):
            torch.testing.assert_close(value, reference[key], msg=key)

    def test_a_state_of_other_ratios_is_refused(self):
        other = [0.5, 1.0, 2.0]
        head = RatioHead(16, RATIOS)
        with pytest.raises(RuntimeError, match=r"holds the ratios \[0\.5, 1\.0, 2\.0\]"):
            head.load_state_dict(RatioHead(16, other).state_dict())
        with pytest.raises(RuntimeError, match="the module was built with"):
            policy = make_chunk_policy(OBS, D, H)
            head = RatioHead(policy.feature_dim, other)
            self.loss().load_state_dict(
                AutoSpeedLoss(policy, head, ratios=other, horizon=H).state_dict()
            )
        RatioHead(16, RATIOS).load_state_dict(RatioHead(16, RATIOS).state_dict())  # its own load

    def test_a_move_keeps_the_ratios_tensor(self):
        head = RatioHead(16, RATIOS).share_memory()
        assert head.ratios.is_shared()
        loss_fn = self.loss().to_empty(device="cpu")  # every tensor made anew but the ratios
        assert loss_fn.ratios.tolist() == np.asarray(RATIOS, dtype=np.float32).tolist()

    def test_a_policy_writing_another_chunk_key_is_named(self):
        from tensordict.nn import TensorDictModule

        writes_elsewhere = TensorDictModule(
            nn.Sequential(nn.Linear(OBS, H * D), nn.Unflatten(-1, (H, D))),
            in_keys=["observation"],
            out_keys=["my_chunk"],
        )
        loss_fn = AutoSpeedLoss(writes_elsewhere, ratios=RATIOS, horizon=H)
        with pytest.raises(KeyError, match=r"wrote no chunk at \('vla_action', 'chunk'\)"):
            loss_fn(self.batch())
        loss_fn.set_keys(action_chunk="my_chunk")
        assert loss_fn(self.batch())["loss_policy"].isfinite()
