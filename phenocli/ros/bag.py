"""Opening bags (ROS1 ``.bag``, ROS2 sqlite3 and mcap) through rosbags' AnyReader.

What real bags teach: group a topic's messages by topic name, not by connection; an empty bag is
an error, not a crash; a ROS2 bag can be a folder named ``*.bag``; old ROS2 bags carry no
message definitions and need a default typestore.

A recording cut short (the robot lost power mid-row) is read as far as it goes where the format
allows it, with a warning naming the last time recorded: a ROS2 folder without its
``metadata.yaml`` (written only when the recorder closes) is read from its storage files, and an
mcap file without its summary and footer is read up to its last whole record (rosbags needs the
footer, so a repaired copy, the records plus a footer without summary, is read from a temporary
folder). A ROS1 bag without its index is refused with the command that rebuilds it, and a sqlite3
file cut mid-page cannot be opened by SQLite at all.
"""

from __future__ import annotations

import contextlib
import struct
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from phenocli.errors import InputError, TopicError
from phenocli.log import get_logger

log = get_logger("ros.bag")

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MCAP_DATA_END = 0x0F
_MCAP_FOOTER = 0x02
_MCAP_SUMMARY_OPS = frozenset({0x08, 0x09, 0x0A, 0x0B, 0x0C, 0x0D, 0x0E})
"""Records that only the summary section holds (chunk/attachment/metadata indexes, statistics,
summary offsets): where they start, the data section has ended."""

__all__ = ["BagInfo", "deserialize", "iter_messages", "open_bag", "pick_topic", "stamp_ns"]


@dataclass
class BagInfo:
    path: Path
    topics: dict[str, str]  # topic name -> message type (ROS2 spelling, e.g. sensor_msgs/msg/Image)
    counts: dict[str, int]

    def listing(self) -> str:
        if not self.topics:
            return "the bag has no topics"
        return "topics in the bag: " + ", ".join(
            f"{t} ({self.topics[t]}, {self.counts[t]})" for t in sorted(self.topics)
        )


def _reader_path(p: Path, stack: contextlib.ExitStack) -> Path:
    # AnyReader takes any path ending in .bag for ROS1; a ROS2 folder can be named so too.
    if p.is_dir() and p.suffix == ".bag":
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="phenocli-bag-")))
        link = tmp / (p.stem + "_ros2")
        link.symlink_to(p.resolve(), target_is_directory=True)
        return link
    return p


def mcap_whole_records_end(path: Path) -> int | None:
    """Byte offset where the last whole record of ``path``'s data section ends, or None when the
    file has its footer (nothing to recover) or is not mcap. Walks the record headers only."""
    size = path.stat().st_size
    with path.open("rb") as f:
        if f.read(8) != MCAP_MAGIC:
            return None
        f.seek(size - 8)
        if size >= 8 + 37 and f.read(8) == MCAP_MAGIC:
            return None
        pos = 8
        while pos + 9 <= size:
            f.seek(pos)
            op, length = struct.unpack("<BQ", f.read(9))
            if op in (_MCAP_DATA_END, _MCAP_FOOTER) or op in _MCAP_SUMMARY_OPS or pos + 9 + length > size:
                break
            pos += 9 + length
    return pos


def recover_mcap(path: Path, folder: Path, end: int | None = None) -> Path:
    """A copy of a cut-short mcap file, its whole records then a data end and a footer without
    summary, which rosbags reads by scanning. Returns the copy's path. ``end``: where its whole
    records end, when already scanned (``mcap_whole_records_end``)."""
    end = mcap_whole_records_end(path) if end is None else end
    if end is None or end <= 8:
        raise InputError("the mcap file holds no whole record to recover", path)
    out = folder / path.name
    with path.open("rb") as src, out.open("wb") as dst:
        remaining = end
        while remaining:
            chunk = src.read(min(remaining, 1 << 24))
            if not chunk:
                break
            dst.write(chunk)
            remaining -= len(chunk)
        dst.write(struct.pack("<BQI", _MCAP_DATA_END, 4, 0))
        dst.write(struct.pack("<BQQQI", _MCAP_FOOTER, 20, 0, 0, 0))
        dst.write(MCAP_MAGIC)
    return out


def _recording_files(p: Path) -> list[Path]:
    return sorted(x for x in p.iterdir() if x.suffix in (".mcap", ".db3") and x.is_file())


def _cut_short_paths(p: Path, stack: contextlib.ExitStack) -> tuple[list[Path], str] | None:
    """Paths to read a cut-short recording from, and what was wrong, or None when ``p`` is not one.

    A ROS2 folder without ``metadata.yaml`` is read from its storage files, an mcap file (alone or
    in a folder) without its footer from a recovered copy. Each mcap file is scanned once."""
    if p.is_dir():
        files, closed = _recording_files(p), (p / "metadata.yaml").exists()
    elif p.is_file() and p.suffix == ".mcap":
        files, closed = [p], True  # a bare storage file: only a missing footer makes it cut short
    else:
        return None
    ends = {f: mcap_whole_records_end(f) for f in files if f.suffix == ".mcap"}
    if not files or (closed and all(e is None for e in ends.values())):
        return None
    why = ("it has no metadata.yaml" if not closed
           else "its mcap file has no footer" if p.is_dir() else "the mcap file has no footer")
    tmp: Path | None = None
    out: list[Path] = []
    for f in files:
        end = ends.get(f)
        if end is not None:
            if tmp is None:
                tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="phenocli-recover-")))
            out.append(recover_mcap(f, tmp, end))
        else:
            out.append(f)
    return out, why


