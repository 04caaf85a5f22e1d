"""Camera observations end to end: frames on disk, image encoders, pixel policies."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from autospeed_rl.data import load_demonstrations, oversample, write_demonstrations
from autospeed_rl.modules import (
    CameraEncoder,
    ConvNet,
    FrozenBatchNorm2d,
    ResNet18,
    image_stats,
    load_backbone_weights,
    make_chunk_policy,
    random_shift,
)


def episode_rows(length=6, cameras=("top",), size=(8, 10), seed=0):
    """One episode's rows with random frames of each camera."""
    generator = torch.Generator().manual_seed(seed)
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    frames = {
        name: torch.randint(0, 256, (length, 3, *size), dtype=torch.uint8, generator=generator)
        for name in cameras
    }
    return TensorDict(
        {
            "observation": torch.randn(length, 5, generator=generator),
            "action": torch.randn(length, 2, generator=generator),
            "task": torch.zeros(length, 1, dtype=torch.long),
            "episode": torch.zeros(length, dtype=torch.long),
            "step": torch.arange(length),
            ("next", "done"): done,
            **{("pixels", name): images for name, images in frames.items()},
        },
        batch_size=[length],
    )


META = {
    "source": "test",
    "fps": 10,
    "tasks": ["t"],
    "action_kinds": ["absolute", "absolute"],
    "action_low": [-5.0, -5.0],
    "action_high": [5.0, 5.0],
}


# ---- frames on disk ----------------------------------------------------------------------


def test_frames_are_stored_as_uint8_and_mapped_back_copy_on_write(tmp_path):
    rows = episode_rows(cameras=("top", "wrist"))
    write_demonstrations(rows, META, tmp_path / "data")
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert meta["cameras"] == {"top": [8, 10], "wrist": [8, 10]}
    file = tmp_path / "data" / "buffer" / "pixels" / "top.memmap"
    assert file.stat().st_size == 6 * 3 * 8 * 10  # one byte a pixel

    loaded, _ = load_demonstrations(tmp_path / "data")
    mapped = Path("/proc/self/maps")
    if mapped.exists():  # the frames are mapped, not read (Linux says which files are)
        assert str(file.resolve()) in mapped.read_text()
    for name in ("top", "wrist"):
        assert loaded["pixels", name].dtype == torch.uint8
        assert loaded["pixels", name].equal(rows["pixels", name])
    before = file.read_bytes()
    loaded["pixels", "top"][0] = 0  # a change stays in memory
    assert file.read_bytes() == before
    again, _ = load_demonstrations(tmp_path / "data")
    assert again["pixels", "top"].equal(rows["pixels", "top"])


def test_frames_must_be_uint8_chw(tmp_path):
    rows = episode_rows()
    rows["pixels", "top"] = rows["pixels", "top"].float()
    with pytest.raises(ValueError, match=r"\('pixels', 'top'\) must be uint8 \[steps, 3, h, w\]"):
        write_demonstrations(rows, META, tmp_path / "data")
    assert not (tmp_path / "data").exists()


def test_declared_cameras_must_match_the_frames(tmp_path):
    write_demonstrations(episode_rows(), META, tmp_path / "data")
    path = tmp_path / "data" / "meta.json"
    meta = json.loads(path.read_text())
    meta["cameras"] = {"top": [16, 16]}
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="declares the cameras"):
        load_demonstrations(tmp_path / "data")


