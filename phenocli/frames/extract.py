"""``pheno extract-frames``: per plant, the sharp and well-spread frames of a phenotyping bag.

Two passes over the image topic: the first decodes every image of the cuts and measures its
sharpness (variance of the Laplacian); the second deserialises only the frames kept and writes
them (JPEG CompressedImages are copied byte for byte, other images encoded once).

Cuts: the sampling windows of a ``plan.json`` (its time 0 is the bag's first message), or for
each instance the images whose camera is within ``radius`` of it and looking at it (poses from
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
from phenocli.ros.bag import open_bag, pick_topic, stamp_ns

__all__ = ["IMAGE_TYPES", "Cut", "ExtractReport", "ExtractSettings", "decode_image", "extract_frames",
           "select_frames", "sharpness"]

log = get_logger(__name__)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
F64 = npt.NDArray[np.float64]


@dataclass
class ExtractSettings:
    topic: str | None = None
    plan: Path | None = None
    instances: Path | None = None
    radius: float = 3.0
    """--instances: a frame belongs to the nearest instance in view closer than this (m)."""
    view_angle_deg: float = 50.0
    """--instances: the plant must lie within this angle of the optical axis."""
    start: float | None = None
    """Seconds from the bag's first message."""
    stop: float | None = None
    max_frames: int = 100
    min_relative_sharpness: float = 0.7
    neighbours: int = 7
    """Frames each side whose median sharpness a frame is compared with."""
    angle_weight: float = 0.5
    """Metres of camera travel that count as much as one radian of turn when spreading frames."""
    odom_topic: str | None = None
    jpeg_quality: int = 95
    """For images that are not JPEG already."""


@dataclass
class Cut:
    name: str
    instance: int
    start_ns: int
    stop_ns: int
    indices: list[int] = field(default_factory=list)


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


def sharpness(gray: npt.NDArray[Any], max_side: int = 640) -> float:
    """Variance of the Laplacian of a grayscale image (downscaled to ``max_side``, so the
    measure compares images of one size and stays cheap on 4K frames)."""
    import cv2

    g = np.asarray(gray)
    s = max(g.shape[:2])
    if s > max_side:
        f = max_side / s
        g = cv2.resize(g, (max(1, round(g.shape[1] * f)), max(1, round(g.shape[0] * f))),
                       interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(g.astype(np.float32), cv2.CV_32F).var())


def relative_sharpness(values: F64, neighbours: int) -> F64:
    """Each value over the median of its ``neighbours`` each side (itself excluded)."""
    n = len(values)
    out = np.ones(n)
    for k in range(n):
        lo, hi = max(0, k - neighbours), min(n, k + neighbours + 1)
        nb = np.concatenate([values[lo:k], values[k + 1:hi]])
        if len(nb):
            med = float(np.median(nb))
            out[k] = values[k] / med if med > 0 else 1.0
    return out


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
def _plan_windows(path: Path, bag_start_ns: int) -> list[tuple[int, int, int]]:
    """(instance, start_ns, stop_ns) of each sampling window of a plan.json."""
    from phenocli.io.artefact import load_json, require

    data = load_json(path)
    if not isinstance(data, dict) or not str(data.get("schema", "")).startswith("phenocli.plan/"):
        raise InputError("not a plan.json (expected schema phenocli.plan/N)", path)
    traj = require(data, "trajectory", dict, path)
    t = np.asarray(require(traj, "t", list, path, "trajectory"), dtype=np.float64)
    mode = list(require(traj, "mode", list, path, "trajectory"))
    inst = np.asarray(require(traj, "instance", list, path, "trajectory"), dtype=np.int64)
    if not (len(t) == len(mode) == len(inst)) or len(t) == 0:
        raise InputError("trajectory t, mode and instance must have the same length", path)
    key = np.where(np.array([m == "sample" for m in mode]), inst, -1)
    out: list[tuple[int, int, int]] = []
    k = 0
    while k < len(key):
        if key[k] < 0:
            k += 1
            continue
        j = k
        while j + 1 < len(key) and key[j + 1] == key[k]:
            j += 1
        out.append((int(key[k]), bag_start_ns + round((t[k] - t[0]) * 1e9),
                    bag_start_ns + round((t[j] - t[0]) * 1e9)))
        k = j + 1
    if not out:
        raise InputError("the plan has no sampling windows (mode 'sample' with an instance)", path)
    return out