def _refusal(exc: Exception, p: Path) -> InputError:
    text = str(exc)
    if p.is_file() and p.suffix == ".bag" and ("index" in text.lower() or "header" in text.lower()):
        return InputError(
            "cannot read bag: its index is missing or damaged, as in a ROS1 bag cut short (its "
            f"messages are kept): rebuild the index with `rosbag reindex {p}` (ROS1 tools; it keeps "
            "a .orig.bag copy) and run again", p)
    if "malformed" in text:
        return InputError(f"cannot read bag: {text.strip()}; a sqlite3 file cut mid-write cannot be "
                          "opened (SQLite's own `.recover` may save its pages)", p)
    return InputError(f"cannot read bag: {exc}", p)


def _open_reader(paths: list[Path], stack: contextlib.ExitStack) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    reader = AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    stack.enter_context(reader)
    return reader


@contextlib.contextmanager
def open_bag(path: str | Path, *, allow_empty: bool = False) -> Iterator[tuple[Any, BagInfo]]:
    """Open a bag; yield ``(reader, info)``. Refuses missing, unreadable and empty bags; reads a
    recording cut short as far as it goes, with a warning (see the module's docstring)."""
    p = Path(path)
    if not p.exists():
        raise InputError("no such bag", p)
    with contextlib.ExitStack() as stack:
        try:
            cut = _cut_short_paths(p, stack)
        except (OSError, struct.error) as exc:
            raise InputError(f"cannot read bag: {exc}", p) from exc
        try:
            reader = _open_reader(cut[0] if cut else [_reader_path(p, stack)], stack)
        except Exception as exc:  # rosbags raises several unrelated error classes here
            raise _refusal(exc, p) from exc
        if cut is not None:
            n = sum(int(c.msgcount) for c in reader.connections)
            last = (reader.end_time - 1 - reader.start_time) / 1e9 if n else 0.0
            log.warning("%s: the recording was cut short (%s): using the %d messages recorded, "
                        "up to %.3f s after its start (stamp %d ns)", p, cut[1], n, last,
                        reader.end_time - 1 if n else 0)
        topics: dict[str, str] = {}
        counts: dict[str, int] = {}
        for c in reader.connections:
            topics.setdefault(c.topic, c.msgtype)
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
        info = BagInfo(p, topics, counts)
        if not allow_empty and sum(counts.values()) == 0:
            raise InputError("the bag has no messages", p)
        yield reader, info


def pick_topic(
    info: BagInfo, msgtypes: Sequence[str], asked: str | None, what: str, option: str,
    required: bool = True,
) -> str | None:
    """The topic to read: ``asked`` if given (it must exist), else the one topic of a type in
    ``msgtypes``. Several candidates or none are errors that list what the bag has."""
    if asked:
        if asked not in info.topics:
            raise TopicError(f"no topic {asked!r}; {info.listing()}", info.path)
        if info.topics[asked] not in msgtypes:
            raise TopicError(
                f"topic {asked!r} is {info.topics[asked]}, expected {' or '.join(msgtypes)}",
                info.path,
            )
        return asked
    cands = sorted(t for t, ty in info.topics.items() if ty in msgtypes and info.counts[t] > 0)
    if len(cands) == 1:
        return cands[0]
    if not cands:
        if not required:
            return None
        raise TopicError(f"no {what} topic ({' or '.join(msgtypes)}); {info.listing()}", info.path)
    raise TopicError(
        f"several {what} topics ({', '.join(cands)}); choose one with {option}", info.path
    )


def _damaged(exc: Exception, path: Path) -> InputError:
    return InputError(f"bag is damaged or truncated: {type(exc).__name__}: {exc}", path)


def deserialize(reader: Any, raw: bytes | memoryview, msgtype: str, path: Path) -> Any:
    """One message of ``reader``'s bag; bytes that do not deserialise are a damaged bag (InputError)."""
    try:
        return reader.deserialize(raw, msgtype)
    except Exception as exc:  # rosbags raises several unrelated error classes here
        raise _damaged(exc, path) from exc


def iter_messages(reader: Any, topics: Iterable[str], path: Path) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, record_ns, message)`` in record order for the named topics."""
    wanted = set(topics)
    conns = [c for c in reader.connections if c.topic in wanted]
    try:
        for conn, record_ns, raw in reader.messages(connections=conns):
            yield conn.topic, int(record_ns), deserialize(reader, raw, conn.msgtype, path)
    except InputError:
        raise
    except Exception as exc:  # reading the records themselves
        raise _damaged(exc, path) from exc


def stamp_ns(header: Any) -> int:
    """Nanoseconds of a std_msgs/Header stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
