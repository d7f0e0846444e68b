"""The map of `fgloc import rosbag`: which topic becomes which record, field by field.

A bag's messages are typed ROS messages; fgloc's records are the log format's. The map (YAML
or JSON) says, per topic, which record type each message becomes and where each of its
fields comes from (docs/rosbag.md has the whole format):

    ids: {"7": uav, "0x1A2B": anchor3}    # an ID as a message gives it -> fgloc's node ID
                                          # (an integer field of 6699 matches "0x1A2B")
    anchors:                              # written first (the log's ENU frame, m)
      anchor3: {xyz: [4.0, 0.0, 2.1], sigma: 0.02}
    reorder_s: 2.0                        # how far records may be out of time order
    types:                                # message types the bag does not define
      uwb_msgs/msg/Range: "std_msgs/Header header\nuint16 to_id\nfloat64 distance_mm"
    topics:
      /uwb/range:
        record: range
        time: header.stamp                # default: header.stamp where there is one, else bag
        each: measurements                # optional: one record per element of this list
        fields:
          a: {value: uav}                 # a literal
          b: to_id                        # a field path: dots, [i] for an index
          range: {path: distance_mm, scale: 0.001}
          sigma: 0.1
      /vicon/drone:
        record: truth
        fields:
          id: {value: drone}
          xyz: [pose.position.x, pose.position.y, pose.position.z]
          yaw: {yaw_of: pose.orientation}  # from a quaternion (x, y, z, w)

Everything wrong with the map itself (an unknown record type or field, a field the record
needs and the map does not give, a path the message does not have) is a `MappingError`
before anything is written; a message whose values do not make a valid record is skipped and
counted by the importer.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from collections.abc import Iterator
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from fgloc.core.errors import FglocError
from fgloc.core.records import RECORD_TYPES
from fgloc.io.live.mapping import MappingError
from fgloc.io.schema import parse_record

DEFAULT_REORDER_S = 2.0
MAX_REORDER_S = 600.0
BAG_TIME = "bag"  # `time: bag`: the time the bag received the message
_PATH = re.compile(r"^/?[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*)*$")
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")
_EULER = {"roll_of": 0, "pitch_of": 1, "yaw_of": 2}


class MapPathError(MappingError):
    """A map's path names a field the message does not have."""


class MessageValueError(ValueError):
    """A message's value cannot be read as the map asks (an index past a list's end, a time
    that is not one): the message is skipped and counted."""


@dataclass(frozen=True)
class Spec:
    """Where one record field comes from: a literal, a path (scaled, offset, square-rooted),
    an Euler angle of a quaternion at a path, or a list of these (a vector)."""

    literal: Any = None
    path: tuple[tuple[str, tuple[int, ...]], ...] = ()
    root: bool = False  # the path starts at the message, not at the `each` element
    text: str = ""
    scale: float = 1.0
    offset: float = 0.0
    sqrt: bool = False
    euler: int | None = None
    items: tuple[Spec, ...] | None = None

    def value(self, element: Any, message: Any) -> Any:
        if self.items is not None:
            return [item.value(element, message) for item in self.items]
        if not self.path:
            return self.literal
        raw = resolve(message if self.root else element, self)
        if self.euler is not None:
            return euler_angle(raw, self.euler, self.text)
        return self._number(plain(raw))

    def _number(self, raw: Any) -> Any:
        if self.scale == 1.0 and self.offset == 0.0 and not self.sqrt:
            return raw
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise MessageValueError(f"'{self.text}' is not a number to scale ({raw!r})")
        value = raw * self.scale + self.offset
        if self.sqrt:
            value = math.sqrt(value) if value >= 0 else math.nan
        return value


