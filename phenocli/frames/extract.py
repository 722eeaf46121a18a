"""``pheno extract-frames``: per plant, the sharp and well-spread frames of a phenotyping bag.

One pass over the bag in record order reads the images, the odometry (read in place from the raw
bytes, ``ros.odometry``) and /tf, and measures each image's sharpness (variance of the Laplacian; JPEGs
are decoded straight to grayscale, at a DCT-reduced size for large frames). Recorded JPEGs are
kept in memory (up to a budget) and the frames kept are written byte for byte; other images, or
JPEGs beyond the budget, are read again in a second pass over the frames kept only, and encoded
once.

Cuts: per instance, the sampling windows of a ``plan.json`` (``io.plan``; its time 0 is the
bag's first message; an instance sampled on two passes gets one cut of both), or for each
instance the images whose camera is within ``radius`` of it and looking at it (poses from
odometry/tf), or one ``start``/``stop`` window, else the whole bag as one cut.

Selection within a cut: a frame is a candidate when its sharpness is at least
``min_relative_sharpness`` times the median of its neighbours in time (a blurred frame stands out
against the sharp ones around it). The cut is split into ``max_frames`` bins of equal camera
motion (path length plus ``angle_weight`` metres per radian of turn; time when there are no
poses) and the sharpest candidate of each bin is kept, so frames are well spread in position
and angle.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.frames import FrameRecord, FrameSet, write_frames
from phenocli.log import get_logger, progress
from phenocli.ros.bag import deserialize, open_bag, pick_topic, stamp_ns

__all__ = ["IMAGE_TYPES", "Cut", "ExtractReport", "ExtractSettings", "decode_image", "extract_frames",
           "select_frames", "sharpness"]

log = get_logger(__name__)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
F64 = npt.NDArray[np.float64]
SHARPNESS_SIDE = 640
"""Sharpness is measured on frames scaled down to this longer side (so it compares images of one
size and stays cheap on 4K frames); JPEGs are decoded at the DCT reduction that keeps it."""


@dataclass
class ExtractSettings:
    """Settings of ``pheno extract-frames`` (the ``[extract-frames]`` table of ``--config``)."""

    topic: str | None = None
    """Image topic (found when the bag has one)."""
    plan: Path | None = None
    """plan.json: one cut per instance of its sampling windows."""
    instances: Path | None = None
    """instances.json (or truth.json): one cut per instance the camera comes near and looks at."""
    radius: float = 3.0
    """--instances: a frame belongs to the nearest instance in view closer than this (m)."""
    view_angle_deg: float = 50.0
    """--instances: the plant must lie within this angle of the optical axis."""
    start: float | None = None
    """Seconds from the bag's first message."""
    stop: float | None = None
    """Seconds from the bag's first message."""
    max_frames: int = 100
    """At most this many frames per cut."""
    min_relative_sharpness: float = 0.7
    """Keep frames at least this sharp relative to the median of their neighbours."""
    neighbours: int = 7
    """Frames each side whose median sharpness a frame is compared with."""
    angle_weight: float = 0.5
    """Metres of camera travel that count as much as one radian of turn when spreading frames."""
    odom_topic: str | None = None
    """Odometry topic (found when the bag has one)."""
    jpeg_quality: int = 95
    """For images that are not JPEG already."""

    def __post_init__(self) -> None:
        self.plan = None if self.plan is None else Path(self.plan)
        self.instances = None if self.instances is None else Path(self.instances)
        if self.max_frames < 1:
            raise InputError(f"max_frames must be at least 1, got {self.max_frames}")
        if not self.radius > 0 or not 0 < self.view_angle_deg < 180:
            raise InputError(f"radius must be > 0 and view_angle_deg in (0, 180), got {self.radius}, "
                             f"{self.view_angle_deg}")
        if self.min_relative_sharpness < 0 or self.neighbours < 0 or self.angle_weight < 0:
            raise InputError("min_relative_sharpness, neighbours and angle_weight must be >= 0")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
        window = self.start is not None or self.stop is not None
        if sum([self.plan is not None, self.instances is not None, window]) > 1:
            raise InputError("use one of --plan, --instances or --start/--stop")
        if any(v is not None and v < 0 for v in (self.start, self.stop)):
            raise InputError("--start and --stop are seconds from the bag's start, >= 0")
        if self.start is not None and self.stop is not None and self.stop < self.start:
            raise InputError("--stop comes before --start")


