"""Rerun logging helpers: headless ``.rrd`` recordings of the robot, clouds, voxels, scalars and images.

``rerun-sdk`` is an optional import: this module imports without it, and every function that needs it
raises :class:`ImportError` ("pip install rerun-sdk") when it is missing. :func:`capsule_poses` is pure
NumPy and works without rerun.

Recordings are never global and never spawn a viewer: :func:`recording` returns a new
``rr.RecordingStream`` that writes to a file; :func:`close` flushes it and finalizes the file (footer).
:func:`read_recording`, :func:`read_summary` and :func:`read_component` read a file back headlessly
(``rerun.chunk.RrdReader``), which is how tests check what was logged.

Entity layout of :func:`log_robot` (``entity`` = e.g. ``"robot"``):

* ``entity/capsules`` — one ``rr.Capsules3D`` with every link capsule (and the tool's) in the base frame;
* ``entity/frames/<frame>`` — ``rr.Transform3D`` (pose in the base frame) + ``rr.TransformAxes3D``.

Example:
    >>> rec = recording("demo", "out/demo.rrd")  # doctest: +SKIP
    >>> set_time(rec, "step", sequence=0)  # doctest: +SKIP
    >>> log_robot(rec, "robot", model, Kinematics(model).fk(q))  # doctest: +SKIP
    >>> close(rec)  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from ._model import FRAMES, LINKS, RobotModel
from ._spatial import matrix_to_quat

if TYPE_CHECKING:
    import rerun as rr

__all__ = [
    "CapsulePoses",
    "RecordingSummary",
    "capsule_poses",
    "close",
    "log_depth",
    "log_image",
    "log_points",
    "log_robot",
    "log_scalars",
    "log_text",
    "log_voxels",
    "read_component",
    "read_recording",
    "read_summary",
    "recording",
    "set_time",
]

_log = logging.getLogger(__name__)

LINK_COLOR = (255, 100, 0, 255)  # KUKA orange
TOOL_COLOR = (160, 160, 160, 255)
_FT_INDEX = FRAMES.index("ft_sensor")
_PROPERTIES = "/__properties"


def _rerun():
    """The ``rerun`` module, or a clear :class:`ImportError` when rerun-sdk is not installed."""
    try:
        import rerun
    except ImportError as e:
        raise ImportError("cfw_learn.viz needs the rerun SDK, which is not installed: pip install rerun-sdk") from e
    return rerun


# -- input validation ------------------------------------------------------------------------------
def _to_numpy(x: Any, name: str, dtype: Any = None) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}: {e}") from None


def _finite(a: np.ndarray, name: str) -> np.ndarray:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} must be finite; {name}[{idx}] = {a[idx]}")
    return a


def _vec3s(x: Any, name: str) -> np.ndarray:
    a = _to_numpy(x, name, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return _finite(a, name)


def _colors(colors: Any, n: int, name: str = "colors") -> np.ndarray | None:
    """``None``, one color ``(3,)``/``(4,)`` or per instance ``(n, 3)``/``(n, 4)``; uint8 or float in [0, 1]."""
    if colors is None:
        return None
    c = _to_numpy(colors, name)
    if c.dtype.kind not in "uif":
        raise ValueError(f"{name} must be numeric (uint8 0-255 or float 0-1), got dtype {c.dtype}")
    ok = (c.ndim == 1 and c.shape[0] in (3, 4)) or (c.ndim == 2 and c.shape[0] == n and c.shape[1] in (3, 4))
    if not ok:
        raise ValueError(f"{name} must have shape (3,), (4,), ({n}, 3) or ({n}, 4), got {c.shape}")
    if c.dtype.kind == "f":
        _finite(c, name)
        if c.min(initial=0.0) < 0.0 or c.max(initial=0.0) > 1.0:
            raise ValueError(f"float {name} must lie in [0, 1], got range [{c.min()}, {c.max()}]")
    elif c.min(initial=0) < 0 or c.max(initial=0) > 255:
        raise ValueError(f"integer {name} must lie in [0, 255], got range [{c.min()}, {c.max()}]")
    else:
        c = c.astype(np.uint8)
    return c


def _entity(entity: Any, name: str = "entity") -> str:
    if not isinstance(entity, str) or not entity.strip("/"):
        raise ValueError(f"{name} must be a non-empty entity path like 'robot/links', got {entity!r}")
    return entity


def _check_rec(rec: Any) -> None:
    rr = _rerun()
    if not isinstance(rec, rr.RecordingStream):
        raise TypeError(f"rec must be a rerun.RecordingStream (see viz.recording), got {type(rec).__name__}")


def _frames(T_base_frames: Any) -> np.ndarray:
    T = _to_numpy(T_base_frames, "T_base_frames", np.float64)
    n = len(FRAMES)
    if T.shape != (n, 4, 4):
        raise ValueError(f"T_base_frames must have shape ({n}, 4, 4) (frames in FRAMES order), got {T.shape}")
    _finite(T, "T_base_frames")
    bottom = np.abs(T[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    if bottom > 1e-6:
        raise ValueError(f"T_base_frames must be homogeneous transforms (last row [0, 0, 0, 1]); off by {bottom}")
    return T


# -- recordings -------------------------------------------------------------------------------------
def recording(app_id: str, path: str | Path, *, recording_id: str | None = None) -> rr.RecordingStream:
    """A new, non-global recording stream that writes to the ``.rrd`` file ``path``.

    Headless: nothing is spawned or served. The parent directory is created. Call :func:`close` when done
    so the file gets its footer (it is readable before that, as a legacy file without a manifest).

    Args:
        app_id: Rerun application id (groups recordings in the viewer).
        path: Output file, conventionally ``*.rrd``.
        recording_id: Optional fixed recording id (default: a random one).

    Returns:
        The ``rr.RecordingStream``; pass it as ``rec`` to the ``log_*`` helpers.

    Raises:
        ImportError: rerun-sdk is not installed.
        ValueError: ``app_id`` is empty.
    """
    rr = _rerun()
    if not isinstance(app_id, str) or not app_id:
        raise ValueError(f"app_id must be a non-empty string, got {app_id!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(app_id, recording_id=recording_id, make_default=False, make_thread_default=False)
    rec.save(path)
    _log.debug("rerun recording %r -> %s", app_id, path)
    return rec


def close(rec: rr.RecordingStream) -> None:
    """Flush ``rec`` and close its file sink (writes the footer). Later logs stay in memory only."""
    _check_rec(rec)
    rec.flush()
    rec.disconnect()


def set_time(
    rec: rr.RecordingStream, timeline: str, *, seconds: float | None = None, sequence: int | None = None
) -> None:
    """Set the current time of ``rec`` on a named timeline (applies to every following log call).

    Args:
        rec: The recording.
        timeline: Timeline name, e.g. ``"sim_time"`` or ``"step"``.
        seconds: A duration timeline value in seconds (exactly one of ``seconds`` / ``sequence``).
        sequence: A sequence timeline value (integer step / frame index).

    Raises:
        ValueError: Not exactly one of ``seconds`` / ``sequence``, a non-finite ``seconds`` or a
            non-integer ``sequence``.
    """
    _check_rec(rec)
    if not isinstance(timeline, str) or not timeline:
        raise ValueError(f"timeline must be a non-empty string, got {timeline!r}")
    if (seconds is None) == (sequence is None):
        raise ValueError(f"set_time needs exactly one of seconds / sequence, got {seconds=}, {sequence=}")
    if sequence is not None:
        if isinstance(sequence, bool) or not isinstance(sequence, int | np.integer):
            raise ValueError(f"sequence must be an integer, got {sequence!r}")
        rec.set_time(timeline, sequence=int(sequence))
    else:
        if isinstance(seconds, bool) or not isinstance(seconds, int | float | np.number):
            raise ValueError(f"seconds must be a number, got {seconds!r}")
        if not math.isfinite(float(seconds)):
            raise ValueError(f"seconds must be finite, got {seconds}")
        rec.set_time(timeline, duration=float(seconds))


# -- the robot --------------------------------------------------------------------------------------
class CapsulePoses(NamedTuple):
    """World (base-frame) placement of capsules in rerun's convention: axis along local +z from the origin.

    A capsule's segment runs from ``translations[k]`` to ``translations[k] + R(quaternions[k]) @ (0, 0,
    lengths[k])``.

    Attributes:
        names: Capsule names ``(K,)``: the links of :data:`LINKS` then ``"tool"`` if the tool has one.
        translations: ``(K, 3)`` base-frame position of each capsule's ``p0`` (m).
        quaternions: ``(K, 4)`` xyzw rotations taking +z onto ``p1 - p0`` in the base frame.
        lengths: ``(K,)`` segment lengths ``|p1 - p0|`` (m).
        radii: ``(K,)`` radii (m).
    """

    names: tuple[str, ...]
    translations: np.ndarray
    quaternions: np.ndarray
    lengths: np.ndarray
    radii: np.ndarray


def _z_to(d: np.ndarray) -> np.ndarray:
    """The minimal rotation ``(3, 3)`` taking +z onto the unit vector ``d`` (π about x for ``d = -z``)."""
    c = float(d[2])
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.array([-d[1], d[0], 0.0])  # z × d
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def capsule_poses(model: RobotModel, T_base_frames: Any) -> CapsulePoses:
    """Place the model's link capsules (and tool capsule, if any) at their frames, in rerun's convention.

    Each capsule ``p0–p1`` given in its link frame ``T`` (the tool's in ``ft_sensor``) becomes translation
    ``T·p0``, rotation ``R_T · R_align`` (``R_align`` takes +z onto ``(p1 - p0)/|p1 - p0|``; identity for a
    zero-length capsule) and length ``|p1 - p0|``. Pure NumPy (float64); rerun is not needed.

    Args:
        model: The robot (its ``capsules`` and ``tool.capsule``).
        T_base_frames: Frames ``(11, 4, 4)`` in :data:`FRAMES` order (torch or numpy), e.g.
            ``Kinematics(model).fk(q)`` for one ``q``.

    Returns:
        :class:`CapsulePoses` with ``K = 7`` (+1 with a tool capsule) entries.

    Raises:
        ValueError: ``T_base_frames`` has the wrong shape, is not finite or not homogeneous.
    """
    T = _frames(T_base_frames)
    items = [(name, T[FRAMES.index(name)], model.capsules[name]) for name in LINKS]
    if model.tool.capsule is not None:
        items.append(("tool", T[_FT_INDEX], model.tool.capsule))
    names, trans, quats, lengths, radii = [], [], [], [], []
    for name, Tf, cap in items:
        p0, p1 = np.asarray(cap.p0, float), np.asarray(cap.p1, float)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        R_align = _z_to(d / length) if length > 1e-12 else np.eye(3)
        names.append(name)
        trans.append(Tf[:3, :3] @ p0 + Tf[:3, 3])
        quats.append(matrix_to_quat(Tf[:3, :3] @ R_align))
        lengths.append(length)
        radii.append(float(cap.radius))
    return CapsulePoses(tuple(names), np.array(trans), np.array(quats), np.array(lengths), np.array(radii))


def log_robot(
    rec: rr.RecordingStream,
    entity: str,
    model: RobotModel,
    T_base_frames: Any,
    *,
    colors: Any = None,
    axis_length: float = 0.1,
    frames: tuple[str, ...] | None = None,
) -> None:
    """Log the robot's collision capsules and frames at the current time of ``rec``.

    Writes ``entity/capsules`` (``rr.Capsules3D``, base frame, labelled by link) and, per frame,
    ``entity/frames/<name>`` (``rr.Transform3D`` with the frame's base-frame pose + ``rr.TransformAxes3D``).

    Args:
        rec: The recording.
        entity: Root entity path, e.g. ``"robot"``.
        model: The robot (capsule geometry).
        T_base_frames: Frames ``(11, 4, 4)`` in :data:`FRAMES` order (torch or numpy).
        colors: ``None`` (links orange, tool grey), one color ``(3,)``/``(4,)`` or per capsule ``(K, 3)``/
            ``(K, 4)``, uint8 or float in [0, 1]; ``K`` = number of capsules (7, or 8 with a tool capsule).
        axis_length: Length of the drawn frame axes (m); 0 hides them.
        frames: Frame names to log (default: all of :data:`FRAMES`).

    Raises:
        ValueError: Bad ``T_base_frames``, ``colors``, ``axis_length`` or an unknown frame name.
    """
    rr = _rerun()
    _check_rec(rec)
    entity = _entity(entity).rstrip("/")
    poses = capsule_poses(model, T_base_frames)
    T = _frames(T_base_frames)
    k = len(poses.names)
    if colors is None:
        colors = np.array([TOOL_COLOR if n == "tool" else LINK_COLOR for n in poses.names], np.uint8)
    colors = _colors(colors, k)
    if not (isinstance(axis_length, int | float) and math.isfinite(axis_length) and axis_length >= 0):
        raise ValueError(f"axis_length must be a finite length >= 0 m, got {axis_length!r}")
    names = FRAMES if frames is None else tuple(frames)
    unknown = [n for n in names if n not in FRAMES]
    if unknown:
        raise ValueError(f"frames {unknown} are not in FRAMES {FRAMES}")
    rec.log(
        f"{entity}/capsules",
        rr.Capsules3D(
            lengths=poses.lengths,
            radii=poses.radii,
            translations=poses.translations,
            quaternions=poses.quaternions,
            colors=colors,
            labels=list(poses.names),
        ),
    )
    quats = matrix_to_quat(T[:, :3, :3])
    for name in names:
        i = FRAMES.index(name)
        rec.log(
            f"{entity}/frames/{name}",
            rr.Transform3D(translation=T[i, :3, 3], quaternion=quats[i]),
            rr.TransformAxes3D(float(axis_length)),
        )


# -- clouds, voxels, scalars, images, text -----------------------------------------------------------
def log_points(rec: rr.RecordingStream, entity: str, points: Any, colors: Any = None, radii: Any = None) -> None:
    """Log a point cloud ``points`` ``(N, 3)`` (m) as ``rr.Points3D``.

    Args:
        rec: The recording.
        entity: Entity path.
        points: ``(N, 3)`` positions, torch or numpy (``N = 0`` allowed).
        colors: One color ``(3,)``/``(4,)`` or per point ``(N, 3)``/``(N, 4)``; uint8 or float in [0, 1].
        radii: One radius or per point ``(N,)`` (m, > 0).

    Raises:
        ValueError: Wrong shapes, non-finite values or non-positive radii.
    """
    rr = _rerun()
    _check_rec(rec)
    p = _vec3s(points, "points")
    c = _colors(colors, len(p))
    r = None
    if radii is not None:
        r = _finite(np.atleast_1d(_to_numpy(radii, "radii", np.float64)), "radii")
        if r.ndim != 1 or r.shape[0] not in (1, len(p)):
            raise ValueError(f"radii must be a scalar or have shape ({len(p)},), got {np.shape(radii)}")
        if (r <= 0).any():
            raise ValueError(f"radii must be > 0 m, got min {r.min()}")
    rec.log(_entity(entity), rr.Points3D(p, colors=c, radii=r))


def log_voxels(
    rec: rr.RecordingStream,
    entity: str,
    centers: Any,
    voxel_size: float,
    colors: Any = None,
    *,
    fill_mode: str = "solid",
) -> None:
    """Log occupied voxels as ``rr.Boxes3D`` cubes (half size ``voxel_size / 2``, broadcast to all boxes).

    Args:
        rec: The recording.
        entity: Entity path.
        centers: ``(N, 3)`` voxel centres (m), torch or numpy.
        voxel_size: Edge length (m, > 0).
        colors: One color ``(3,)``/``(4,)`` or per voxel ``(N, 3)``/``(N, 4)``; uint8 or float in [0, 1].
        fill_mode: ``"solid"``, ``"major_wireframe"`` or ``"dense_wireframe"``.

    Raises:
        ValueError: Wrong shapes, non-finite values or a non-positive ``voxel_size``.
    """
    rr = _rerun()
    _check_rec(rec)
    ctr = _vec3s(centers, "centers")
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, int | float | np.number):
        raise ValueError(f"voxel_size must be a number (m), got {voxel_size!r}")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be finite and > 0 m, got {voxel_size}")
    if fill_mode not in ("solid", "major_wireframe", "dense_wireframe"):
        raise ValueError(f"fill_mode must be 'solid', 'major_wireframe' or 'dense_wireframe', got {fill_mode!r}")
    half = np.full((1, 3), 0.5 * float(voxel_size))
    c = _colors(colors, len(ctr))
    mode = {"solid": "Solid", "major_wireframe": "MajorWireframe", "dense_wireframe": "DenseWireframe"}[fill_mode]
    rec.log(
        _entity(entity),
        rr.Boxes3D(centers=ctr, half_sizes=half, colors=c, fill_mode=getattr(rr.components.FillMode, mode)),
    )


def log_scalars(rec: rr.RecordingStream, entity: str, values: Any) -> None:
    """Log one scalar or a small vector ``(M,)`` (one plot series per element) as ``rr.Scalars``.

    Raises:
        ValueError: ``values`` is not 0-D/1-D, is empty or is not finite.
    """
    rr = _rerun()
    _check_rec(rec)
    v = _to_numpy(values, "values", np.float64)
    if v.ndim > 1 or v.size == 0:
        raise ValueError(f"values must be a scalar or have shape (M,) with M >= 1, got {v.shape}")
    rec.log(_entity(entity), rr.Scalars(_finite(np.atleast_1d(v), "values")))


def log_image(rec: rr.RecordingStream, entity: str, image: Any) -> None:
    """Log a uint8 image ``(H, W)`` (grey), ``(H, W, 3)`` (RGB) or ``(H, W, 4)`` (RGBA) as ``rr.Image``.

    Raises:
        ValueError: Wrong shape or a dtype other than uint8.
    """
    rr = _rerun()
    _check_rec(rec)
    img = _to_numpy(image, "image")
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got dtype {img.dtype}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))) or min(img.shape[:2], default=0) == 0:
        raise ValueError(f"image must have shape (H, W), (H, W, 3) or (H, W, 4) with H, W > 0, got {img.shape}")
    rec.log(_entity(entity), rr.Image(img))


def log_depth(rec: rr.RecordingStream, entity: str, depth: Any, meter: float = 1000.0) -> None:
    """Log a depth image ``(H, W)`` as ``rr.DepthImage``; ``meter`` = depth units per metre.

    The default ``meter = 1000`` fits uint16 millimetres; pass ``meter = 1.0`` for float metres. Invalid
    pixels must be 0 (rerun's "no depth"), not NaN.

    Raises:
        ValueError: Wrong shape or dtype, non-finite or negative depth, or a non-positive ``meter``.
    """
    rr = _rerun()
    _check_rec(rec)
    d = _to_numpy(depth, "depth")
    if d.ndim != 2 or min(d.shape) == 0:
        raise ValueError(f"depth must have shape (H, W) with H, W > 0, got {d.shape}")
    if d.dtype.kind not in "uf":
        raise ValueError(f"depth must be unsigned integer or float, got dtype {d.dtype}")
    if d.dtype.kind == "f":
        _finite(d, "depth")
        if (d < 0).any():
            raise ValueError(f"depth must be >= 0 (0 = no depth), got min {d.min()}")
    if isinstance(meter, bool) or not isinstance(meter, int | float | np.number):
        raise ValueError(f"meter must be a number (depth units per metre), got {meter!r}")
    if not (math.isfinite(meter) and meter > 0):
        raise ValueError(f"meter must be finite and > 0 (depth units per metre), got {meter}")
    rec.log(_entity(entity), rr.DepthImage(d, meter=float(meter)))


def log_text(rec: rr.RecordingStream, entity: str, text: str, *, level: str = "INFO") -> None:
    """Log a line of text as ``rr.TextLog`` (``level``: ``"INFO"``, ``"WARN"``, ``"ERROR"``, …).

    Raises:
        ValueError: ``text`` or ``level`` is not a string.
    """
    rr = _rerun()
    _check_rec(rec)
    if not isinstance(text, str):
        raise ValueError(f"text must be a str, got {type(text).__name__}")
    if not isinstance(level, str) or not level:
        raise ValueError(f"level must be a non-empty str like 'INFO', got {level!r}")
    rec.log(_entity(entity), rr.TextLog(text, level=level))


# -- reading back -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordingSummary:
    """What an ``.rrd`` file holds, per entity path (rerun's canonical form, leading ``/``).

    Attributes:
        components: Entity → names logged there: archetype short names (``"Capsules3D"``) and component
            identifiers (``"Capsules3D:translations"``).
        rows: Entity → number of logged rows (one per log call that reached that entity).
        times: Entity → timeline → sorted distinct time points. Sequence timelines give int64 values,
            duration timelines float64 seconds, timestamp timelines int64 ns (``log_time`` included).
    """

    components: dict[str, set[str]]
    rows: dict[str, int]
    times: dict[str, dict[str, np.ndarray]]


def _chunks(path: str | Path):
    _rerun()
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no rerun recording at {path}")
    for chunk in RrdReader(path).stream():
        if chunk.entity_path.startswith(_PROPERTIES):
            continue
        yield chunk.entity_path, chunk.to_record_batch()


def _time_values(col) -> np.ndarray:
    import pyarrow as pa

    if pa.types.is_duration(col.type):
        return col.cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
    if pa.types.is_timestamp(col.type):
        return col.cast(pa.int64()).to_numpy(zero_copy_only=False)
    return col.to_numpy(zero_copy_only=False)


def read_summary(path: str | Path) -> RecordingSummary:
    """Read an ``.rrd`` back (headless) and summarize it per entity; see :class:`RecordingSummary`.

    Uses ``rerun.chunk.RrdReader(path).stream()`` (the first recording store): each chunk's Arrow record
    batch carries ``rerun:kind`` (``data`` / ``index``), ``rerun:archetype`` and ``rerun:component`` field
    metadata. The ``/__properties`` entity (recording info) is left out.

    Raises:
        ImportError: rerun-sdk is not installed.
        FileNotFoundError: ``path`` does not exist.
    """
    comps: dict[str, set[str]] = {}
    rows: dict[str, int] = {}
    times: dict[str, dict[str, list[np.ndarray]]] = {}
    for ent, batch in _chunks(path):
        names = comps.setdefault(ent, set())
        rows[ent] = rows.get(ent, 0) + batch.num_rows
        ent_times = times.setdefault(ent, {})
        for field, col in zip(batch.schema, batch.columns, strict=True):
            meta = field.metadata or {}
            kind = meta.get(b"rerun:kind")
            if kind == b"data":
                names.add(meta.get(b"rerun:component", field.name.encode()).decode())
                if b"rerun:archetype" in meta:
                    names.add(meta[b"rerun:archetype"].decode().rsplit(".", 1)[-1])
            elif kind == b"index":
                ent_times.setdefault(field.name, []).append(_time_values(col))
    merged = {e: {t: np.unique(np.concatenate(v)) for t, v in tl.items()} for e, tl in times.items()}
    return RecordingSummary(comps, rows, merged)


def read_recording(path: str | Path) -> dict[str, set[str]]:
    """Entity path (leading ``/``) → archetype and component names logged there, read from an ``.rrd``.

    E.g. ``{"/robot/capsules": {"Capsules3D", "Capsules3D:translations", …}, …}``. For row counts and
    time points use :func:`read_summary`; for values :func:`read_component`.
    """
    return read_summary(path).components


def read_component(path: str | Path, entity: str, component: str, *, timeline: str | None = None) -> list[np.ndarray]:
    """The values of one component of one entity, one array per logged row.

    Args:
        path: The ``.rrd`` file.
        entity: Entity path (with or without the leading ``/``).
        component: Component identifier, e.g. ``"Capsules3D:translations"`` or ``"Scalars:scalars"``.
        timeline: Order rows by this timeline (stable); default: logging order (row ids).

    Returns:
        Per row, the component batch as a NumPy array (e.g. ``(K, 3)`` translations, ``(M,)`` scalars).
        Rows where the component was not logged are skipped.

    Raises:
        KeyError: The entity/component (or timeline) is not in the recording.
    """
    key = "/" + _entity(entity).strip("/")
    keys, values = [], []
    found_timeline = timeline is None
    for ent, batch in _chunks(path):
        if ent != key or component not in batch.schema.names:
            continue
        row_ids = batch.column("rerun.controls.RowId").to_pylist()
        if timeline is not None:
            if timeline not in batch.schema.names:
                continue
            found_timeline = True
            order = _time_values(batch.column(timeline)).tolist()
        else:
            order = [0] * batch.num_rows
        for t, rid, v in zip(order, row_ids, batch.column(component).to_pylist(), strict=True):
            if v is not None:
                keys.append((t, rid))
                values.append(np.asarray(v))
    if not values or not found_timeline:
        where = f" on timeline {timeline!r}" if timeline is not None else ""
        raise KeyError(f"{component!r} of entity {key!r}{where} is not in {path}")
    return [values[i] for i in sorted(range(len(values)), key=lambda i: keys[i])]