@dataclass(frozen=True)
class TopicMap:
    """What one topic's messages become."""

    topic: str
    record: str
    fields: dict[str, Spec]
    time: Spec | None  # None: header.stamp where the message has one, else the bag's time
    each: Spec | None = None
    extra: dict[str, Spec] = field(default_factory=dict)
    node_fields: tuple[str, ...] = ()  # one ID each
    time_fields: tuple[str, ...] = ()
    node_list_fields: tuple[str, ...] = ()  # a list of IDs each

    @property
    def timed(self) -> bool:
        return "t" in self.time_fields


@dataclass
class BagMap:
    topics: dict[str, TopicMap]
    ids: dict[str, str] = field(default_factory=dict)
    anchors: list[dict[str, Any]] = field(default_factory=list)
    reorder_s: float = DEFAULT_REORDER_S
    types: dict[str, str] = field(default_factory=dict)  # type name -> .msg definition
    used_ids: set[str] = field(default_factory=set)  # the node IDs `ids` gave

    def node(self, raw: Any) -> Any:
        """A message's ID as fgloc's node ID: through `ids` (an integer also by its hex
        spelling there), else as written: an integer as its decimal digits, bytes (or a
        uint8[] / char[] array) as text up to the first NUL."""
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, int | np.integer):
            raw = str(int(raw))
        elif isinstance(raw, np.ndarray) and raw.dtype.kind in "uiS" and raw.ndim == 1:
            raw = bytes(raw.astype(np.uint8)) if raw.dtype.kind != "S" else raw.tobytes()
        elif (
            isinstance(raw, list) and raw and all(isinstance(v, int) and 0 <= v < 256 for v in raw)
        ):
            raw = bytes(raw)
        if isinstance(raw, bytes | bytearray):
            raw = bytes(raw).split(b"\0", 1)[0].decode("utf-8", "replace")
        if isinstance(raw, str):
            node = self.ids.get(raw, self.ids.get(raw.lower()))
            if node is None:
                return raw
            self.used_ids.add(node)
            return node
        return raw

    def unused_ids(self) -> list[str]:
        """The map's `ids` entries no message matched (a wrong spelling of an ID)."""
        return sorted({n for n in self.ids.values() if n not in self.used_ids})