@dataclass
class Cut:
    name: str
    instance: int
    start_ns: int
    stop_ns: int
    indices: list[int] = field(default_factory=list)
    """The images of the cut, when they are chosen by pose (else those between start and stop)."""
    spans: list[tuple[int, int]] = field(default_factory=list)
    """Bag-time windows (ns) whose images make the cut, when it is more than start..stop (a plan's
    passes along both sides of a plant)."""

    def members(self, stamps: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """Indices of the images of the cut, in time order."""
        if self.indices:
            idx = np.asarray(self.indices, dtype=np.int64)
        else:
            inside = np.zeros(len(stamps), bool)
            for a, b in self.spans or [(self.start_ns, self.stop_ns)]:
                inside |= (stamps >= a) & (stamps <= b)
            idx = np.flatnonzero(inside)
        return idx[np.argsort(stamps[idx], kind="stable")]


@dataclass
class ExtractReport:
    topic: str = ""
    msgtype: str = ""
    images_in_bag: int = 0
    images_decoded: int = 0
    cuts: dict[str, dict[str, Any]] = field(default_factory=dict)
    seconds_reading: float = 0.0
    """Inside rosbags: reading and deserialising messages."""
    seconds_decoding: float = 0.0
    """Decoding images (rosbags-image / OpenCV)."""
    seconds_ours: float = 0.0
    """Sharpness, cutting, selection."""
    seconds_writing: float = 0.0
    poses: str = ""


# -- images ------------------------------------------------------------------------------------------
def decode_image(msg: Any, msgtype: str) -> npt.NDArray[Any]:
    """(h, w) or (h, w, 3) BGR uint8/uint16 array of an Image or CompressedImage message."""
    from rosbags.image import ImageError, compressed_image_to_cvimage, image_to_cvimage

    try:
        if msgtype.endswith("CompressedImage"):
            img = compressed_image_to_cvimage(msg)
        else:
            enc = str(msg.encoding).lower()
            img = image_to_cvimage(msg, "bgr8" if enc in ("rgb8", "rgba8", "bgra8") else None)
    except (ImageError, ValueError, TypeError) as exc:
        raise InputError(f"cannot decode image: {exc}") from exc
    if img is None or img.size == 0:
        raise InputError("cannot decode image (empty)")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return np.asarray(img)


def _to_gray8(img: npt.NDArray[Any], scale: float) -> npt.NDArray[np.uint8]:
    import cv2

    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        g = np.clip(g.astype(np.float64) * scale, 0, 255)
    return np.asarray(g, dtype=np.uint8)


def sharpness(gray: npt.NDArray[Any], max_side: int = SHARPNESS_SIDE) -> float:
    """Variance of the Laplacian of a grayscale image (downscaled to ``max_side``, so the
    measure compares images of one size and stays cheap on 4K frames)."""
    import cv2

    g = np.asarray(gray)
    s = max(g.shape[:2])
    if s > max_side:
        f = max_side / s
        g = cv2.resize(g, (max(1, round(g.shape[1] * f)), max(1, round(g.shape[0] * f))),
                       interpolation=cv2.INTER_AREA)
    # uint8 input: the 3x3 Laplacian fits int16 exactly (and is faster than float)
    src, depth = (g, cv2.CV_16S) if g.dtype == np.uint8 else (g.astype(np.float32), cv2.CV_32F)
    lap = cv2.Laplacian(src, depth)
    _mean, std = cv2.meanStdDev(lap)
    return float(std[0, 0]) ** 2


def relative_sharpness(values: F64, neighbours: int) -> F64:
    """Each value over the median of its ``neighbours`` each side (itself excluded)."""
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    if n < 2 or neighbours < 1:
        return np.ones(n)
    pad = np.pad(v, neighbours, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * neighbours + 1)
    win = np.delete(win, neighbours, axis=1)  # the value itself
    med = np.nanmedian(win, axis=1)
    safe = np.where(med > 0, med, 1.0)
    return np.where(med > 0, v / safe, 1.0)


def select_frames(sharp: F64, rel: F64, motion: F64, max_frames: int, min_rel: float) -> list[int]:
    """Indices (in time order) of the sharpest candidate in each of ``max_frames`` bins of equal
    cumulative ``motion`` (n,) non-decreasing."""
    cand = np.flatnonzero(rel >= min_rel)
    if len(cand) == 0:
        return []
    if len(cand) <= max_frames:
        return [int(c) for c in cand]
    m = motion[cand]
    span = m[-1] - m[0]
    if span <= 0:
        bins = np.minimum((np.arange(len(cand)) * max_frames) // len(cand), max_frames - 1)
    else:
        bins = np.minimum(((m - m[0]) / span * max_frames).astype(np.int64), max_frames - 1)
    out = []
    for b in np.unique(bins):
        members = cand[bins == b]
        out.append(int(members[np.argmax(sharp[members])]))
    return out


def _motion(T: F64 | None, valid: npt.NDArray[np.bool_] | None, stamps: npt.NDArray[np.int64],
            angle_weight: float) -> F64:
    if T is None or valid is None or not valid.all():
        return (stamps - stamps[0]).astype(np.float64) * 1e-9
    dp = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    R = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    dang = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return np.concatenate([[0.0], np.cumsum(dp + angle_weight * dang)])


# -- cuts -----------------------------------------------------------------------------------------
def _plan_cuts(path: Path, bag_start_ns: int) -> list[Cut]:
    """One cut per instance of a plan: its sampling windows (``io.plan``), in bag time."""
    from phenocli.io.plan import read_sampling_windows

    spans: dict[int, list[tuple[int, int]]] = {}
    for w in read_sampling_windows(path):
        spans.setdefault(w.instance, []).append((bag_start_ns + w.start_ns, bag_start_ns + w.stop_ns))
    return [Cut(_dir_name(i), i, sp[0][0], sp[-1][1], spans=sp) for i, sp in spans.items()]


def _read_instance_centres(path: Path) -> dict[int, F64]:
    """Instance centres from an instances.json or a synthetic truth.json (or its folder)."""
    from phenocli.io.instances import read_instances
    from phenocli.io.truth import read_truth

    try:
        insts = read_instances(path).instances
    except InputError as exc:  # a schema error included: a truth.json, perhaps
        try:
            insts = read_truth(path).plants.instances
        except InputError:
            raise exc from None
    out = {}
    for i in insts:
        c = np.asarray(i.center, dtype=np.float64)
        out[int(i.id)] = c + np.array([0.0, 0.0, float(i.height) / 2])  # aim at mid-height
    if not out:
        raise InputError("no instances", path)
    return out


def _instance_cuts(T: F64, valid: npt.NDArray[np.bool_], centres: dict[int, F64], radius: float,
                   view_deg: float) -> npt.NDArray[np.int64]:
    """(n,) instance each frame looks at (-1: none)."""
    ids = np.array(sorted(centres))
    C = np.array([centres[i] for i in ids])
    pos, axis = T[:, :3, 3], T[:, :3, 2]
    d = C[None, :, :] - pos[:, None, :]
    dist = np.linalg.norm(d[..., :2], axis=2)
    cosang = np.einsum("nkj,nj->nk", d, axis) / np.maximum(np.linalg.norm(d, axis=2), 1e-9)
    ok = (dist <= radius) & (cosang >= np.cos(np.radians(view_deg))) & valid[:, None]
    dist = np.where(ok, dist, np.inf)
    best = np.argmin(dist, axis=1)
    return np.where(np.isfinite(dist[np.arange(len(T)), best]), ids[best], -1)


# -- the command --------------------------------------------------------------------------------------
def _dir_name(instance: int) -> str:
    return f"plant_{instance:04d}" if instance >= 0 else "all"


def extract_frames(bag: str | Path, out: str | Path, settings: ExtractSettings | None = None) -> ExtractReport:
    """Write ``out/plant_<id>/images/*.jpg`` and ``frames.json`` per cut (``out/all/`` for a
    single cut with no instance). ``out`` is replaced atomically."""
    from phenocli.io.atomic import atomic_dir

    s = settings or ExtractSettings()
    rep = ExtractReport()
    p = Path(bag)
    with open_bag(p) as (reader, info):
        topic = pick_topic(info, IMAGE_TYPES, s.topic, "image", "--topic")
        assert topic is not None
        rep.topic, rep.msgtype = topic, info.topics[topic]
        rep.images_in_bag = info.counts[topic]
        if rep.images_in_bag == 0:
            raise InputError(f"topic {topic!r} has no images", p)
        bag_start = int(reader.start_time)
        scan = _scan_bag(reader, info, p, topic, s, rep)
        st_arr, sh = scan.stamps, scan.sharp
        rep.images_decoded = len(st_arr)
        t0 = time.perf_counter()
        # poses of the camera, when the bag has them (selection spread, --instances)
        T = valid = None
        if scan.pose_source:
            from phenocli.pose.tfposes import camera_poses

            try:
                cp = camera_poses(scan.tf, scan.frame_id, st_arr, scan.pose_source)
                T, valid = cp.T_map_cam, cp.valid
                rep.poses = f"{scan.pose_source} ({cp.map_frame} -> {scan.frame_id})"
            except InputError as exc:
                if s.instances is not None:
                    raise
                log.warning(f"{p}: no camera poses ({exc}); frames are spread in time")
        cuts = _make_cuts(s, p, bag_start, st_arr, T, valid)
        # selection per cut
        keep: dict[int, tuple[Cut, int]] = {}  # message index -> (cut, rank)
        for cut in cuts:
            idx = cut.members(st_arr)
            if len(idx) == 0:
                log.warning(f"{p}: no image in cut {cut.name}")
                continue
            rel = relative_sharpness(sh[idx], s.neighbours)
            mot = _motion(None if T is None else T[idx], None if valid is None else valid[idx], st_arr[idx],
                          s.angle_weight)
            chosen = select_frames(sh[idx], rel, mot, s.max_frames, s.min_relative_sharpness)
            cut.indices = [int(idx[c]) for c in chosen]
            for rank, c in enumerate(cut.indices):
                keep[c] = (cut, rank)
            rep.cuts[cut.name] = {"instance": cut.instance, "candidates": len(idx),
                                  "rejected_blurred": int((rel < s.min_relative_sharpness).sum()),
                                  "kept": len(cut.indices), "start_ns": cut.start_ns, "stop_ns": cut.stop_ns,
                                  "_rel": {int(idx[j]): float(rel[j]) for j in range(len(idx))}}
        rep.seconds_ours += time.perf_counter() - t0
        if not keep:
            raise InputError("no frame was selected (every cut is empty or blurred)", p)
        t_w = time.perf_counter()
        with atomic_dir(out) as tmp:
            _write_kept(reader, p, topic, keep, scan, s, tmp)
            for cut in cuts:
                if not cut.indices:
                    continue
                info_cut: dict[str, Any] = rep.cuts[cut.name]
                rel_of = info_cut.pop("_rel")
                frames = [FrameRecord(f"images/frame_{r:05d}.jpg", int(st_arr[c]), float(sh[c]), cut.instance,
                                      {"relative_sharpness": round(rel_of[c], 4), "record_ns": int(scan.records[c])})
                          for r, c in enumerate(cut.indices)]
                fs = FrameSet(bag=str(p.resolve()), topic=topic, frames=frames, camera_frame=scan.frame_id,
                              instance=cut.instance, window=(cut.start_ns, cut.stop_ns),
                              stats={k2: v for k2, v in info_cut.items() if k2 not in ("start_ns", "stop_ns")})
                write_frames(tmp / _dir_name(cut.instance) / "frames.json", fs)
        rep.seconds_writing = time.perf_counter() - t_w
        for cut_info in rep.cuts.values():
            cut_info.pop("_rel", None)
    return rep


@dataclass
class _Scan:
    """What the one pass over the bag gathers."""

    stamps: npt.NDArray[np.int64]
    records: npt.NDArray[np.int64]
    sharp: F64
    frame_id: str
    scale16: float
    tf: Any
    pose_source: str
    jpeg: list[bytes] | None
    """The recorded JPEG of every image (None when they are not all JPEG or exceed the memory
    budget: the frames kept are then read again)."""


JPEG_MAGIC = b"\xff\xd8\xff"
KEEP_JPEG_BYTES = 1 << 30
"""Recorded JPEGs are held in memory up to this many bytes, so writing needs no second pass."""


WIDE_PERCENTILE = 99.5
"""Images wider than 8 bits are scaled so this percentile of the first frame maps to 255."""


def _add_pose(buf: Any, reader: Any, topic: str, msgtype: str, raw: bytes, cdr: bool, p: Path,
              odom_child: str | None) -> str | None:
    """Put one Odometry or tf message into the transform buffer; return the odometry's child
    frame (odometry is the pose source for its own edge: /tf's copy of it is dropped)."""
    from phenocli.ros.odometry import odometry_from_raw
    from phenocli.ros.tf import ODOM_TYPES

    if msgtype in ODOM_TYPES:
        od = odometry_from_raw(raw, cdr)
        if od is None:
            msg = deserialize(reader, raw, msgtype, p)
            buf.add_message(msgtype, msg)
            return str(msg.child_frame_id).lstrip("/") or "base_link"
        child = od.child_frame_id.lstrip("/") or "base_link"
        buf.add_timed(od.frame_id, child, od.stamp_ns, od.q_xyzw, od.position)
        return child
    msg = deserialize(reader, raw, msgtype, p)
    if topic.endswith("tf_static"):
        buf.add_message(msgtype, msg, static=True)
    else:
        if odom_child is not None:
            msg.transforms = [t for t in msg.transforms if t.child_frame_id.lstrip("/") != odom_child]
        buf.add_message(msgtype, msg)
    return odom_child


@dataclass
class _Grayscale:
    """Decodes each image to the 8-bit grayscale its sharpness is measured on, and keeps the
    recorded JPEGs (up to ``KEEP_JPEG_BYTES``) so that writing needs no second pass."""

    compressed: bool
    jpeg: list[bytes] | None = None
    jpeg_bytes: int = 0
    scale16: float = 1.0
    reduce_flag: int | None = None

    def __post_init__(self) -> None:
        self.jpeg = [] if self.compressed else None

    def __call__(self, msg: Any, msgtype: str, k: int) -> npt.NDArray[Any]:
        """The grayscale of image number ``k`` (``msg`` of type ``msgtype``)."""
        import cv2

        gray = None
        if self.compressed:
            data = msg.data
            if bytes(data[:3]) == JPEG_MAGIC:
                buf8 = np.frombuffer(data, dtype=np.uint8)
                if self.reduce_flag is None:  # from the first frame's size
                    gray = cv2.imdecode(buf8, cv2.IMREAD_GRAYSCALE)
                    self.reduce_flag = _reduced_flag(gray.shape if gray is not None else (0, 0))
                else:
                    gray = cv2.imdecode(buf8, self.reduce_flag)
                if self.jpeg is not None:
                    self.jpeg_bytes += len(buf8)
                    self.jpeg.append(buf8.tobytes())
                    if self.jpeg_bytes > KEEP_JPEG_BYTES:
                        self.jpeg = None
            else:
                self.jpeg = None
        if gray is None:
            img = decode_image(msg, msgtype)
            if k == 0 and img.dtype != np.uint8:
                top = float(np.percentile(img, WIDE_PERCENTILE))
                self.scale16 = 255.0 / top if top > 0 else 1.0
            gray = _to_gray8(img, self.scale16)
        return gray


def _scan_bag(reader: Any, info: Any, p: Path, topic: str, s: ExtractSettings, rep: ExtractReport) -> _Scan:
    """One pass in record order over the images, odometry and /tf: stamps and sharpness of every
    image (JPEGs decoded straight to grayscale, at a reduced size for large frames), and the
    transform buffer (Odometry read from the raw bytes, without deserialising)."""
    from phenocli.ros.tf import ODOM_TYPES, TF_TYPES, TfBuffer

    tf_topics = [t for t, ty in info.topics.items() if ty in TF_TYPES]
    try:
        odom = pick_topic(info, ODOM_TYPES, s.odom_topic, "odometry", "--odom-topic", required=False)
    except InputError as exc:
        if s.instances is not None:
            raise
        log.warning(f"{p}: no camera poses ({exc}); frames are spread in time")
        odom, tf_topics = None, []
    pose_topics = set(([odom] if odom else []) + tf_topics)
    conns = [c for c in reader.connections if c.topic == topic or c.topic in pose_topics]
    cdr = bool(getattr(reader, "is2", False))
    buf = TfBuffer()
    odom_child: str | None = None
    to_gray = _Grayscale(info.topics[topic].endswith("CompressedImage"))
    stamps: list[int] = []
    records: list[int] = []
    sharp: list[float] = []
    frame_id = ""
    t_read = time.perf_counter()
    total = sum(int(info.counts.get(t, 0)) for t in {topic, *pose_topics})
    for conn, rec, raw in progress(reader.messages(connections=conns), total, "measuring frames"):
        if conn.topic != topic:
            odom_child = _add_pose(buf, reader, conn.topic, conn.msgtype, raw, cdr, p, odom_child)
            continue
        msg = deserialize(reader, raw, conn.msgtype, p)
        t1 = time.perf_counter()
        rep.seconds_reading += t1 - t_read
        frame_id = frame_id or str(msg.header.frame_id).lstrip("/")
        try:
            gray = to_gray(msg, conn.msgtype, len(stamps))
        except InputError as exc:
            raise InputError(f"image {len(stamps)} on {topic}: {exc}", p) from exc
        t2 = time.perf_counter()
        rep.seconds_decoding += t2 - t1
        sharp.append(sharpness(gray))
        stamps.append(stamp_ns(msg.header) or int(rec))  # some drivers leave the stamp at zero
        records.append(int(rec))
        t_read = time.perf_counter()
        rep.seconds_ours += t_read - t2
    jpeg = to_gray.jpeg if to_gray.jpeg is not None and len(to_gray.jpeg) == len(stamps) else None
    source = f"odometry {odom}" if odom else ("tf" if tf_topics else "")
    return _Scan(np.asarray(stamps, dtype=np.int64), np.asarray(records, dtype=np.int64), np.asarray(sharp),
                 frame_id, to_gray.scale16, buf, source, jpeg)


def _reduced_flag(shape: tuple[int, ...], max_side: int = SHARPNESS_SIDE) -> int:
    """The imdecode flag that decodes a JPEG to grayscale at the largest DCT reduction (1/2, 1/4,
    1/8) that keeps the longer side at least ``max_side`` (what :func:`sharpness` measures at)."""
    import cv2

    side = max(shape[:2]) if len(shape) >= 2 else 0
    for f, flag in ((8, cv2.IMREAD_REDUCED_GRAYSCALE_8), (4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
                    (2, cv2.IMREAD_REDUCED_GRAYSCALE_2)):
        if side // f >= max_side:
            return int(flag)
    return int(cv2.IMREAD_GRAYSCALE)


def _write_kept(reader: Any, p: Path, topic: str, keep: dict[int, tuple[Cut, int]], scan: _Scan,
                s: ExtractSettings, tmp: Path) -> None:
    """Write the frames kept: recorded JPEGs byte for byte (from memory when the scan kept them,
    else from a second pass that deserialises only those), other images encoded once."""
    import cv2

    def target(k: int) -> Path:
        cut, rank = keep[k]
        d = tmp / _dir_name(cut.instance) / "images"
        d.mkdir(parents=True, exist_ok=True)
        return d / f"frame_{rank:05d}.jpg"

    if scan.jpeg is not None:
        for k in sorted(keep):
            target(k).write_bytes(scan.jpeg[k])
        return
    conns = [c for c in reader.connections if c.topic == topic]
    last = max(keep)
    for k, (conn, _rec, raw) in enumerate(reader.messages(connections=conns)):
        if k > last:
            break
        if k not in keep:
            continue
        msg = deserialize(reader, raw, conn.msgtype, p)
        data = bytes(msg.data) if conn.msgtype.endswith("CompressedImage") else b""
        if data[:2] == b"\xff\xd8":
            target(k).write_bytes(data)  # a JPEG already: copied as recorded
            continue
        img = decode_image(msg, conn.msgtype)
        if img.dtype != np.uint8:
            img = np.clip(img.astype(np.float64) * scan.scale16, 0, 255).astype(np.uint8)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)  # NeRF loaders expect 3 channels
        ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(s.jpeg_quality)])
        if not ok:
            raise InputError(f"cannot encode image {k} as JPEG", p)
        target(k).write_bytes(enc.tobytes())


