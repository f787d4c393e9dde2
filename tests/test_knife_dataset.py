"""Knife dataset format: writer → loader round trip, named errors for malformed sets, splits by state."""

from __future__ import annotations

import csv
import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from knife_net import (
    DatasetError,
    DatasetWriter,
    PreprocessParams,
    assign_splits,
    dataset_hash,
    load_dataset,
    normalize_uint8,
    preprocess_image,
)

RANGES = {"dx_mm": [0.0, 20.0], "dz_mm": [0.0, 30.0], "dphi_deg": [0.0, 45.0]}


def toy_meta(width: int = 64, height: int = 48, input_size: int = 32) -> dict:
    k = [[60.0, 0.0, width / 2], [0.0, 60.0, height / 2], [0.0, 0.0, 1.0]]
    return {
        "camera": {
            "width": width,
            "height": height,
            "intrinsics": k,
            "T_mount_cam": np.eye(4).tolist(),
            "depth_scale_mm": 1.0,
        },
        "knife": {"length_mm": 100.0, "width_mm": 60.0, "thickness_mm": 0.5},
        "label_ranges": RANGES,
        "source": "sim",
        "generator": {"kind": "toy", "seed": 0},
        "preprocess": {"roi": [0.0, 0.0, 1.0, 1.0], "input_size": input_size},
    }


def toy_image(label: np.ndarray, rng: np.random.Generator, width: int = 64, height: int = 48):
    """An image a small CNN can read the label from: a red column at Δx, a green row at Δz, the background level
    of channel j proportional to label j."""
    dx, dz, dphi = label
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[...] = np.round(20 + np.array([dx / 20.0, dz / 30.0, dphi / 45.0]) * 160).astype(np.uint8)
    c = int(round(4 + dx / 20.0 * (width - 12)))
    r = int(round(2 + dz / 30.0 * (height - 8)))
    img[:, c : c + 4, 0] = 240
    img[r : r + 4, :, 1] = 240
    img = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
    depth = rng.integers(200, 400, (height, width)).astype(np.uint16)
    return img, depth


def write_toy(root, n_states: int = 6, frames: int = 2, seed: int = 0, fractions=None, input_size: int = 32, **kw):
    """Write a toy dataset; returns (root, rgbs, depths, labels) in row order."""
    rng = np.random.default_rng(seed)
    states = [f"s{i}" for i in range(n_states)]
    splits = assign_splits(states, fractions or {"train": 0.5, "val": 0.25, "test": 0.25}, seed=seed)
    rgbs, depths, labels = [], [], []
    with DatasetWriter(root, toy_meta(input_size=input_size), **kw) as w:
        for s in states:
            base = rng.uniform([0, 0, 0], [20, 30, 45])
            for f in range(frames):
                lab = np.clip(base + rng.normal(0, 0.2, 3), [0, 0, 0], [20, 30, 45])
                img, depth = toy_image(lab, rng)
                w.add(img, depth, lab, state_id=s, split=splits[s], params={"force_n": float(lab[0] * 1.5), "frame": f})
                rgbs.append(img)
                depths.append(depth)
                labels.append(lab)
    return root, rgbs, depths, np.array(labels)


@pytest.fixture
def toy(tmp_path):
    return write_toy(tmp_path / "ds")


def test_round_trip_bit_exact(toy):
    root, rgbs, depths, labels = toy
    ds = load_dataset(root)
    assert len(ds) == len(rgbs) == 12
    np.testing.assert_array_equal(ds.labels, labels, err_msg="labels must round-trip bit-exactly through labels.csv")
    for i in range(len(ds)):
        np.testing.assert_array_equal(ds.read_rgb(i), rgbs[i], err_msg=f"rgb {i}")
        np.testing.assert_array_equal(ds.read_depth(i), depths[i], err_msg=f"depth {i}")
    meta = json.loads((root / "meta.json").read_text())
    ref = toy_meta()
    for k in ("camera", "knife", "label_ranges", "source", "generator", "preprocess"):
        assert meta[k] == ref[k], k
    assert meta["format"] == "cfw-knife-dataset" and meta["version"] == 1 and meta["count"] == 12
    assert meta["units"] == {"dx": "mm", "dz": "mm", "dphi": "deg", "depth": "mm"}
    np.testing.assert_array_equal(ds.params["force_n"], labels[:, 0] * 1.5)
    np.testing.assert_array_equal(ds.params["frame"], np.tile([0.0, 1.0], 6))
    # torch Dataset item = THE preprocessing + normalized label
    pp = PreprocessParams(roi=(0.0, 0.0, 1.0, 1.0), input_size=32)
    x, y = ds[3]
    np.testing.assert_array_equal(x.numpy(), preprocess_image(rgbs[3], pp))
    np.testing.assert_allclose(y.numpy(), labels[3] / [20, 30, 45], rtol=1e-6)
    # bulk uint8 + on-device normalization == preprocess_image
    u8 = ds.load_uint8(workers=2)
    assert u8.dtype == np.uint8 and u8.shape == (12, 32, 32, 3)
    ref_x = np.stack([preprocess_image(im, pp) for im in rgbs])
    np.testing.assert_allclose(normalize_uint8(torch.from_numpy(u8)).numpy(), ref_x, atol=1e-6)
    assert sorted(set(ds.splits)) == ["test", "train", "val"]
    assert len(load_dataset(root, split="train")) + len(load_dataset(root, split=["val", "test"])) == 12


