"""The knife dataset on disk (``docs/DATASET.md``): writer, validating loader, splits by deformation state.

Layout::

    <root>/meta.json        format/version, units, camera, knife, label_ranges, source, preprocess, count
    <root>/labels.csv       id,dx_mm,dz_mm,dphi_deg,split,state_id,<generation parameter columns...>
    <root>/rgb/<id>.png     8-bit colour PNG
    <root>/depth/<id>.png   16-bit single-channel PNG, millimetres (0 = no return)

Crash safety: every file is written atomically (tmp + ``os.replace``). Images are written before the
``labels.csv`` rows that name them, and ``meta.json`` (with the row ``count``) is written last, by
:meth:`DatasetWriter.close`. A dataset whose writer did not finish has no ``meta.json`` or a ``count`` that
disagrees with ``labels.csv``; :func:`load_dataset` rejects both, and ``DatasetWriter(root, meta, resume=True)``
continues it.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import hashlib
import io
import json
import logging
import math
import os
import re
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from cfw_learn import Config, atomic_write_bytes, atomic_write_json, atomic_write_text

from ._model import LABEL_KEYS, LabelScaler
from ._preprocess import PreprocessParams, preprocess_image, preprocess_uint8

log = logging.getLogger(__name__)

__all__ = [
    "DATASET_FORMAT",
    "DATASET_VERSION",
    "DatasetError",
    "DatasetWriter",
    "KnifeDataset",
    "SPLITS",
    "UNITS",
    "assign_splits",
    "camera_meta",
    "dataset_hash",
    "load_dataset",
    "read_meta",
    "validate_meta",
]

DATASET_FORMAT = "cfw-knife-dataset"
DATASET_VERSION = 1
UNITS = {"dx": "mm", "dz": "mm", "dphi": "deg", "depth": "mm"}
SPLITS = ("train", "val", "test", "ood")
SOURCES = ("sim", "realsense")
BASE_COLUMNS = ("id", *LABEL_KEYS, "split", "state_id")
_ID = re.compile(r"^[A-Za-z0-9_.-]+$")
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_RANGE_TOL = 1e-9


class DatasetError(ValueError):
    """A dataset on disk (or a row offered to the writer) is malformed; the message names the problem."""


# ----------------------------------------------------------------------------------------------- meta


def _as_plain(x: Any) -> Any:
    if isinstance(x, Config):
        return x.to_dict()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def camera_meta(camera: Any) -> dict[str, Any]:
    """``meta["camera"]`` from a ``CameraParams``-like object, or a dict already in the on-disk form.

    The object needs ``width``, ``height``, ``intrinsics()``, ``T_mount_cam()`` and optionally ``to_dict()``.
    """
    if isinstance(camera, Mapping):
        return dict(camera)
    out = {
        "width": int(camera.width),
        "height": int(camera.height),
        "intrinsics": np.asarray(camera.intrinsics(), dtype=float).tolist(),
        "T_mount_cam": np.asarray(camera.T_mount_cam(), dtype=float).tolist(),
        "depth_scale_mm": 1.0,
    }
    if hasattr(camera, "to_dict"):
        out["params"] = camera.to_dict()
    return out


def _fail(root: Path | str, what: str) -> DatasetError:
    return DatasetError(f"dataset {str(root)!r}: {what}")


def _check_matrix(root, name: str, m: Any, shape: tuple[int, int]) -> None:
    try:
        a = np.asarray(m, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise _fail(root, f"meta.json camera.{name} = {m!r}: expected a finite {shape[0]}x{shape[1]} matrix")


def validate_meta(meta: Mapping[str, Any], root: Path | str = "<meta>") -> None:
    """Raise :class:`DatasetError` unless ``meta`` is a complete, version-1 knife ``meta.json`` dict."""
    if meta.get("format") != DATASET_FORMAT:
        raise _fail(root, f"meta.json format = {meta.get('format')!r}, expected {DATASET_FORMAT!r}")
    if meta.get("version") != DATASET_VERSION:
        raise _fail(root, f"meta.json version = {meta.get('version')!r}, this code reads version {DATASET_VERSION}")
    units = meta.get("units")
    if not isinstance(units, Mapping):
        raise _fail(root, f"meta.json units = {units!r}, expected {UNITS}")
    for k, v in UNITS.items():
        if units.get(k) != v:
            raise _fail(root, f"meta.json units.{k} = {units.get(k)!r}, expected {v!r} (units must be {UNITS})")
    if meta.get("source") not in SOURCES:
        raise _fail(root, f"meta.json source = {meta.get('source')!r}, expected one of {list(SOURCES)}")
    cam = meta.get("camera")
    if not isinstance(cam, Mapping):
        raise _fail(root, "meta.json has no camera section")
    for k in ("width", "height"):
        if not (isinstance(cam.get(k), int) and cam[k] > 0):
            raise _fail(root, f"meta.json camera.{k} = {cam.get(k)!r}, expected a positive int (pixels)")
    _check_matrix(root, "intrinsics", cam.get("intrinsics"), (3, 3))
    _check_matrix(root, "T_mount_cam", cam.get("T_mount_cam"), (4, 4))
    t = float(np.linalg.norm(np.asarray(cam["T_mount_cam"], dtype=float)[:3, 3]))
    if t > 2.0:
        raise _fail(
            root,
            f"meta.json camera.T_mount_cam translation is {t:.4g} long: expected metres (mount camera < 2 m away)",
        )
    if cam.get("depth_scale_mm") != 1.0:
        raise _fail(
            root, f"meta.json camera.depth_scale_mm = {cam.get('depth_scale_mm')!r}, expected 1.0 (depth in mm)"
        )
    if not isinstance(meta.get("knife"), Mapping):
        raise _fail(root, "meta.json has no knife section (KnifeParams fields)")
    try:
        LabelScaler(meta.get("label_ranges") or {})
    except ValueError as e:
        raise _fail(root, f"meta.json {e}") from None
    if "preprocess" in meta:
        try:
            PreprocessParams.from_dict(dict(meta["preprocess"])).validate()
        except (ValueError, TypeError) as e:
            raise _fail(root, f"meta.json preprocess: {e}") from None
    count = meta.get("count")
    if not (isinstance(count, int) and count >= 0):
        raise _fail(root, f"meta.json count = {count!r}, expected an int >= 0")


def _check_labels(root, row_name: str, values: Sequence[float], scaler: LabelScaler) -> None:
    for k, v, lo, hi in zip(LABEL_KEYS, values, scaler.lo.tolist(), scaler.hi.tolist(), strict=True):
        v = float(v)
        if not math.isfinite(v):
            raise _fail(root, f"{row_name}: {k} = {v!r} is not finite (NaN/inf labels are not allowed)")
        tol = _RANGE_TOL * max(1.0, hi - lo)
        if not (lo - tol <= v <= hi + tol):
            raise _fail(root, f"{row_name}: {k} = {v!r} outside the declared label range [{lo}, {hi}]")


# ----------------------------------------------------------------------------------------------- splits


def assign_splits(
    state_ids: Sequence[Any], fractions: Mapping[str, float] | None = None, seed: int = 0
) -> dict[Any, str]:
    """Assign a split to every distinct deformation state (never per frame).

    Args:
        state_ids: state id of each frame (repeats allowed); the result covers the distinct ids.
        fractions: ``{split: fraction}`` over names in ``("train", "val", "test", "ood")``, summing to 1
            (default ``{"train": 0.8, "val": 0.1, "test": 0.1}``).
        seed: shuffling seed; the result depends only on the set of ids, the fractions and the seed.

    Returns:
        ``{state_id: split}``; split sizes are ``round`` of the cumulative fractions over the distinct states.
    """
    fractions = dict(fractions or {"train": 0.8, "val": 0.1, "test": 0.1})
    for name, f in fractions.items():
        if name not in SPLITS:
            raise ValueError(f"fractions: unknown split {name!r}, expected names in {list(SPLITS)}")
        if not (isinstance(f, int | float) and math.isfinite(f) and f >= 0):
            raise ValueError(f"fractions[{name!r}] = {f!r}: expected a finite number >= 0")
    total = sum(fractions.values())
    if abs(total - 1.0) > 1e-6:
        raise ValueError(f"fractions = {fractions!r}: must sum to 1, got {total}")
    unique = sorted(set(state_ids), key=lambda s: (type(s).__name__, s))
    order = np.random.default_rng(seed).permutation(len(unique))
    out: dict[Any, str] = {}
    start, acc = 0, 0.0
    for name, f in fractions.items():
        acc += f
        end = len(unique) if name == list(fractions)[-1] else round(acc * len(unique))
        for j in order[start:end]:
            out[unique[j]] = name
        start = end
    return out


# ----------------------------------------------------------------------------------------------- writer


def _encode_png(img: np.ndarray, compression: int) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise DatasetError(f"PNG encoding failed for an image of shape {img.shape} {img.dtype}")
    return buf.tobytes()


def _fmt(v: Any) -> str:
    if isinstance(v, float | np.floating):
        return repr(float(v))
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


class DatasetWriter:
    """Write a knife dataset frame by frame; ``close()`` (or leaving the ``with`` block) finishes it.

    Args:
        root: dataset folder (created).
        meta: ``meta.json`` content without ``format``/``version``/``units``/``count`` (filled in): ``camera``
            (dict or a ``CameraParams``), ``knife`` (dict or ``KnifeParams``), ``label_ranges``, ``source``
            (``"sim"``/``"realsense"``), optional ``preprocess`` (dict or ``PreprocessParams``), ``generator``.
        resume: continue an unfinished (or append to a finished) dataset at ``root``; its meta must agree.
        workers: threads that encode and write PNGs.
        flush_every: rewrite ``labels.csv`` (atomically) after this many new rows.
        png_compression: zlib level 0–9 for the PNGs.

    Raises:
        ValueError: ``root`` already holds a dataset and ``resume`` is False.
        DatasetError: ``meta`` is incomplete or inconsistent.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        meta: Mapping[str, Any],
        resume: bool = False,
        workers: int = 4,
        flush_every: int = 2000,
        png_compression: int = 1,
    ):
        self.root = Path(root)
        m = {k: _as_plain(v) for k, v in meta.items()}
        m["camera"] = camera_meta(meta.get("camera", {}))
        m.update(format=DATASET_FORMAT, version=DATASET_VERSION, units=dict(meta.get("units") or UNITS), count=0)
        validate_meta(m, self.root)
        self.meta = m
        self._scaler = LabelScaler(m["label_ranges"])
        self._width, self._height = m["camera"]["width"], m["camera"]["height"]
        self._compression = png_compression
        self._flush_every = max(1, int(flush_every))
        self._rows: list[list[str]] = []
        self._columns: list[str] | None = None
        self._ids: set[str] = set()
        self._state_split: dict[str, str] = {}
        self._pending: list[cf.Future] = []
        self._unflushed = 0
        self._closed = False
        if (self.root / "labels.csv").exists() or (self.root / "meta.json").exists():
            if not resume:
                raise ValueError(f"dataset folder {str(self.root)!r} already holds a dataset; pass resume=True to add")
            self._resume()
        (self.root / "rgb").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        self._pool = cf.ThreadPoolExecutor(max_workers=max(1, int(workers)))

    def _resume(self) -> None:
        old_meta = self.root / "meta.json"
        if old_meta.exists():
            old = json.loads(old_meta.read_text())
            for k in ("camera", "knife", "label_ranges", "source"):
                if json.dumps(old.get(k), sort_keys=True) != json.dumps(self.meta.get(k), sort_keys=True):
                    raise _fail(self.root, f"resume: meta {k!r} differs from the existing meta.json")
        if (self.root / "labels.csv").exists():
            with open(self.root / "labels.csv", newline="") as f:
                reader = csv.reader(f)
                self._columns = next(reader, None)
                for row in reader:
                    rgb, depth = self.root / "rgb" / f"{row[0]}.png", self.root / "depth" / f"{row[0]}.png"
                    if not (rgb.is_file() and depth.is_file()):
                        raise _fail(self.root, f"resume: images of row id {row[0]!r} are missing")
                    self._rows.append(row)
                    self._ids.add(row[0])
                    self._state_split[row[5]] = row[4]
        log.info("resuming dataset %s at %d rows", self.root, len(self._rows))

    def __len__(self) -> int:
        return len(self._rows)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:  # keep what is complete for resume=True, but no meta.json: the loader refuses the dataset
            try:
                self.flush()
            finally:
                self._pool.shutdown(wait=True)
                self._closed = True

    def _write_pair(self, ident: str, rgb: np.ndarray, depth: np.ndarray) -> None:
        atomic_write_bytes(self.root / "depth" / f"{ident}.png", _encode_png(depth, self._compression))
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        atomic_write_bytes(self.root / "rgb" / f"{ident}.png", _encode_png(bgr, self._compression))

    def add(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        labels: Mapping[str, float] | Sequence[float],
        *,
        state_id: Any,
        split: str,
        params: Mapping[str, Any] | None = None,
        ident: str | None = None,
    ) -> str:
        """Queue one frame; returns its id.

        Args:
            rgb: ``(H, W, 3)`` uint8 RGB (H, W = meta camera height, width).
            depth: ``(H, W)`` uint16 depth in millimetres (0 = no return).
            labels: ``(dx_mm, dz_mm, dphi_deg)`` or a dict with those keys; finite and inside ``label_ranges``.
            state_id: deformation state the frame shows (all frames of a state must share ``split``).
            split: one of ``train``/``val``/``test``/``ood``.
            params: generation parameters (same keys for every row) → extra ``labels.csv`` columns.
            ident: file id (``[A-Za-z0-9_.-]+``); default: the running index as ``%07d``.
        """
        if self._closed:
            raise ValueError("DatasetWriter is closed")
        h, w = self._height, self._width
        if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.shape == (h, w, 3)):
            got = f"{getattr(rgb, 'dtype', type(rgb).__name__)} {getattr(rgb, 'shape', '')}"
            raise DatasetError(f"rgb: expected uint8 of shape ({h}, {w}, 3), got {got}")
        if not (isinstance(depth, np.ndarray) and depth.dtype == np.uint16 and depth.shape == (h, w)):
            got = f"{getattr(depth, 'dtype', type(depth).__name__)} {getattr(depth, 'shape', '')}"
            raise DatasetError(f"depth: expected uint16 millimetres of shape ({h}, {w}), got {got}")
        vals = [float(labels[k]) for k in LABEL_KEYS] if isinstance(labels, Mapping) else [float(v) for v in labels]
        if len(vals) != 3:
            raise DatasetError(f"labels: expected 3 values {LABEL_KEYS}, got {labels!r}")
        ident = ident if ident is not None else f"{len(self._rows):07d}"
        _check_labels(self.root, f"row id {ident!r}", vals, self._scaler)
        if not _ID.match(ident) or ident in self._ids:
            raise DatasetError(f"id {ident!r}: expected a new id matching [A-Za-z0-9_.-]+")
        if split not in SPLITS:
            raise DatasetError(f"split {split!r}: expected one of {list(SPLITS)}")
        sid = str(state_id)
        if self._state_split.setdefault(sid, split) != split:
            raise DatasetError(
                f"state_id {sid!r} is in split {self._state_split[sid]!r}, not {split!r}: split by state"
            )
        params = dict(params or {})
        cols = [*BASE_COLUMNS, *params]
        if self._columns is None:
            self._columns = cols
        elif cols != self._columns:
            raise DatasetError(
                f"params keys {list(params)} differ from the columns {self._columns[6:]} of earlier rows"
            )
        self._ids.add(ident)
        self._pending.append(self._pool.submit(self._write_pair, ident, rgb.copy(), depth.copy()))
        self._rows.append([ident, *(_fmt(v) for v in vals), split, sid, *(_fmt(v) for v in params.values())])
        self._unflushed += 1
        if self._unflushed >= self._flush_every:
            self.flush()
        return ident

    def flush(self) -> None:
        """Wait for the queued images, then rewrite ``labels.csv`` atomically with every row so far."""
        for fut in self._pending:
            fut.result()
        self._pending = []
        if self._columns is None:
            return
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self._columns)
        writer.writerows(self._rows)
        atomic_write_text(self.root / "labels.csv", buf.getvalue())
        self._unflushed = 0

    def close(self) -> Path:
        """Flush and write ``meta.json`` (last); returns the root."""
        if self._closed:
            return self.root
        try:
            if self._columns is None:
                self._columns = list(BASE_COLUMNS)
            self.flush()
            self.meta["count"] = len(self._rows)
            atomic_write_json(self.root / "meta.json", self.meta)
        finally:
            self._pool.shutdown(wait=True)
            self._closed = True
        log.info("wrote dataset %s (%d frames)", self.root, len(self._rows))
        return self.root