def _read_instance_centres(path: Path) -> dict[int, F64]:
    """Instance centres from an instances.json or a synthetic truth.json."""
    from phenocli.io.artefact import load_json

    data = load_json(path)
    tag = str(data.get("schema", "")) if isinstance(data, dict) else ""
    if tag.startswith("phenocli.truth/"):
        from phenocli.io.truth import read_truth

        insts = read_truth(path).plants.instances
    else:
        from phenocli.io.instances import read_instances

        insts = read_instances(path).instances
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
    import cv2

    from phenocli.io.atomic import atomic_dir

    s = settings or ExtractSettings()
    if s.max_frames < 1:
        raise InputError("--max-frames must be at least 1")
    rep = ExtractReport()
    p = Path(bag)
    with open_bag(p) as (reader, info):
        topic = pick_topic(info, IMAGE_TYPES, s.topic, "image", "--topic")
        assert topic is not None
        rep.topic, rep.msgtype = topic, info.topics[topic]
        rep.images_in_bag = info.counts[topic]
        if rep.images_in_bag == 0:
            raise InputError(f"topic {topic!r} has no images", p)
        conns = [c for c in reader.connections if c.topic == topic]
        bag_start = int(reader.start_time)
        # pass 1: stamps, frame id, sharpness of every image
        stamps, records, sharp = [], [], []
        frame_id = ""
        scale16 = 1.0
        t_read = time.perf_counter()
        for k, (conn, rec, raw) in enumerate(progress(reader.messages(connections=conns), rep.images_in_bag,
                                                      "measuring frames")):
            msg = _deserialize(reader, raw, conn.msgtype, p)
            t1 = time.perf_counter()
            rep.seconds_reading += t1 - t_read
            st = stamp_ns(msg.header) or int(rec)  # some drivers leave the stamp at zero
            frame_id = frame_id or str(msg.header.frame_id).lstrip("/")
            try:
                img = decode_image(msg, conn.msgtype)
            except InputError as exc:
                raise InputError(f"image {k} on {topic}: {exc}", p) from exc
            t2 = time.perf_counter()
            rep.seconds_decoding += t2 - t1
            if k == 0 and img.dtype != np.uint8:
                top = float(np.percentile(img, 99.5))
                scale16 = 255.0 / top if top > 0 else 1.0
            sharp.append(sharpness(_to_gray8(img, scale16)))
            stamps.append(st)
            records.append(int(rec))
            t_read = time.perf_counter()
            rep.seconds_ours += t_read - t2
        rep.images_decoded = len(stamps)
        t0 = time.perf_counter()
        st_arr = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(st_arr, kind="stable")
        sh = np.asarray(sharp)
        # poses of the camera, when the bag has them (selection spread, --instances)
        T = valid = None
        odom_types = ("nav_msgs/msg/Odometry",)
        has_poses = any(ty in odom_types or ty.startswith("tf2_msgs") or ty.startswith("tf/")
                        for ty in info.topics.values())
        if has_poses:
            from phenocli.pose.tfposes import camera_poses, load_tf

            try:
                buf, src = load_tf(reader, info, s.odom_topic)
                cp = camera_poses(buf, frame_id, st_arr, src)
                T, valid = cp.T_map_cam, cp.valid
                rep.poses = f"{src} ({cp.map_frame} -> {frame_id})"
            except InputError as exc:
                if s.instances is not None:
                    raise
                log.warning(f"{p}: no camera poses ({exc}); frames are spread in time")
        cuts = _make_cuts(s, p, bag_start, st_arr, T, valid)
        rep.seconds_ours += time.perf_counter() - t0
        # selection per cut
        keep: dict[int, tuple[Cut, int]] = {}  # message index -> (cut, rank)
        for cut in cuts:
            idx = order[(st_arr[order] >= cut.start_ns) & (st_arr[order] <= cut.stop_ns)]
            if cut.indices:
                idx = np.asarray(cut.indices, dtype=np.int64)
                idx = idx[np.argsort(st_arr[idx], kind="stable")]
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
        if not keep:
            raise InputError("no frame was selected (every cut is empty or blurred)", p)
        # pass 2: write the frames kept
        t_w = time.perf_counter()
        with atomic_dir(out) as tmp:
            for k, (conn, _rec, raw) in enumerate(reader.messages(connections=conns)):
                if k not in keep:
                    continue
                cut, rank = keep[k]
                msg = _deserialize(reader, raw, conn.msgtype, p)
                d = tmp / _dir_name(cut.instance) / "images"
                d.mkdir(parents=True, exist_ok=True)
                name = f"frame_{rank:05d}.jpg"
                data = bytes(msg.data) if conn.msgtype.endswith("CompressedImage") else b""
                if data[:2] == b"\xff\xd8":
                    (d / name).write_bytes(data)  # a JPEG already: copied as recorded
                else:
                    img = decode_image(msg, conn.msgtype)
                    if img.dtype != np.uint8:
                        img = np.clip(img.astype(np.float64) * scale16, 0, 255).astype(np.uint8)
                    if img.ndim == 2:
                        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)  # NeRF loaders expect 3 channels
                    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(s.jpeg_quality)])
                    if not ok:
                        raise InputError(f"cannot encode image {k} as JPEG", p)
                    (d / name).write_bytes(enc.tobytes())
            for cut in cuts:
                if not cut.indices:
                    continue
                info_cut: dict[str, Any] = rep.cuts[cut.name]
                rel_of = info_cut.pop("_rel")
                frames = [FrameRecord(f"images/frame_{r:05d}.jpg", int(st_arr[c]), float(sh[c]), cut.instance,
                                      {"relative_sharpness": round(rel_of[c], 4), "record_ns": records[c]})
                          for r, c in enumerate(cut.indices)]
                fs = FrameSet(bag=str(p.resolve()), topic=topic, frames=frames, camera_frame=frame_id,
                              instance=cut.instance, window=(cut.start_ns, cut.stop_ns),
                              stats={k2: v for k2, v in info_cut.items() if k2 not in ("start_ns", "stop_ns")})
                write_frames(tmp / _dir_name(cut.instance) / "frames.json", fs)
        rep.seconds_writing = time.perf_counter() - t_w
        for cut_info in rep.cuts.values():
            cut_info.pop("_rel", None)
    return rep


def _deserialize(reader: Any, raw: bytes, msgtype: str, path: Path) -> Any:
    try:
        return reader.deserialize(raw, msgtype)
    except Exception as exc:
        raise InputError(f"bag is damaged or truncated: {type(exc).__name__}: {exc}", path) from exc


def _make_cuts(s: ExtractSettings, p: Path, bag_start: int, stamps: npt.NDArray[np.int64], T: F64 | None,
               valid: npt.NDArray[np.bool_] | None) -> list[Cut]:
    chosen = [x for x in (s.plan, s.instances) if x is not None]
    if len(chosen) > 1 or (chosen and (s.start is not None or s.stop is not None)):
        raise InputError("use one of --plan, --instances or --start/--stop")
    if s.plan is not None:
        return [Cut(_dir_name(i), i, a, b) for i, a, b in _plan_windows(s.plan, bag_start)]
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
        raise InputError("--stop comes before --start")
    return [Cut("all", -1, lo, hi)]
