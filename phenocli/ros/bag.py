"""Opening bags (ROS1 ``.bag``, ROS2 sqlite3 and mcap) through rosbags' AnyReader.

What real bags teach: group a topic's messages by topic name, not by connection; an empty bag is
an error, not a crash; a ROS2 bag can be a folder named ``*.bag``; old ROS2 bags carry no
message definitions and need a default typestore.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from phenocli.errors import InputError, TopicError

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


@contextlib.contextmanager
def open_bag(path: str | Path, *, allow_empty: bool = False) -> Iterator[tuple[Any, BagInfo]]:
    """Open a bag; yield ``(reader, info)``. Refuses missing, unreadable and empty bags."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise InputError("no such bag", p)
    with contextlib.ExitStack() as stack:
        rp = _reader_path(p, stack)
        try:
            reader = AnyReader([rp], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            stack.enter_context(reader)
        except Exception as exc:  # rosbags raises several unrelated error classes here
            raise InputError(f"cannot read bag: {exc}", p) from exc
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
