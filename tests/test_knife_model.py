"""KnifeNet: architecture, trainable sets, freezing (bit-identical params, BatchNorm in eval), weight loading,
checkpoint round trip, label scaling."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
import torchvision
from torch import nn

from knife_net import (
    KnifeNet,
    LabelScaler,
    ModelConfig,
    build_model,
    imagenet_weights_path,
    load_checkpoint,
    save_checkpoint,
)

SMALL = ModelConfig(width_mult=0.35, head=(64, 32, 16))
RANGES = {"dx_mm": [0.0, 20.0], "dz_mm": [0.0, 30.0], "dphi_deg": [0.0, 45.0]}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def hub_dir(tmp_path):
    old = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    yield tmp_path / "hub"
    torch.hub.set_dir(old)


def test_architecture_four_layer_head():
    m = KnifeNet(ModelConfig())
    linears = [x for x in m.head if isinstance(x, nn.Linear)]
    assert [(x.in_features, x.out_features) for x in linears] == [(1280, 512), (512, 256), (256, 64), (64, 3)]
    relus = [x for x in m.head if isinstance(x, nn.ReLU)]
    assert len(relus) == 3 and isinstance(m.head[-1], nn.Linear), "ReLU hidden layers, linear output"
    assert not hasattr(m, "classifier")
    y = m.eval()(torch.zeros(2, 3, 64, 64))
    assert y.shape == (2, 3)


@pytest.mark.parametrize(
    ("trainable", "blocks"),
    [("last5", [18]), ("head", []), ("all", list(range(19))), (3, [16, 17, 18]), ("2", [17, 18])],
)
def test_trainable_sets(trainable, blocks):
    m = KnifeNet(ModelConfig(width_mult=0.35, trainable=trainable))
    got = [i for i, b in enumerate(m.features) if all(p.requires_grad for p in b.parameters())]
    frozen = [i for i, b in enumerate(m.features) if not any(p.requires_grad for p in b.parameters())]
    assert got == blocks and sorted(got + frozen) == list(range(19))
    assert all(p.requires_grad for p in m.head.parameters())
    if trainable == "last5":  # thesis: the four added layers + the last backbone layer (1x1 conv 320→1280, BN, ReLU6)
        last = m.features[-1]
        assert isinstance(last[0], nn.Conv2d) and last[0].kernel_size == (1, 1) and last[0].out_channels == 1280
        n_layers = 4 + 1
        assert len([x for x in m.head if isinstance(x, nn.Linear)]) + len(blocks) == n_layers


def test_bad_trainable_names_value():
    with pytest.raises(ValueError, match="model.trainable = 'some'"):
        KnifeNet(ModelConfig(trainable="some"))
    with pytest.raises(ValueError, match=r"model.trainable = 25: expected an int in \[0, 19\]"):
        KnifeNet(ModelConfig(trainable=25))


def test_freezing_keeps_frozen_bit_identical_and_bn_in_eval():
    torch.manual_seed(0)
    m = build_model(SMALL)  # last5
    before = {k: v.clone() for k, v in m.state_dict().items()}
    opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-2, weight_decay=0.1)
    m.train()
    frozen_bn = [x for x in m.features[:-1].modules() if isinstance(x, nn.BatchNorm2d)]
    assert frozen_bn and all(not b.training for b in frozen_bn), "frozen BatchNorm must stay in eval mode"
    assert m.features[-1][1].training and m.head.training
    for _ in range(3):
        x = torch.randn(8, 3, 48, 48) * 2 + 1  # statistics far from the init's running mean/var
        loss = nn.functional.mse_loss(m(x), torch.rand(8, 3))
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.train()  # calling train() again must not unfreeze the BN mode
    assert all(not b.training for b in frozen_bn)
    after = m.state_dict()
    n_frozen_blocks = len(m.features) - 1
    for k, v in before.items():
        frozen = k.startswith("features.") and int(k.split(".")[1]) < n_frozen_blocks
        if frozen:
            assert torch.equal(after[k], v), f"frozen tensor {k} changed (params and BN running stats must not move)"
    for k in (
        "features.18.0.weight",
        "features.18.1.running_mean",
        "features.18.1.num_batches_tracked",
        "head.0.weight",
    ):
        assert not torch.equal(after[k], before[k]), f"trainable tensor {k} did not change"
    assert all(m.features[i][0].weight.grad is None for i in (0,)), "frozen parameters get no gradient"


def test_imagenet_weights_from_local_hub_file(hub_dir):
    path, url = imagenet_weights_path()
    assert path.parent == hub_dir / "checkpoints" and path.name == url.rsplit("/", 1)[1]
    torch.manual_seed(1)
    ref = torchvision.models.mobilenet_v2(weights=None)
    path.parent.mkdir(parents=True)
    torch.save(ref.state_dict(), path)
    m = build_model(ModelConfig(), weights="imagenet")
    for k, v in ref.state_dict().items():
        if k.startswith("features."):
            assert torch.equal(m.state_dict()[k], v), k
    with torch.no_grad():
        feats = ref.eval().features(torch.ones(1, 3, 64, 64))
        np.testing.assert_allclose(m.eval().features(torch.ones(1, 3, 64, 64)).numpy(), feats.numpy(), rtol=0, atol=0)


def test_imagenet_missing_file_names_path_and_url(hub_dir):
    path, url = imagenet_weights_path()
    with pytest.raises(FileNotFoundError, match=re.escape(str(path))) as e:
        build_model(ModelConfig(), weights="imagenet")
    assert url in str(e.value)
    with pytest.raises(ValueError, match="width_mult = 1.0"):
        build_model(SMALL, weights="imagenet")


def test_weights_from_path_and_mismatch(tmp_path):
    torch.manual_seed(2)
    ref = torchvision.models.mobilenet_v2(weights=None, width_mult=0.35)
    torch.save(ref.state_dict(), tmp_path / "tv.pth")
    m = build_model(SMALL, weights=tmp_path / "tv.pth")
    assert torch.equal(m.features[3].conv[0][0].weight, ref.features[3].conv[0][0].weight)
    with pytest.raises(ValueError, match="do not fit this model"):
        build_model(ModelConfig(width_mult=0.5), weights=tmp_path / "tv.pth")
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        build_model(SMALL, weights=tmp_path / "nope.pth")


def test_checkpoint_round_trip_and_transfer(tmp_path):
    torch.manual_seed(3)
    m = build_model(SMALL, channels_last=True)
    with torch.no_grad():  # make BN buffers non-trivial
        m.features[-1][1].running_mean.uniform_(-1, 1)
    pp = {"roi": [0.1, 0.0, 0.9, 1.0], "input_size": 48, "contrast": 1.2, "brightness": 5.0}
    path = save_checkpoint(
        tmp_path / "c.pt", m, preprocess=pp, label_ranges=RANGES, dataset_hash="abc", epoch=7, metrics={"x": 1.0}
    )
    m2, ck = load_checkpoint(path)
    assert ck["format"] == "cfw-knife-checkpoint" and ck["version"] == 1 and ck["epoch"] == 7
    assert ck["dataset_hash"] == "abc" and ck["preprocess"] == pp and ck["label_ranges"] == RANGES
    assert m2.label_ranges == RANGES and m2.preprocess == pp and ck["model"]["head"] == [64, 32, 16]
    x = torch.randn(4, 3, 48, 48)
    torch.testing.assert_close(m2(x), m.eval()(x), rtol=1e-5, atol=1e-6)
    assert not m2.training
    # transfer: backbone + head from our checkpoint
    t = build_model(SMALL, weights=path)
    torch.testing.assert_close(t.eval()(x), m2(x), rtol=1e-5, atol=1e-6)
    t2 = build_model(SMALL, weights=path, include_head=False)
    assert torch.equal(t2.features[-1][1].running_mean, m.features[-1][1].running_mean)
    assert not torch.equal(t2.head[0].weight, m.head[0].weight)
    # wrong format / version
    bad = torch.load(path, weights_only=True)
    bad["version"] = 99
    torch.save(bad, tmp_path / "v.pt")
    with pytest.raises(ValueError, match="version 99"):
        load_checkpoint(tmp_path / "v.pt")
    torch.save({"format": "other"}, tmp_path / "f.pt")
    with pytest.raises(ValueError, match="format 'other', expected 'cfw-knife-checkpoint'"):
        load_checkpoint(tmp_path / "f.pt")
    assert not list(tmp_path.glob(".*.tmp"))


def test_channels_last_matches():
    torch.manual_seed(4)
    m = build_model(SMALL).eval()
    x = torch.randn(2, 3, 64, 64)
    ref = m(x)
    m = m.to(memory_format=torch.channels_last)
    torch.testing.assert_close(m(x.contiguous(memory_format=torch.channels_last)), ref, rtol=1e-4, atol=1e-5)


def test_label_scaler():
    s = LabelScaler({"dx_mm": [0, 20], "dz_mm": [-5, 30], "dphi_deg": [0, 45]})
    y = np.array([[10.0, 12.5, 45.0], [0.0, -5.0, 0.0]])
    np.testing.assert_allclose(s.normalize(y), [[0.5, 0.5, 1.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(s.denormalize(s.normalize(y)), y)
    t = torch.tensor(y, dtype=torch.float32)
    torch.testing.assert_close(s.denormalize(s.normalize(t)), t)
    with pytest.raises(ValueError, match=r"label_ranges\['dz_mm'\] = \[3, 3\]"):
        LabelScaler({"dx_mm": [0, 1], "dz_mm": [3, 3], "dphi_deg": [0, 1]})