def test_oversampling_repeats_each_frame():
    rows = episode_rows(length=5)
    fine = oversample(rows, 3)
    frames = rows["pixels", "top"]
    expected = torch.stack([frames[k // 3] for k in range(15)])  # the latest frame taken
    assert fine["pixels", "top"].equal(expected)


# ---- augmentation and statistics -----------------------------------------------------------


def test_random_shift_is_a_crop_of_the_edge_padded_image():
    images = torch.rand(4, 3, 6, 7)
    shifted = random_shift(images, 2, generator=torch.Generator().manual_seed(0))
    offsets = []
    for image, out in zip(images.numpy(), shifted.numpy(), strict=True):
        padded = np.pad(image, ((0, 0), (2, 2), (2, 2)), mode="edge")
        matches = [
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if np.array_equal(padded[:, dy : dy + 6, dx : dx + 7], out)
        ]
        assert matches, "the shifted image is no crop of the padded one"
        offsets.append(matches[0])
    assert len(set(offsets)) > 1  # the images are shifted independently
    assert random_shift(images, 0).equal(images)


def test_random_shift_covers_every_offset():
    image = torch.arange(9.0).reshape(1, 1, 3, 3).expand(400, 1, 3, 3)
    shifted = random_shift(image, 1, generator=torch.Generator().manual_seed(1))
    assert len({tuple(out.flatten().tolist()) for out in shifted}) == 9


def test_image_stats_are_the_channel_moments():
    frames = torch.randint(0, 256, (7, 3, 5, 4), dtype=torch.uint8)
    loc, scale = image_stats(frames)
    values = frames.numpy().astype(np.float64) / 255
    np.testing.assert_allclose(loc, values.mean((0, 2, 3)), rtol=1e-6)
    np.testing.assert_allclose(scale, values.std((0, 2, 3)), rtol=1e-5)
    constant = torch.full((3, 3, 2, 2), 7, dtype=torch.uint8)
    assert image_stats(constant)[1].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="uint8"):
        image_stats(frames.float())


# ---- encoders ------------------------------------------------------------------------------


def test_resnet18_has_torchvisions_parameters():
    state = ResNet18().state_dict()
    # torchvision's resnet18: 11,689,512 parameters, of which its classifier fc (512 x 1000
    # + 1000) is left out here
    parameters = sum(p.numel() for p in ResNet18().parameters())
    assert parameters == 11_689_512 - 513_000
    expected = {
        "conv1.weight": (64, 3, 7, 7),
        "bn1.running_mean": (64,),
        "layer1.0.conv1.weight": (64, 64, 3, 3),
        "layer2.0.downsample.0.weight": (128, 64, 1, 1),
        "layer2.0.downsample.1.running_var": (128,),
        "layer3.1.conv2.weight": (256, 256, 3, 3),
        "layer4.1.bn2.weight": (512,),
    }
    for key, shape in expected.items():
        assert tuple(state[key].shape) == shape, key
    # 20 convolutions and BatchNorms (5 entries each): 17 + 3 downsampling pairs
    assert len(state) == 20 * 1 + 20 * 5


def test_backbone_weights_load_from_a_state_dict_file(tmp_path):
    source = ResNet18()
    state = {
        **source.state_dict(),
        "fc.weight": torch.zeros(1000, 512),
        "fc.bias": torch.zeros(1000),
    }
    torch.save(state, tmp_path / "resnet18.pt")
    target = ResNet18()
    load_backbone_weights(target, tmp_path / "resnet18.pt")
    assert all(
        torch.equal(a, b)
        for a, b in zip(source.state_dict().values(), target.state_dict().values(), strict=True)
    )

    del state["layer3.0.conv1.weight"]
    torch.save(state, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match="missing.*layer3.0.conv1.weight"):
        load_backbone_weights(target, tmp_path / "partial.pt")
    with pytest.raises(FileNotFoundError, match="no file"):
        load_backbone_weights(target, tmp_path / "absent.pt")
    torch.save(ConvNet(8).state_dict(), tmp_path / "conv.pt")
    with pytest.raises(ValueError, match="is not a ResNet18 state_dict"):
        load_backbone_weights(target, tmp_path / "conv.pt")
    # the right names at the wrong size (a wider network's file): named, nothing loaded
    state["layer3.0.conv1.weight"] = torch.zeros(256, 128, 3, 1)
    torch.save(state, tmp_path / "wide.pt")
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(
        ValueError,
        match=r"layer3.0.conv1.weight must be shaped \(256, 128, 3, 3\).*\(256, 128, 3, 1\)",
    ):
        load_backbone_weights(target, tmp_path / "wide.pt")
    assert all(torch.equal(before[k], v) for k, v in target.state_dict().items())


def test_frozen_batch_norm_is_batch_norm_at_its_stored_statistics(tmp_path):
    trained = torch.nn.BatchNorm2d(4)
    with torch.no_grad():
        trained.weight.uniform_(0.5, 2.0)
        trained.bias.normal_()
    trained.running_mean.normal_()
    trained.running_var.uniform_(0.5, 3.0)
    frozen = FrozenBatchNorm2d(4)
    frozen.load_state_dict(
        {k: v for k, v in trained.state_dict().items() if k != "num_batches_tracked"}
    )
    x = torch.randn(6, 4, 5, 7)
    m, v = trained.running_mean, trained.running_var
    expected = (x - m.view(1, 4, 1, 1)) / (v.view(1, 4, 1, 1) + 1e-5).sqrt()
    expected = expected * trained.weight.view(1, 4, 1, 1) + trained.bias.view(1, 4, 1, 1)
    frozen.train()  # training mode changes nothing: the statistics are not the batch's
    torch.testing.assert_close(frozen(x), expected.detach())
    assert list(frozen.parameters()) == []
    # a ResNet-18 with frozen norms loads a training one's file and has nothing to train there
    source = ResNet18()
    torch.save(source.state_dict(), tmp_path / "resnet18.pt")
    frozen_net = ResNet18(batch_norm="frozen")
    load_backbone_weights(frozen_net, tmp_path / "resnet18.pt")
    images = torch.randn(2, 3, 32, 32)
    torch.testing.assert_close(frozen_net.train()(images), source.eval()(images))
    assert sum(p.numel() for p in frozen_net.parameters()) == sum(
        p.numel() for n, p in source.named_parameters() if "bn" not in n and "downsample.1" not in n
    )
    with pytest.raises(ValueError, match="batch_norm must be one of"):
        ResNet18(batch_norm="group")


class Recorder(torch.nn.Module):
    """A backbone that keeps what it was given and returns its per-channel means."""

    out_features = 3

    def forward(self, images):
        self.seen = images
        return images.mean((-2, -1))


def test_camera_encoder_normalises_each_camera_by_its_stats():
    stats = {"a": (torch.tensor([0.5, 0.2, 0.1]), torch.tensor([0.25, 0.5, 2.0]))}
    encoder = CameraEncoder({"a": (4, 5), "b": (2, 3)}, stats=stats).eval()
    encoder.backbone = Recorder()
    images = {
        "a": torch.randint(0, 256, (2, 6, 3, 4, 5), dtype=torch.uint8),
        "b": torch.randint(0, 256, (2, 6, 3, 2, 3), dtype=torch.uint8),
    }
    td = TensorDict({("pixels", k): v for k, v in images.items()}, [2, 6])
    features = encoder(td)
    assert features.shape == (2, 6, 6)
    a = images["a"].double() / 255
    expected_a = (a - stats["a"][0].double().view(3, 1, 1)) / stats["a"][1].double().view(3, 1, 1)
    expected_b = images["b"].double() / 255  # no stats: 0 and 1
    torch.testing.assert_close(features[..., :3], expected_a.mean((-2, -1)).float())
    torch.testing.assert_close(features[..., 3:], expected_b.mean((-2, -1)).float())


def test_act_trains_on_the_images_it_selected_with():
    from autospeed_rl.modules import ACTChunkPolicy, RatioHead
    from autospeed_rl.objectives import AutoSpeedLoss

    encoder = CameraEncoder({"a": (12, 12)}, features=3, shift=2)
    encoder.backbone = Recorder()  # of ConvNet(3)'s output size
    seen = []
    encoder.backbone.register_forward_hook(lambda module, args, out: seen.append(args[0]))
    small = dict(hidden_dim=16, nheads=2, num_encoder_layers=1, num_decoder_layers=1)
    policy = ACTChunkPolicy(5, 2, 4, camera_encoder=encoder, **small)
    loss = AutoSpeedLoss(policy, RatioHead(16, [1.0, 2.0]), ratios=[1.0, 2.0], horizon=4)
    batch = TensorDict(
        {
            "observation": torch.randn(6, 5),
            ("pixels", "a"): torch.randint(0, 256, (6, 3, 12, 12), dtype=torch.uint8),
            ("autospeed", "candidates"): torch.randn(6, 2, 4, 2),
        },
        [6],
    )
    loss(batch)
    # one (randomly shifted) pass: the CVAE's loss reads the images the selection read
    assert len(seen) == 1


def test_camera_encoder_shifts_only_while_training():
    encoder = CameraEncoder({"a": (8, 8)}, features=4, shift=2)
    td = TensorDict(
        {("pixels", "a"): torch.randint(0, 256, (16, 3, 8, 8), dtype=torch.uint8)}, [16]
    )
    encoder.eval()
    assert encoder(td).equal(encoder(td))
    encoder.train()
    assert not encoder(td).equal(encoder(td))


def test_camera_encoder_refuses_bad_images():
    encoder = CameraEncoder({"a": (8, 8)}, features=4)
    good = torch.zeros(2, 3, 8, 8, dtype=torch.uint8)
    with pytest.raises(
        KeyError, match=r"\('pixels', 'a'\) are missing \(cameras under 'pixels': none"
    ):
        encoder(TensorDict({}, [2]))
    with pytest.raises(KeyError, match=r"cameras under 'pixels': \['b'\]"):
        encoder(TensorDict({("pixels", "b"): good}, [2]))
    with pytest.raises(ValueError, match=r"must be uint8 \[\*B, 3, 8, 8\], got torch.float32"):
        encoder(TensorDict({("pixels", "a"): good.float()}, [2]))
    with pytest.raises(ValueError, match=r"got torch.uint8 \(2, 3, 8, 9\)"):
        encoder(TensorDict({("pixels", "a"): torch.zeros(2, 3, 8, 9, dtype=torch.uint8)}, [2]))
    with pytest.raises(ValueError, match="backbone must be one of"):
        CameraEncoder({"a": (8, 8)}, backbone="vit")
    with pytest.raises(ValueError, match="not among"):
        CameraEncoder({"a": (8, 8)}, stats={"b": (torch.zeros(3), torch.ones(3))})
    with pytest.raises(ValueError, match=r"stats\['a'\] must be \(loc, scale\), each \[3\]"):
        CameraEncoder({"a": (8, 8)}, stats={"a": (torch.zeros(1), torch.ones(3))})
    with pytest.raises(ValueError, match=r"stats\['a'\] must be finite .*scale \[1.0, 0.0, 1.0\]"):
        CameraEncoder({"a": (8, 8)}, stats={"a": (torch.zeros(3), torch.tensor([1.0, 0, 1]))})
    with pytest.raises(ValueError, match="ResNet-18 gives 512 per camera"):
        CameraEncoder({"a": (8, 8)}, backbone="resnet18", features=64)
    with pytest.raises(ValueError, match="the conv backbone has no batch norm"):
        CameraEncoder({"a": (8, 8)}, batch_norm="frozen")
    with pytest.raises(ValueError, match="batch_norm must be one of"):
        CameraEncoder({"a": (8, 8)}, backbone="resnet18", batch_norm="eval")
    with pytest.raises(ValueError, match="features must be an integer >= 1 or None, got 0"):
        CameraEncoder({"a": (8, 8)}, features=0)


@pytest.mark.parametrize("head", ["mlp", "flow", "act"])
def test_the_loss_trains_the_image_encoder(head):
    from autospeed_rl.modules import ACTChunkPolicy, RatioHead
    from autospeed_rl.objectives import AutoSpeedLoss

    ratios, horizon = [1.0, 2.0], 4
    encoder = CameraEncoder({"a": (12, 12)}, features=8, shift=1)
    if head == "act":
        small = dict(hidden_dim=16, nheads=2, num_encoder_layers=1, num_decoder_layers=1)
        policy = ACTChunkPolicy(5, 2, horizon, camera_encoder=encoder, **small)
    else:
        small = dict(hidden=16, feature_dim=16, trunk_cells=(16,), num_steps=2)
        policy = make_chunk_policy(5, 2, horizon, head=head, camera_encoder=encoder, **small)
    loss = AutoSpeedLoss(policy, RatioHead(16, ratios), ratios=ratios, horizon=horizon)
    batch = TensorDict(
        {
            "observation": torch.randn(6, 5),
            ("pixels", "a"): torch.randint(0, 256, (6, 3, 12, 12), dtype=torch.uint8),
            ("autospeed", "candidates"): torch.randn(6, 2, horizon, 2),
        },
        [6],
    )
    before = [p.detach().clone() for p in encoder.backbone.parameters()]
    terms = loss(batch)
    sum(v for k, v in terms.items() if k.startswith("loss_")).backward()
    torch.optim.SGD(loss.parameters(), lr=0.1).step()
    after = encoder.backbone.parameters()
    assert all(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


# ---- the simulators' demonstrations and a pixel policy end to end --------------------------


@pytest.mark.slow
def test_metaworld_frames_are_what_the_camera_saw_before_each_action(tmp_path):
    pytest.importorskip("metaworld")
    from autospeed_rl.data import DemoSettings, collect_metaworld
    from autospeed_rl.envs.metaworld import MetaWorldEnv

    camera = dict(cameras=("corner2",), image_size=(16, 16), render_quality="fast")
    settings = DemoSettings(("reach-v3",), 1, pace_model="human", pace_min=0.15, **camera)
    collect_metaworld(settings, tmp_path / "data", progress=False)
    rows, meta = load_demonstrations(tmp_path / "data")
    assert meta["cameras"] == {"corner2": [16, 16]} and meta["render_quality"] == "fast"
    assert meta["settings"]["cameras"] == ["corner2"]
    # replayed from its seed (the last attempt's: attempt a of task 0 uses seed a)
    env = MetaWorldEnv(
        "reach-v3", pixels=True, camera="corner2", size=(16, 16), render_quality="fast"
    )
    env.set_seed(meta["attempts"] - 1)
    td = env.reset()
    for step in range(rows.shape[0]):
        assert td["pixels", "corner2"].equal(rows["pixels", "corner2"][step]), step
        td["action"] = rows["action"][step]
        td = env.step(td)["next"]
    env.close()


@pytest.mark.slow
def test_aloha_frames_are_recorded_with_the_state():
    pytest.importorskip("gym_aloha")
    from autospeed_rl.data.aloha_demos import AlohaDemoSettings, record_episode
    from autospeed_rl.envs.aloha import AlohaEnv

    camera = dict(cameras=("top", "angle"), image_size=(12, 16), render_quality="fast")
    settings = AlohaDemoSettings(("transfer_cube",), 1, **camera)
    episode = record_episode("transfer_cube", 3, settings)
    assert episode is not None
    for name in ("top", "angle"):
        assert episode["pixels", name].shape == (episode.shape[0], 3, 12, 16)
    length = episode.shape[0]
    env = AlohaEnv(
        "transfer_cube", max_steps=length + 1, end_on_success=False, pixels=True,
        camera=["top", "angle"], size=(12, 16), render_quality="fast",
    )  # fmt: skip
    env.set_seed(3)  # replayed from its seed: each frame is the one before the step's action
    td = env.reset()
    for step in range(length):
        for name in ("top", "angle"):
            assert td["pixels", name].equal(episode["pixels", name][step]), (name, step)
        td["action"] = episode["action"][step]
        td = env.step(td)["next"]
    assert not episode["pixels", "top"][-1].equal(episode["pixels", "top"][0])  # the arms moved
    env.close()


def test_fast_rendering_leaves_the_effects_out():
    pytest.importorskip("metaworld")
    from autospeed_rl.envs.metaworld import MetaWorldEnv

    images = {}
    for quality in ("full", "fast"):
        env = MetaWorldEnv("reach-v3", pixels=True, size=(24, 24), render_quality=quality)
        env.set_seed(0)
        images[quality] = env.reset()["pixels", "corner2"]
        env.close()
    assert images["full"].shape == images["fast"].shape == (3, 24, 24)
    assert not images["full"].equal(images["fast"])
    with pytest.raises(ValueError, match="quality must be one of"):
        MetaWorldEnv("reach-v3", pixels=True, render_quality="best")


def test_camera_options_render_the_policys_cameras_as_recorded():
    from omegaconf import OmegaConf

    from autospeed_rl.makers import camera_options

    def config(cameras):
        return OmegaConf.create({"model": {"image": {"cameras": cameras}}})

    meta = {"cameras": {"top": [12, 16], "angle": [12, 16]}, "render_quality": "fast"}
    assert camera_options(config(["angle"]), meta) == {
        "pixels": True,
        "camera": ["angle"],
        "size": (12, 16),
        "render_quality": "fast",
    }
    assert camera_options(config([]), meta) == {}  # a state-only policy renders nothing
    with pytest.raises(ValueError, match=r"cameras the dataset recorded \(\['angle', 'top'\]\)"):
        camera_options(config(["wrist"]), meta)
    mixed = {**meta, "cameras": {"top": [12, 16], "angle": [24, 32]}}
    with pytest.raises(ValueError, match="at different sizes"):
        camera_options(config(["top", "angle"]), mixed)
    imported = {"cameras": {"top": [12, 16]}}
    with pytest.raises(ValueError, match="meta.json has no render_quality"):
        camera_options(config(["top"]), imported)
