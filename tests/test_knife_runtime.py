"""Runtime KnifeEstimator: equals the model's forward on the same preprocessing, batching, export, validation.

The reference everywhere is computed independently of the estimator: ``preprocess_image`` → the un-fused,
un-traced ``KnifeNet`` in eval mode → ``LabelScaler.denormalize``. Comparisons are made in the normalized label
space (``(y - lo) / span``) with ``atol = 1e-5`` (= 1e-5 of each label's range) on the CPU; CUDA allows
``2e-3`` because cuDNN convolutions may run in TF32.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import knife_net
from knife_net import (
    KnifeEstimate,
    KnifeEstimator,
    LabelScaler,
    ModelConfig,
    PreprocessParams,
    build_model,
    fold_batchnorm,
    load_torchscript_meta,
    preprocess_image,
    save_checkpoint,
)

RANGES = {"dx_mm": [0.0, 20.0], "dz_mm": [-2.0, 30.0], "dphi_deg": [0.0, 45.0]}
PRE = PreprocessParams(roi=(0.1, 0.05, 0.95, 0.9), input_size=64, contrast=1.2, brightness=-10.0, blur_sigma_px=0.7)
ATOL = 1e-5  # normalized label space


def _randomize(model: torch.nn.Module, seed: int = 0) -> None:
    """Fan-in conv init (torchvision's fan-out init makes an untrained MobileNetV2 ~input-independent) and
    non-trivial BatchNorm statistics, so that the outputs vary with the image and BN folding is exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                torch.nn.init.kaiming_normal_(m.weight, mode="fan_in", generator=g)
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
                m.running_var.copy_(0.5 + torch.rand(n, generator=g))
                m.weight.copy_(0.5 + torch.rand(n, generator=g))
                m.bias.copy_(0.4 * torch.rand(n, generator=g) - 0.2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    net = build_model(ModelConfig(head=(32, 16, 8))).eval()
    _randomize(net)
    return net


@pytest.fixture(scope="module")
def ckpt(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("knife_rt") / "model.pt"
    save_checkpoint(path, model, preprocess=PRE, label_ranges=RANGES, dataset_hash="abc", epoch=3)
    return path


@pytest.fixture(scope="module")
def est(ckpt):
    """The default CPU estimator (the OpenCV DNN backend)."""
    return KnifeEstimator.from_checkpoint(ckpt, device="cpu")


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    # a few distinct frames: shifted patterns with some structure, plus noise
    return np.stack([np.roll(base, 7 * i, axis=1) // (1 + i % 2) for i in range(5)]).astype(np.uint8)


def _reference(model, imgs: np.ndarray) -> np.ndarray:
    x = np.stack([preprocess_image(im, PRE) for im in imgs])
    with torch.inference_mode():
        y = model(torch.from_numpy(x)).double().numpy()
    return LabelScaler(RANGES).denormalize(y)


def _norm(y: np.ndarray) -> np.ndarray:
    return LabelScaler(RANGES).normalize(np.asarray(y, dtype=np.float64))


@pytest.mark.parametrize(
    "opts",
    [
        None,  # OpenCV DNN
        {"backend": "torch"},  # BN folded, traced + frozen, channels-last
        {"backend": "torch", "fuse_bn": False, "jit": False},
        {"backend": "torch", "channels_last": False},
    ],
)
def test_matches_model_forward(model, ckpt, est, images, opts):
    est = est if opts is None else KnifeEstimator.from_checkpoint(ckpt, device="cpu", **opts)
    ref = _reference(model, images)
    got = est(images)
    assert got.dtype == np.float64 and got.shape == (len(images), 3)
    np.testing.assert_allclose(_norm(got), _norm(ref), rtol=0, atol=ATOL, err_msg=f"estimator {opts} vs reference")
    one = est(images[0])
    assert one.shape == (3,)
    np.testing.assert_allclose(_norm(one), _norm(ref[0]), rtol=0, atol=ATOL, err_msg="single image")
    # the labels are not constant over the frames, so the comparison is not vacuous
    assert np.ptp(ref, axis=0).max() > 1e-3


@pytest.mark.parametrize("backend", ["opencv", "torch"])
def test_batch_equals_per_image_and_chunking(ckpt, images, backend):
    est = KnifeEstimator.from_checkpoint(ckpt, device="cpu", batch_size_max=2, backend=backend)
    per = np.stack([est(im) for im in images])
    np.testing.assert_allclose(_norm(est(images)), _norm(per), rtol=0, atol=ATOL, err_msg="array batch (chunks of 2)")
    np.testing.assert_allclose(_norm(est(list(images))), _norm(per), rtol=0, atol=ATOL, err_msg="list batch")
    x = np.stack([preprocess_image(im, PRE) for im in images])
    np.testing.assert_allclose(_norm(est.predict_preprocessed(x)), _norm(per), rtol=0, atol=ATOL, err_msg="preproc")
    t = est.predict_tensor(torch.from_numpy(x[:2])).double().numpy()
    np.testing.assert_allclose(_norm(t), _norm(per[:2]), rtol=0, atol=ATOL, err_msg="predict_tensor")
    e = est.estimate(images[0])
    assert isinstance(e, KnifeEstimate)
    np.testing.assert_allclose([e.dx_mm, e.dz_mm, e.dphi_deg], per[0], rtol=0, atol=1e-12)


def test_checkpoint_round_trip(model, est, images):
    assert est.preprocess == PRE
    assert est.label_ranges == RANGES
    assert est.meta["dataset_hash"] == "abc" and est.meta["epoch"] == 3
    direct = KnifeEstimator(model, PRE, RANGES, device="cpu")
    np.testing.assert_allclose(est(images), direct(images), rtol=0, atol=1e-9, err_msg="checkpoint vs in-memory model")


def test_fold_batchnorm_preserves_forward(model):
    import copy

    x = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    fused = fold_batchnorm(copy.deepcopy(model).eval())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    with torch.inference_mode():
        np.testing.assert_allclose(fused(x).numpy(), model(x).numpy(), rtol=0, atol=ATOL, err_msg="BN folding")
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(copy.deepcopy(model).train())


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:FutureWarning")
def test_torchscript_export(est, images, tmp_path):
    path = est.export_torchscript(tmp_path / "knife.ts.pt")
    ts = torch.jit.load(str(path))
    x = np.stack([preprocess_image(im, PRE) for im in images])
    with torch.inference_mode():
        y = ts(torch.from_numpy(x)).double().numpy()
    np.testing.assert_allclose(_norm(y), _norm(est(images)), rtol=0, atol=ATOL, err_msg="TorchScript export")
    meta = load_torchscript_meta(path)
    assert PreprocessParams.from_dict(meta["preprocess"]) == PRE
    assert meta["label_ranges"] == RANGES and meta["label_keys"] == ["dx_mm", "dz_mm", "dphi_deg"]


def test_onnx_export(model, est, images, tmp_path):
    """The exported file is valid ONNX and, run by OpenCV DNN, gives the reference labels."""
    import cv2
    import onnx

    path = est.export_onnx(tmp_path / "knife.onnx")
    onnx.checker.check_model(str(path))
    net = cv2.dnn.readNetFromONNX(str(path))
    net.setInput(np.stack([preprocess_image(im, PRE) for im in images]))
    y = net.forward().astype(np.float64)
    np.testing.assert_allclose(_norm(y), _norm(_reference(model, images)), rtol=0, atol=ATOL, err_msg="ONNX via cv2")


def test_bad_images(est):
    img = np.zeros((48, 64, 3), np.uint8)
    for bad, match in [
        (img.astype(np.float32), "float32"),
        (img[..., 0], r"\(48, 64\)"),
        (np.zeros((48, 64, 4), np.uint8), r"\(48, 64, 4\)"),
        (np.zeros((0, 48, 64, 3), np.uint8), r"\(0, 48, 64, 3\)"),
        ([], "empty"),
        ([img, img.astype(np.int16)], r"images\[1\].*int16"),
        ("frame.png", "str"),
    ]:
        with pytest.raises(ValueError, match=match):
            est(bad)
    with pytest.raises(ValueError, match=r"\(B >= 1, 3, 64, 64\)"):
        est.predict_preprocessed(np.zeros((2, 3, 32, 32), np.float32))
    with pytest.raises(ValueError, match="float64"):
        est.predict_preprocessed(np.zeros((2, 3, 64, 64), np.float64))
    with pytest.raises(ValueError, match=r"one uint8 \(H, W, 3\).*\(2, 48, 64, 3\)"):
        est.estimate(np.zeros((2, 48, 64, 3), np.uint8))


def test_bad_checkpoints_and_options(model, tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        KnifeEstimator.from_checkpoint(tmp_path / "missing.pt", device="cpu")
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else", "version": 1}, other)
    with pytest.raises(ValueError, match="something-else"):
        KnifeEstimator.from_checkpoint(other, device="cpu")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="garbage.pt"):
        KnifeEstimator.from_checkpoint(garbage, device="cpu")
    with pytest.raises(ValueError, match="precision='fp8'"):
        KnifeEstimator(model, PRE, RANGES, device="cpu", precision="fp8")
    with pytest.raises(ValueError, match="batch_size_max=0"):
        KnifeEstimator(model, PRE, RANGES, device="cpu", batch_size_max=0)
    with pytest.raises(ValueError, match="backend='onnxruntime'"):
        KnifeEstimator(model, PRE, RANGES, device="cpu", backend="onnxruntime")
    for kw, match in (({"precision": "bf16"}, "precision='bf16'"), ({"jit": True}, "jit=True")):
        with pytest.raises(ValueError, match=match):
            KnifeEstimator(model, PRE, RANGES, device="cpu", backend="opencv", **kw)


def test_device_matches_cpu(device, model, ckpt, images):
    """CPU always; on CUDA: CUDA-graph path (one graph per batch size) equals the CPU reference."""
    est = KnifeEstimator.from_checkpoint(ckpt, device=str(device))
    ref = _reference(model, images)
    atol = 2e-3 if device.is_cuda else ATOL
    for _ in range(2):  # first call captures, second replays
        np.testing.assert_allclose(_norm(est(images)), _norm(ref), rtol=0, atol=atol, err_msg=f"{device} batch")
        np.testing.assert_allclose(_norm(est(images[1])), _norm(ref[1]), rtol=0, atol=atol, err_msg=f"{device} one")
    if device.is_cuda:  # frames go to the GPU as they are: one graph (preprocessing + network) per batch size
        assert est.device_preprocess
        assert set(est._graphs) == {(1, *images.shape[1:3]), (len(images), *images.shape[1:3])}
        assert all(e.graph is not None for e in est._graphs.values())
        eager = KnifeEstimator.from_checkpoint(ckpt, device=str(device), cuda_graph=False)
        np.testing.assert_allclose(eager(images), est(images), rtol=0, atol=1e-4, err_msg="graph vs eager")


@pytest.mark.parametrize("graph", [True, False])
def test_device_preprocess_matches_reference(device, model, ckpt, images, graph):
    """Frames preprocessed by DevicePreprocess on the model's device: the OpenCV-path reference, for an array
    batch, chunks, a list of frames of two sizes and one frame (PRE's steps are bit-exact there)."""
    est = KnifeEstimator.from_checkpoint(
        ckpt, device=str(device), backend="torch", device_preprocess=True, batch_size_max=3, cuda_graph=graph
    )
    atol = 2e-3 if device.is_cuda else ATOL
    small = [im[:90, :130].copy() for im in images[:2]]
    mixed = [images[0], small[0], small[1], images[1]]
    ref_mixed = np.concatenate([_reference(model, images[:1]), _reference(model, np.stack(small)),
                                _reference(model, images[1:2])])  # fmt: skip
    for _ in range(2):  # on CUDA with graphs: first call captures, second replays
        np.testing.assert_allclose(_norm(est(images)), _norm(_reference(model, images)), rtol=0, atol=atol)
        np.testing.assert_allclose(_norm(est(mixed)), _norm(ref_mixed), rtol=0, atol=atol, err_msg="mixed sizes")
        np.testing.assert_allclose(_norm(est(images[2])), _norm(_reference(model, images[2:3])[0]), rtol=0, atol=atol)
    if device.is_cuda and graph:
        assert {(3, 120, 160), (2, 120, 160), (2, 90, 130), (1, 120, 160)} <= set(est._graphs)


def test_device_preprocess_options(model):
    assert not KnifeEstimator(model, PRE, RANGES, device="cpu").device_preprocess  # CPU default: OpenCV
    with pytest.raises(ValueError, match="device_preprocess=True needs backend='torch'"):
        KnifeEstimator(model, PRE, RANGES, device="cpu", backend="opencv", device_preprocess=True)


def test_exports_listed():
    for name in ("KnifeEstimator", "KnifeEstimate", "fold_batchnorm", "load_torchscript_meta", "DevicePreprocess"):
        assert hasattr(knife_net, name)