def test_dataset_hash(toy, tmp_path):
    root = toy[0]
    h = dataset_hash(root)
    assert h == dataset_hash(root) and len(h) == 64
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    assert dataset_hash(copy) == h, "the hash covers contents, not the folder's location"
    (copy / "labels.csv").write_text((copy / "labels.csv").read_text().replace("s1,", "s1x,"))
    assert dataset_hash(copy) != h


def _rewrite_csv(root, fn):
    with open(root / "labels.csv", newline="") as f:
        rows = list(csv.reader(f))
    fn(rows)
    with open(root / "labels.csv", "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)


def _meta_edit(fn):
    def apply(root):
        meta = json.loads((root / "meta.json").read_text())
        fn(meta)
        (root / "meta.json").write_text(json.dumps(meta))

    return apply


def _set_cell(row: int, col: int, value: str):
    def apply(root):
        def edit(rows):
            rows[row][col] = value

        _rewrite_csv(root, edit)

    return apply


def _duplicate_id(root):
    def edit(rows):
        rows[2][0] = rows[1][0]

    _rewrite_csv(root, edit)


def _depth_8bit(root):
    d = cv2.imread(str(root / "depth" / "0000002.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(root / "depth" / "0000002.png"), (d // 4).astype(np.uint8))


def _rgb_resized(root):
    img = cv2.imread(str(root / "rgb" / "0000004.png"))
    cv2.imwrite(str(root / "rgb" / "0000004.png"), cv2.resize(img, (32, 24)))


MALFORMED = {
    "no meta": (lambda r: (r / "meta.json").unlink(), "meta.json is missing"),
    "no labels": (lambda r: (r / "labels.csv").unlink(), "labels.csv is missing"),
    "no rgb": (lambda r: (r / "rgb" / "0000001.png").unlink(), r"rgb/0000001.png is missing"),
    "no depth": (lambda r: (r / "depth" / "0000005.png").unlink(), r"depth/0000005.png is missing"),
    "format": (_meta_edit(lambda m: m.update(format="other")), "format = 'other'"),
    "version": (_meta_edit(lambda m: m.update(version=2)), "version = 2"),
    "depth unit": (_meta_edit(lambda m: m["units"].update(depth="m")), "units.depth = 'm'"),
    "angle unit": (_meta_edit(lambda m: m["units"].update(dphi="rad")), "units.dphi = 'rad'"),
    "depth scale": (_meta_edit(lambda m: m["camera"].update(depth_scale_mm=0.001)), "depth_scale_mm"),
    "extrinsics in mm": (
        _meta_edit(
            lambda m: m["camera"].update(T_mount_cam=[[1, 0, 0, -30], [0, 1, 0, 0], [0, 0, 1, 135], [0, 0, 0, 1]])
        ),
        "translation is 138.3 long: expected metres",
    ),
    "source": (_meta_edit(lambda m: m.update(source="kinect")), "source = 'kinect'"),
    "ranges": (_meta_edit(lambda m: m["label_ranges"].pop("dz_mm")), "missing 'dz_mm'"),
    "count": (_meta_edit(lambda m: m.update(count=13)), "count = 13 but labels.csv has 12 rows"),
    "size": (_meta_edit(lambda m: m["camera"].update(width=80)), "is 64x48, meta.json camera says 80x48"),
    "nan": (_set_cell(3, 1, "nan"), "dx_mm = nan is not finite"),
    "inf": (_set_cell(4, 3, "inf"), "dphi_deg = inf is not finite"),
    "text": (_set_cell(4, 2, "abc"), "dz_mm = 'abc' is not a number"),
    "range": (_set_cell(2, 2, "31.5"), r"dz_mm = 31.5 outside the declared label range \[0.0, 30.0\]"),
    "negative": (_set_cell(2, 1, "-0.5"), r"dx_mm = -0.5 outside"),
    "duplicate": (_duplicate_id, "duplicate id '0000000'"),
    "split name": (_set_cell(1, 4, "training"), "unknown split 'training'"),
    "state in two splits": (_set_cell(1, 4, "ood"), "state_id 's0' appears in splits"),
    "depth 8 bit": (_depth_8bit, r"depth/0000002.png has bit depth 8.*16-bit"),
    "rgb size": (_rgb_resized, "rgb/0000004.png is 32x24"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_loader_rejects_malformed(toy, tmp_path, case):
    root = tmp_path / "bad"
    shutil.copytree(toy[0], root)
    damage, match = MALFORMED[case]
    damage(root)
    with pytest.raises(DatasetError, match=match):
        load_dataset(root)


def test_loader_rejects_unknown_or_empty_split(toy):
    with pytest.raises(DatasetError, match="unknown split 'training' requested"):
        load_dataset(toy[0], split="training")
    with pytest.raises(DatasetError, match=r"split \['ood'\] has no rows"):
        load_dataset(toy[0], split="ood")


def test_writer_rejects_bad_rows(tmp_path):
    rng = np.random.default_rng(0)
    img, depth = toy_image(np.array([1.0, 2.0, 3.0]), rng)
    with DatasetWriter(tmp_path / "w", toy_meta()) as w:
        with pytest.raises(DatasetError, match="not finite"):
            w.add(img, depth, [np.nan, 1.0, 1.0], state_id=0, split="train")
        with pytest.raises(DatasetError, match="outside the declared label range"):
            w.add(img, depth, [1.0, 1.0, 50.0], state_id=0, split="train")
        with pytest.raises(DatasetError, match="uint16 millimetres"):
            w.add(img, depth.astype(np.float32), [1.0, 1.0, 1.0], state_id=0, split="train")
        with pytest.raises(DatasetError, match=r"rgb: expected uint8 of shape \(48, 64, 3\)"):
            w.add(img[:, :32], depth, [1.0, 1.0, 1.0], state_id=0, split="train")
        w.add(img, depth, [1.0, 1.0, 1.0], state_id=0, split="train")
        with pytest.raises(DatasetError, match="split by state"):
            w.add(img, depth, [1.0, 1.0, 1.0], state_id=0, split="val")
        with pytest.raises(DatasetError, match="split 'dev'"):
            w.add(img, depth, [1.0, 1.0, 1.0], state_id=1, split="dev")
    with pytest.raises(ValueError, match="already holds a dataset; pass resume=True"):
        DatasetWriter(tmp_path / "w", toy_meta())
    bad = toy_meta()
    bad["units"] = {"dx": "mm", "dz": "mm", "dphi": "rad", "depth": "mm"}
    with pytest.raises(DatasetError, match="units.dphi = 'rad'"):
        DatasetWriter(tmp_path / "w2", bad)


def test_crash_leaves_no_loadable_dataset_and_resume_finishes(tmp_path):
    root = tmp_path / "crash"
    rng = np.random.default_rng(1)
    with pytest.raises(RuntimeError, match="simulated crash"):
        with DatasetWriter(root, toy_meta(), flush_every=3) as w:
            for i in range(5):
                img, depth = toy_image(np.array([i, i, i], float), rng)
                w.add(img, depth, [i, i, i], state_id=i, split="train")
            raise RuntimeError("simulated crash")
    with pytest.raises(DatasetError, match="meta.json is missing"):
        load_dataset(root)
    assert not list(root.rglob(".*.tmp")), "no temporary files left behind"
    with DatasetWriter(root, toy_meta(), resume=True) as w:
        assert len(w) == 5
        img, depth = toy_image(np.array([7.0, 7.0, 7.0]), rng)
        w.add(img, depth, [7.0, 7.0, 7.0], state_id="late", split="val")
    ds = load_dataset(root)
    assert len(ds) == 6 and ds.ids[-1] == "0000005"
    np.testing.assert_array_equal(ds.labels[:, 0], [0, 1, 2, 3, 4, 7])
    # appending to a finished set: until close() the old meta.json count disagrees → refused
    w = DatasetWriter(root, toy_meta(), resume=True, flush_every=1)
    w.add(img, depth, [7.0, 7.0, 7.0], state_id="late2", split="test")
    with pytest.raises(DatasetError, match="count = 6 but labels.csv has 7 rows"):
        load_dataset(root)
    w.close()
    assert len(load_dataset(root)) == 7


def test_assign_splits_by_state():
    frames = [f"state{i // 5}" for i in range(200)]  # 40 states × 5 frames
    splits = assign_splits(frames, {"train": 0.7, "val": 0.15, "test": 0.15}, seed=3)
    assert set(splits) == set(frames)
    counts = {s: sum(v == s for v in splits.values()) for s in ("train", "val", "test")}
    assert counts == {"train": 28, "val": 6, "test": 6}
    assert splits == assign_splits(list(reversed(frames)), {"train": 0.7, "val": 0.15, "test": 0.15}, seed=3)
    assert splits != assign_splits(frames, {"train": 0.7, "val": 0.15, "test": 0.15}, seed=4)
    with pytest.raises(ValueError, match="must sum to 1"):
        assign_splits(frames, {"train": 0.7, "val": 0.2})
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        assign_splits(frames, {"train": 0.5, "dev": 0.5})


def test_splits_written_by_state(toy):
    ds = load_dataset(toy[0])
    by_state: dict[str, set] = {}
    for st, sp in zip(ds.state_ids, ds.splits, strict=True):
        by_state.setdefault(st, set()).add(sp)
    assert all(len(v) == 1 for v in by_state.values()), by_state