# ----------------------------------------------------------------------------------------------- reading


def _png_header(path: Path) -> tuple[int, int, int, int] | None:
    """``(width, height, bit_depth, colour_type)`` from a PNG's IHDR, or None if it is not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    if len(head) < 26 or head[:8] != _PNG_SIG or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return w, h, head[24], head[25]


def _parse_float(root, s: str, where: str) -> float:
    try:
        return float(s)
    except ValueError:
        raise _fail(root, f"{where} = {s!r} is not a number") from None


def _read_labels(root: Path, meta: Mapping[str, Any]) -> tuple[list[str], dict[str, list[str]]]:
    path = root / "labels.csv"
    if not path.is_file():
        raise _fail(root, "labels.csv is missing")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        rows = list(reader)
    if header is None:
        raise _fail(root, "labels.csv is empty (no header)")
    missing = [c for c in BASE_COLUMNS if c not in header]
    if missing:
        raise _fail(root, f"labels.csv lacks column(s) {missing}; header is {header}")
    if len(set(header)) != len(header):
        raise _fail(root, f"labels.csv header has duplicate columns: {header}")
    cols: dict[str, list[str]] = {c: [] for c in header}
    for i, row in enumerate(rows):
        if len(row) != len(header):
            raise _fail(root, f"labels.csv line {i + 2} has {len(row)} fields, header has {len(header)}")
        for c, v in zip(header, row, strict=True):
            cols[c].append(v)
    if len(rows) != meta["count"]:
        raise _fail(
            root,
            f"meta.json count = {meta['count']} but labels.csv has {len(rows)} rows (an unfinished write? "
            "continue it with DatasetWriter(root, meta, resume=True))",
        )
    return header, cols


def read_meta(root: str | os.PathLike) -> dict[str, Any]:
    """``meta.json`` of a dataset, validated (raises :class:`DatasetError`)."""
    root = Path(root)
    path = root / "meta.json"
    if not path.is_file():
        raise _fail(root, "meta.json is missing (not a dataset, or its writer did not finish)")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise _fail(root, f"meta.json is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise _fail(root, "meta.json must hold an object")
    validate_meta(meta, root)
    return meta


def load_dataset(
    root: str | os.PathLike,
    split: str | Sequence[str] | None = None,
    preprocess: PreprocessParams | Mapping[str, Any] | None = None,
    check_images: bool = True,
) -> KnifeDataset:
    """Validate a dataset folder and return its frames (all, or those of ``split``).

    Args:
        root: dataset folder.
        split: a split name, a list of names, or None for all rows.
        preprocess: override of ``meta.json``'s ``preprocess`` section.
        check_images: read every PNG header (size, 8-bit RGB / 16-bit grey); otherwise only check existence.

    Raises:
        DatasetError: missing meta.json/labels.csv/images, wrong format/version/units, NaN/inf or out-of-range
            labels, duplicate ids, unknown split names, a state in two splits, images whose size or type
            disagrees with meta.json, or a requested split without rows.
    """
    root = Path(root)
    meta = read_meta(root)
    header, cols = _read_labels(root, meta)
    scaler = LabelScaler(meta["label_ranges"])
    ids = cols["id"]
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise _fail(root, f"labels.csv: duplicate id {i!r}")
        if not _ID.match(i):
            raise _fail(root, f"labels.csv: id {i!r} must match [A-Za-z0-9_.-]+")
        seen.add(i)
    n = len(ids)
    labels = np.empty((n, 3), dtype=np.float64)
    for j, k in enumerate(LABEL_KEYS):
        labels[:, j] = [_parse_float(root, s, f"labels.csv row id {ids[r]!r} {k}") for r, s in enumerate(cols[k])]
    for r in range(n):
        _check_labels(root, f"labels.csv row id {ids[r]!r}", labels[r], scaler)
    state_split: dict[str, str] = {}
    for i, s, st in zip(ids, cols["split"], cols["state_id"], strict=True):
        if s not in SPLITS:
            raise _fail(root, f"labels.csv row id {i!r}: unknown split {s!r}, expected one of {list(SPLITS)}")
        if state_split.setdefault(st, s) != s:
            raise _fail(root, f"state_id {st!r} appears in splits {state_split[st]!r} and {s!r} (split by state)")
    _check_files(root, meta, ids, check_images)
    mask = np.ones(n, dtype=bool)
    if split is not None:
        wanted = [split] if isinstance(split, str) else list(split)
        for s in wanted:
            if s not in SPLITS:
                raise _fail(root, f"unknown split {s!r} requested, expected names in {list(SPLITS)}")
        mask = np.isin(np.array(cols["split"], dtype=object), wanted)
        if not mask.any():
            raise _fail(root, f"split {wanted} has no rows (splits present: {sorted(set(cols['split']))})")
    params = {}
    for c in header[len(BASE_COLUMNS) :] if header[: len(BASE_COLUMNS)] == list(BASE_COLUMNS) else []:
        params[c] = _column(cols[c])
    idx = np.flatnonzero(mask)
    pp = preprocess if preprocess is not None else meta.get("preprocess", {})
    pp = pp if isinstance(pp, PreprocessParams) else PreprocessParams.from_dict(dict(pp))
    pp.validate()
    return KnifeDataset(
        root=root,
        meta=meta,
        ids=[ids[i] for i in idx],
        labels=labels[idx],
        splits=[cols["split"][i] for i in idx],
        state_ids=[cols["state_id"][i] for i in idx],
        params={k: v[idx] for k, v in params.items()},
        preprocess=pp,
    )


def _column(values: list[str]) -> np.ndarray:
    try:
        return np.array([float(v) for v in values], dtype=np.float64)
    except ValueError:
        return np.array(values, dtype=object)


def _check_files(root: Path, meta: Mapping[str, Any], ids: list[str], check_images: bool) -> None:
    w, h = meta["camera"]["width"], meta["camera"]["height"]
    for sub, want in (("rgb", (w, h, 8, 2)), ("depth", (w, h, 16, 0))):
        folder = root / sub
        present = set(os.listdir(folder)) if folder.is_dir() else set()
        for i in ids:
            if f"{i}.png" not in present:
                raise _fail(root, f"{sub}/{i}.png is missing")
        if not check_images:
            continue
        for i in ids:
            hdr = _png_header(folder / f"{i}.png")
            if hdr is None:
                raise _fail(root, f"{sub}/{i}.png is not a PNG file")
            if hdr[:2] != (w, h):
                raise _fail(root, f"{sub}/{i}.png is {hdr[0]}x{hdr[1]}, meta.json camera says {w}x{h}")
            if hdr[2:] != want[2:]:
                kind = "8-bit RGB" if sub == "rgb" else "16-bit single-channel (uint16 mm)"
                raise _fail(root, f"{sub}/{i}.png has bit depth {hdr[2]}, colour type {hdr[3]}; expected {kind}")


def dataset_hash(root: str | os.PathLike, full: bool = False) -> str:
    """SHA-256 (hex) identifying a dataset.

    Covers the bytes of ``meta.json`` and ``labels.csv`` and, for every file in ``rgb/`` and ``depth/``, its
    relative path and size in bytes (sorted); with ``full=True`` also the image bytes (slow on big sets).
    """
    root = Path(root)
    h = hashlib.sha256()
    for name in ("meta.json", "labels.csv"):
        p = root / name
        h.update(name.encode() + b"\0" + (p.read_bytes() if p.is_file() else b"<missing>") + b"\0")
    for sub in ("rgb", "depth"):
        folder = root / sub
        for name in sorted(os.listdir(folder)) if folder.is_dir() else []:
            if name.startswith("."):
                continue  # temporary files of an interrupted atomic write
            p = folder / name
            h.update(f"{sub}/{name}\0{p.stat().st_size}\0".encode())
            if full:
                h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------- dataset


class KnifeDataset(Dataset):
    """Frames of a knife dataset (a torch ``Dataset``).

    ``ds[i]`` → ``(image float32 (3, S, S) from preprocess_image, normalized label float32 (3,))``.

    Attributes:
        root, meta: the folder and its validated ``meta.json``.
        ids, splits, state_ids: per-frame lists.
        labels: ``(N, 3)`` float64 physical labels (mm, mm, deg).
        params: generation-parameter columns (float arrays, or object arrays for text).
        preprocess: the :class:`PreprocessParams` in use.
        scaler: :class:`LabelScaler` of ``meta["label_ranges"]``.
    """

    def __init__(self, root, meta, ids, labels, splits, state_ids, params, preprocess):
        self.root = Path(root)
        self.meta = meta
        self.ids = list(ids)
        self.labels = np.asarray(labels, dtype=np.float64)
        self.splits = list(splits)
        self.state_ids = list(state_ids)
        self.params = dict(params)
        self.preprocess = preprocess
        self.scaler = LabelScaler(meta["label_ranges"])

    @property
    def label_ranges(self) -> dict[str, list[float]]:
        """``meta["label_ranges"]`` as a plain dict."""
        return self.scaler.to_dict()

    def __len__(self) -> int:
        return len(self.ids)

    def __repr__(self) -> str:
        return f"KnifeDataset({str(self.root)!r}, n={len(self)}, splits={sorted(set(self.splits))})"

    def read_rgb(self, i: int) -> np.ndarray:
        """Frame ``i`` as uint8 ``(H, W, 3)`` RGB."""
        path = self.root / "rgb" / f"{self.ids[i]}.png"
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise _fail(self.root, f"rgb/{self.ids[i]}.png cannot be decoded")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def read_depth(self, i: int) -> np.ndarray:
        """Frame ``i``'s depth as uint16 ``(H, W)`` millimetres."""
        path = self.root / "depth" / f"{self.ids[i]}.png"
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.ndim != 2:
            raise _fail(self.root, f"depth/{self.ids[i]}.png cannot be decoded as uint16 single-channel")
        return img

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        x = preprocess_image(self.read_rgb(i), self.preprocess)
        y = self.scaler.normalize(self.labels[i]).astype(np.float32)
        return torch.from_numpy(x), torch.from_numpy(y)

    def subset(self, indices: Sequence[int] | np.ndarray) -> KnifeDataset:
        """A dataset of the frames at ``indices`` (same meta/preprocess)."""
        idx = np.asarray(indices, dtype=np.int64)
        return KnifeDataset(
            self.root,
            self.meta,
            [self.ids[i] for i in idx],
            self.labels[idx],
            [self.splits[i] for i in idx],
            [self.state_ids[i] for i in idx],
            {k: v[idx] for k, v in self.params.items()},
            self.preprocess,
        )

    def with_preprocess(self, preprocess: PreprocessParams | Mapping[str, Any]) -> KnifeDataset:
        """The same frames with another preprocessing."""
        pp = preprocess if isinstance(preprocess, PreprocessParams) else PreprocessParams.from_dict(dict(preprocess))
        pp.validate()
        out = self.subset(np.arange(len(self)))
        out.preprocess = pp
        return out

    def _uint8_one(self, i: int, out: np.ndarray) -> None:
        out[...] = preprocess_uint8(self.read_rgb(i), self.preprocess)  # preprocess_image before its normalization

    def load_uint8(self, workers: int | None = None, progress: bool = False) -> np.ndarray:
        """All frames preprocessed (crop → brightness/contrast → resize) but not normalized: uint8 ``(N, S, S, 3)``.

        ``normalize_uint8`` turns a batch of these into exactly what ``preprocess_image`` returns (to float
        rounding, ≤ 1e-6); ``(N, S, S, 3)`` permuted to NCHW is a channels_last tensor for free.
        """
        s = self.preprocess.input_size
        out = np.empty((len(self), s, s, 3), dtype=np.uint8)
        workers = workers or min(16, os.cpu_count() or 1)
        from tqdm.auto import tqdm

        with cf.ThreadPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(self._uint8_one, i, out[i]) for i in range(len(self))]
            for f in tqdm(futs, desc="load images", disable=not progress, leave=False):
                f.result()
        return out