def _make_cuts(s: ExtractSettings, p: Path, bag_start: int, stamps: npt.NDArray[np.int64], T: F64 | None,
               valid: npt.NDArray[np.bool_] | None) -> list[Cut]:
    if s.plan is not None:
        return _plan_cuts(s.plan, bag_start)
    if s.instances is not None:
        if T is None or valid is None:
            raise InputError("--instances needs camera poses (odometry or /tf) in the bag", p)
        centres = _read_instance_centres(s.instances)
        look = _instance_cuts(T, valid, centres, s.radius, s.view_angle_deg)
        cuts = []
        for i in sorted({int(x) for x in look if x >= 0}):
            idx = np.flatnonzero(look == i)
            cuts.append(Cut(_dir_name(i), i, int(stamps[idx].min()), int(stamps[idx].max()),
                            [int(x) for x in idx]))
        if not cuts:
            raise InputError(f"the camera comes within {s.radius} m of no instance in {s.instances}", p)
        return cuts
    lo = int(stamps.min()) if s.start is None else bag_start + round(s.start * 1e9)
    hi = int(stamps.max()) if s.stop is None else bag_start + round(s.stop * 1e9)
    if hi < lo:
        raise InputError("the --start/--stop window lies past the bag's last image or before its first", p)
    return [Cut("all", -1, lo, hi)]