def read_bag_map(path: Path) -> BagMap:
    """The map in file `path` (YAML or JSON); a MappingError says what is wrong with it."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MappingError(f"cannot read map {path}: {err}") from err
    if Path(path).suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise MappingError(f"map {path} is not JSON: {err}") from err
    else:
        import yaml

        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise MappingError(f"map {path} is not YAML: {err}") from err
    bag_map = bag_map_from_json(doc, str(path))
    for name, text in list(bag_map.types.items()):  # a definition may be a .msg file's name
        if text.endswith(".msg") and "\n" not in text:
            file = Path(path).parent / text
            try:
                bag_map.types[name] = file.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as err:
                raise MappingError(f"{path}: types[{name!r}]: cannot read {file}: {err}") from err
    return bag_map


def bag_map_from_json(doc: Any, where: str = "map") -> BagMap:
    """A map from its parsed document; every inconsistency is a MappingError."""
    if not isinstance(doc, dict):
        raise MappingError(f"{where}: expected a mapping with 'topics'")
    _only(doc, {"topics", "ids", "anchors", "reorder_s", "types"}, where)
    topics_doc = doc.get("topics")
    if not isinstance(topics_doc, dict) or not topics_doc:
        raise MappingError(f"{where}: 'topics' must map at least one topic to a record")
    ids_doc = doc.get("ids") or {}
    if not isinstance(ids_doc, dict):
        raise MappingError(f"{where}: 'ids' must map message IDs to node IDs")
    ids = {str(k): _node_text(v, f"{where}: ids[{k!r}]") for k, v in ids_doc.items()}
    ids |= {k.lower(): v for k, v in ids.items() if k.lower() not in ids}
    for key, node in list(ids.items()):  # "0x1B58" also matches an integer field of 7000
        if key.lower().startswith("0x"):
            with contextlib.suppress(ValueError):
                ids.setdefault(str(int(key, 16)), node)
    reorder = doc.get("reorder_s", DEFAULT_REORDER_S)
    if (
        isinstance(reorder, bool)
        or not isinstance(reorder, int | float)
        or not 0 <= reorder <= MAX_REORDER_S
    ):
        raise MappingError(f"{where}: 'reorder_s' must be 0-{MAX_REORDER_S:g} s, got {reorder!r}")
    topics = {
        str(name): _topic(str(name), spec, f"{where}: topic {name}")
        for name, spec in topics_doc.items()
    }
    types = doc.get("types") or {}
    if not isinstance(types, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in types.items()
    ):
        raise MappingError(f"{where}: 'types' must map type names to .msg definitions")
    anchors = _anchors(doc.get("anchors"), where)
    return BagMap(topics, ids, anchors, float(reorder), {str(k): str(v) for k, v in types.items()})


def _only(doc: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(doc) - allowed, key=str)
    if unknown:
        raise MappingError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _node_text(value: Any, where: str) -> str:
    if isinstance(value, bool) or not isinstance(value, str | int) or str(value) == "":
        raise MappingError(f"{where} must be a non-empty node ID, got {value!r}")
    return str(value)


def _anchors(doc: Any, where: str) -> list[dict[str, Any]]:
    if doc is None:
        return []
    if not isinstance(doc, dict):
        raise MappingError(f"{where}: 'anchors' must map node IDs to {{xyz: [x, y, z]}}")
    out = []
    for name, spec in doc.items():
        what = f"{where}: anchors[{name!r}]"
        if isinstance(spec, list):
            spec = {"xyz": spec}
        if not isinstance(spec, dict) or "xyz" not in spec:
            raise MappingError(f"{what} must be [x, y, z] or {{xyz: [x, y, z], sigma: s}}")
        _only(spec, {"xyz", "sigma"}, what)
        obj = {"type": "anchor", "id": _node_text(name, what)} | spec
        try:
            parse_record(obj)
        except FglocError as err:
            raise MappingError(f"{what}: {err}") from err
        out.append(obj)
    return out


def _topic(topic: str, doc: Any, where: str) -> TopicMap:
    if not isinstance(doc, dict):
        raise MappingError(f"{where}: expected {{record: TYPE, fields: {{...}}}}")
    _only(doc, {"record", "fields", "time", "each", "extra"}, where)
    kind = doc.get("record")
    if not isinstance(kind, str) or kind not in RECORD_TYPES or kind == "estimate":
        choices = sorted(k for k in RECORD_TYPES if k != "estimate")
        raise MappingError(f"{where}: 'record' must be one of {choices}, got {kind!r}")
    cls = RECORD_TYPES[kind]
    logged = {f.name: f for f in fields(cls) if "check" in f.metadata}
    given = doc.get("fields") or {}
    if not isinstance(given, dict):
        raise MappingError(f"{where}: 'fields' must map {kind}'s fields to where they come from")
    unknown = sorted(set(given) - set(logged), key=str)
    if unknown:
        raise MappingError(
            f"{where}: {kind} has no field(s) {unknown} (it has {sorted(logged)}; "
            "extension fields go under 'extra')"
        )
    specs = {name: parse_spec(v, f"{where}: {name}") for name, v in given.items()}
    if "t" in given:
        raise MappingError(f"{where}: a record's time is the topic's 'time', not a field")
    time_fields = tuple(n for n, f in logged.items() if f.metadata["check"] == "time")
    needed = [n for n, f in logged.items() if f.default is MISSING and n not in specs and n != "t"]
    if needed:
        raise MappingError(f"{where}: {kind} needs field(s) {needed} that the map does not give")
    time_doc = doc.get("time")
    time = None
    if time_doc is not None and "t" not in time_fields:
        raise MappingError(f"{where}: a {kind} record has no time; drop 'time'")
    if "t" in time_fields and time_doc is not None and time_doc != BAG_TIME:
        time = parse_spec(time_doc, f"{where}: time")
    elif time_doc == BAG_TIME:
        time = Spec(literal=BAG_TIME)
    each = None if doc.get("each") is None else parse_spec(doc["each"], f"{where}: each")
    if each is not None and not each.path:
        raise MappingError(f"{where}: 'each' must be a field path to a list")
    extra_doc = doc.get("extra") or {}
    if not isinstance(extra_doc, dict):
        raise MappingError(f"{where}: 'extra' must map extension field names to values")
    bad = [k for k in extra_doc if not isinstance(k, str) or not k or k in logged or k == "type"]
    if bad:
        raise MappingError(
            f"{where}: extra field names must be non-empty and not {kind}'s own (got {bad})"
        )
    extra = {str(k): parse_spec(v, f"{where}: extra {k}") for k, v in extra_doc.items()}
    nodes = tuple(n for n, f in logged.items() if f.metadata["check"] == "node")
    lists = tuple(n for n, f in logged.items() if f.metadata["check"] == "node_ids")
    return TopicMap(topic, kind, specs, time, each, extra, nodes, time_fields, lists)


def parse_spec(doc: Any, where: str) -> Spec:
    """One field's source: a path (a string), a literal number or boolean, a list (a vector),
    or {value: X} / {path: P, scale, offset, sqrt} / {yaw_of|pitch_of|roll_of: P}."""
    if isinstance(doc, str):
        return _path_spec(doc, where)
    if doc is None or isinstance(doc, bool | int | float):
        return Spec(literal=doc)
    if isinstance(doc, list):
        if not doc:
            raise MappingError(f"{where}: an empty list")
        return Spec(items=tuple(parse_spec(v, f"{where}[{i}]") for i, v in enumerate(doc)))
    if not isinstance(doc, dict):
        raise MappingError(f"{where}: expected a path, a number, a list or a mapping")
    keys = set(doc)
    if "value" in doc:
        _only(doc, {"value"}, where)
        return Spec(literal=doc["value"])
    euler = keys & set(_EULER)
    if euler:
        _only(doc, euler, where)
        if len(euler) > 1:
            raise MappingError(f"{where}: one of {sorted(_EULER)} at a time")
        (key,) = euler
        base = _path_spec(doc[key], where)
        return Spec(path=base.path, root=base.root, text=base.text, euler=_EULER[key])
    if "path" in doc:
        _only(doc, {"path", "scale", "offset", "sqrt"}, where)
        base = _path_spec(doc["path"], where)
        scale, offset = _numeric(doc.get("scale", 1.0)), _numeric(doc.get("offset", 0.0))
        for name, v in (("scale", scale), ("offset", offset)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise MappingError(f"{where}: '{name}' must be a finite number, got {v!r}")
        if not isinstance(doc.get("sqrt", False), bool):
            raise MappingError(f"{where}: 'sqrt' must be true or false")
        return Spec(
            path=base.path,
            root=base.root,
            text=base.text,
            scale=float(scale),
            offset=float(offset),
            sqrt=bool(doc.get("sqrt", False)),
        )
    raise MappingError(
        f"{where}: a mapping needs 'value', 'path' or one of {sorted(_EULER)} (got {sorted(keys)})"
    )


def _numeric(value: Any) -> Any:
    """A number, or a string that is one (YAML 1.1 reads `1e-9`, without a point, as text)."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _path_spec(text: Any, where: str) -> Spec:
    if not isinstance(text, str) or not _PATH.match(text):
        raise MappingError(f"{where}: {text!r} is not a field path (a.b[0].c)")
    steps = tuple(
        (name, tuple(int(i) for i in re.findall(r"\d+", index)))
        for name, index in _STEP.findall(text.lstrip("/"))
    )
    return Spec(path=steps, root=text.startswith("/"), text=text)


