"""Reading ROS bags with `rosbags`: opening any kind (typed errors), the messages of some
topics (a damaged bag is a typed error saying how far the read got), decoding (a failure is a
value, never a traceback), and `fgloc import rosbag --list`'s description of a bag."""

from __future__ import annotations

import itertools
import sqlite3
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fgloc.core.errors import Interrupted, LogFormatError
from fgloc.io.live.mapping import MappingError
from fgloc.io.rosmap import fields_of, plain

SHOW_FIELDS = 60  # `--list`: field lines shown per topic


def bag_error(bag: Path, err: BaseException, at: int = 0) -> LogFormatError:
    if at:
        return LogFormatError(str(bag), at, f"the bag is damaged after {at} messages ({err})")
    return LogFormatError(str(bag), 0, f"not a readable ROS bag ({err})")


# what rosbags' readers raise on a damaged bag, beside their own ReaderErrors
_DAMAGE: tuple[type[BaseException], ...] = (
    *(OSError, ValueError, KeyError, IndexError, OverflowError, AssertionError),
    *(struct.error, UnicodeDecodeError, sqlite3.DatabaseError, EOFError),
)


def _damage() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2

    return (*_DAMAGE, AnyReaderError, ReaderError1, ReaderError2)


def read_messages(bag: Path, reader: Any, conns: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
    """The bag's messages on `conns`; a damaged bag is a LogFormatError saying how far the
    read got."""
    damage = _damage()
    it = reader.messages(connections=conns)
    done = 0
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Interrupted:
            raise
        except damage as err:
            raise bag_error(bag, err, at=done or 1) from err
        done += 1
        yield item


@contextmanager
def open_bag(bag: Path, types: dict[str, str] | None = None) -> Iterator[Any]:
    """An open `rosbags` AnyReader of a ROS 1 `.bag`, a ROS 2 bag folder or a `.mcap` file
    (typed errors for anything else). Types the bag does not define come from `types` (name
    -> .msg definition), then from the standard messages (ROS 1 Noetic's, ROS 2 Humble's)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise LogFormatError(str(bag), 0, "no such bag")
    store = get_typestore(Stores.ROS1_NOETIC if bag.suffix == ".bag" else Stores.ROS2_HUMBLE)
    for name, text in (types or {}).items():
        try:
            store.register(get_types_from_msg(text, name))
        except (TypesysError, ValueError) as err:
            raise MappingError(f"the map's type {name}: not a .msg definition ({err})") from err
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except Interrupted:
        raise
    except _damage() as err:
        raise bag_error(bag, err) from err
    try:
        known = set(reader.typestore.fielddefs)
        missing = {k: v for k, v in store.fielddefs.items() if k not in known}
        if missing:
            reader.typestore.register(missing)
        yield reader
    finally:
        reader.close()


def describe_bag(bag: Path, types: dict[str, str] | None = None) -> str:
    """Each topic's type and message count, and its first message's fields and values: what
    a map is written from."""
    rows: list[str] = []
    with open_bag(bag, types) as reader:
        topics = reader.topics
        rows.append(f"{bag}: {len(topics)} topics, {reader.message_count} messages")
        firsts: dict[str, Any] = {}
        for conn in reader.connections:
            if conn.topic in firsts:
                continue
            for _, _, raw in itertools.islice(read_messages(bag, reader, [conn]), 1):
                firsts[conn.topic] = decoded(reader, raw, conn.msgtype)
        for topic, info in sorted(topics.items()):
            rows.append(f"{topic}  {info.msgtype}  {info.msgcount} messages")
            msg = firsts.get(topic)
            lines = list(_walk(msg, "")) if msg is not None else []
            rows += [f"    {line}" for line in lines[:SHOW_FIELDS]]
            if len(lines) > SHOW_FIELDS:
                rows.append(f"    ... {len(lines) - SHOW_FIELDS} more")
    return "\n".join(rows)


def decoded(reader: Any, raw: bytes, msgtype: str) -> Any:
    try:
        return reader.deserialize(raw, msgtype)
    except Interrupted:
        raise
    except Exception as err:  # any decoding failure is reported, never a traceback
        return Undecoded(f"cannot decode: {err}")


@dataclass(frozen=True)
class Undecoded:
    reason: str


def _walk(obj: Any, prefix: str, depth: int = 0) -> Iterator[str]:
    if isinstance(obj, Undecoded):
        yield f"<{obj.reason}>"
        return
    names = fields_of(obj)
    if (names and not (hasattr(obj, "sec") and hasattr(obj, "nanosec"))) and depth < 8:
        for name in names:
            yield from _walk(getattr(obj, name), f"{prefix}.{name}" if prefix else name, depth + 1)
        return
    value = plain(obj)
    if isinstance(value, list | tuple) and value and fields_of(value[0]):
        yield f"{prefix}: a list of {len(value)}"
        yield from _walk(value[0], f"{prefix}[0]", depth + 1)
        return
    text = repr(value)
    yield f"{prefix} = {text if len(text) <= 70 else text[:67] + '...'}"