def resolve(obj: Any, spec: Spec) -> Any:
    """The value at `spec`'s path in a message (or element); a field the type does not have
    is a MapPathError (the map is wrong), an index past a list's end a MessageValueError."""
    for name, indices in spec.path:
        if not hasattr(obj, name):
            have = sorted(fields_of(obj))
            raise MapPathError(f"'{spec.text}': no field '{name}' here (there are {have})")
        obj = getattr(obj, name)
        for i in indices:
            try:
                obj = obj[i]
            except (IndexError, TypeError, KeyError):
                raise MessageValueError(f"'{spec.text}': no element [{i}]") from None
    return obj


def fields_of(obj: Any) -> list[str]:
    """A message's field names (rosbags' messages are dataclasses)."""
    names = getattr(obj, "__dataclass_fields__", None)
    if names is not None:
        return [n for n in names if not n.startswith("_") and not n.isupper()]
    return []


def plain(raw: Any) -> Any:
    """A message value as JSON would hold it: numpy scalars and arrays as numbers and lists,
    a ROS time or duration (sec, nanosec) as seconds (rounded to the nanosecond, so that a
    time written from a decimal reads back as that decimal), bytes as text."""
    if isinstance(raw, np.generic):
        return raw.item()
    if isinstance(raw, np.ndarray):
        return raw.tolist()
    if hasattr(raw, "sec") and hasattr(raw, "nanosec"):
        return round(int(raw.sec) + int(raw.nanosec) / 1e9, 9)
    if isinstance(raw, bytes | bytearray):
        return raw.decode("utf-8", "replace")
    return raw


def euler_angle(q: Any, axis: int, text: str) -> float:
    """Roll (0), pitch (1) or yaw (2) of the Z-Y-X Euler angles of a quaternion message (x, y,
    z, w), the log format's convention."""
    try:
        x, y, z, w = (float(plain(getattr(q, k))) for k in ("x", "y", "z", "w"))
    except (AttributeError, TypeError, ValueError):
        raise MessageValueError(f"'{text}' is not a quaternion (x, y, z, w)") from None
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not norm > 0 or not math.isfinite(norm):
        raise MessageValueError(f"'{text}': a quaternion of norm {norm:g}")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    if axis == 0:
        return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    if axis == 1:
        return math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def stamp_of(message: Any) -> float | None:
    """A message's header.stamp in seconds, None if it has no header."""
    header = getattr(message, "header", None)
    stamp = getattr(header, "stamp", None)
    return None if stamp is None else float(plain(stamp))


def record_objects(
    tmap: TopicMap, bag_map: BagMap, message: Any, bag_t: float
) -> Iterator[dict[str, Any]]:
    """The JSON objects of the records one message gives (before the log format's checks):
    one, or one per element of `each`. Raises MapPathError (a map error) or MessageValueError."""
    if tmap.time is None:
        stamp = stamp_of(message)
        t = bag_t if stamp is None else stamp
    elif tmap.time.literal == BAG_TIME:
        t = bag_t
    else:
        t = plain(tmap.time.value(message, message))
    if tmap.timed and (isinstance(t, bool) or not isinstance(t, int | float)):
        raise MessageValueError(f"the time is not a number ({t!r})")
    elements: Any = [message]
    if tmap.each is not None:
        elements = resolve(message, tmap.each)
        if isinstance(elements, str | bytes) or not hasattr(elements, "__len__"):
            raise MapPathError(f"'{tmap.each.text}' is not a list")
    for element in elements:
        obj: dict[str, Any] = {"type": tmap.record}
        if tmap.timed:
            obj["t"] = t
        for name, spec in tmap.fields.items():
            value = spec.value(element, message)
            if name in tmap.node_fields:  # a uint8[] array is one ID, as text
                value = bag_map.node(value)
            elif name in tmap.node_list_fields and isinstance(value, list):
                value = [bag_map.node(v) for v in value]
            elif name in tmap.time_fields:
                value = plain(value)
            obj[name] = value
        for name, spec in tmap.extra.items():
            obj[name] = plain(spec.value(element, message))
        yield obj
