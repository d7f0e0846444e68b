"""`fgloc import rosbag` on bags the tests write with `rosbags` (ROS 1, ROS 2 sqlite3, MCAP):
records round-trip through standard and custom messages, time order is restored within the
map's window, bad messages are skipped and counted, a wrong map is a MappingError, the bag is
never touched and a user's files in DIR are never overwritten."""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fgloc.core.errors import LogFormatError, UnsafeOutputError
from fgloc.core.records import Anchor, Fix, Range
from fgloc.io.live.mapping import MappingError
from fgloc.io.logformat import read_log
from fgloc.io.rosbag import import_rosbag
from fgloc.io.rosmap import bag_map_from_json, euler_angle
from fgloc.io.rosread import describe_bag

FORMATS = ("ros1", "sqlite3", "mcap")
UWB_RANGE = "float64 distance\nstring peer\n"
UWB_RANGES = "std_msgs/Header header\nstring tag\nfgloc_test/UwbRange[] ranges\n"
CUSTOM = {"fgloc_test/msg/UwbRange": UWB_RANGE, "fgloc_test/msg/UwbRanges": UWB_RANGES}


class Bag:
    """A bag being written: `add(topic, type, t, **fields)` with `header` filled from t."""

    def __init__(self, path: Path, fmt: str) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.fmt, self.path = fmt, path
        self.store = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
        for name, text in CUSTOM.items():
            self.store.register(get_types_from_msg(text, name))
        self.messages: list[tuple[str, str, int, Any]] = []

    def stamp(self, t: float) -> Any:
        sec = math.floor(t)
        return self.store.types["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=round((t - sec) * 1e9)
        )

    def header(self, t: float) -> Any:
        h = self.store.types["std_msgs/msg/Header"]
        extra = {"seq": 0} if self.fmt == "ros1" else {}
        return h(stamp=self.stamp(t), frame_id="world", **extra)

    def msg(self, msgtype: str, **values: Any) -> Any:
        return self.store.types[msgtype](**values)

    def add(self, topic: str, msgtype: str, bag_t: float, message: Any) -> None:
        self.messages.append((topic, msgtype, round(bag_t * 1e9), message))

    def write(self) -> Path:
        if self.fmt == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            path = self.path.with_suffix(".bag")
            with Writer1(path) as w1:
                self._write(w1, lambda m, t: self.store.serialize_ros1(m, t))
            return path
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
        with Writer(self.path, version=9, storage_plugin=plugin) as w2:
            self._write(w2, lambda m, t: self.store.serialize_cdr(m, t))
        return self.path

    def _write(self, writer: Any, serialize: Any) -> None:
        conns: dict[str, Any] = {}
        for topic, msgtype, t_ns, message in sorted(self.messages, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=self.store)
            writer.write(conns[topic], t_ns, serialize(message, msgtype))


MAP: dict[str, Any] = {
    "ids": {"7": "uav"},
    "anchors": {"beacon1": {"xyz": [0.0, 0.0, 0.0]}, "beacon2": [10.0, 0.0, 1.5]},
    "topics": {
        "/uwb/ranges": {
            "record": "range",
            "each": "ranges",
            "fields": {"a": "/tag", "b": "peer", "range": "distance", "sigma": 0.1},
        },
        "/uwb/sonar": {
            "record": "range",
            "fields": {"a": {"value": "uav"}, "b": "header.frame_id", "range": "range"},
        },
        "/gps": {
            "record": "fix",
            "fields": {
                "id": {"value": "uav"},
                "xyz": ["point.x", "point.y", "point.z"],
                "sigma": 2.5,
            },
        },
        "/navsat": {
            "record": "geo_fix",
            "fields": {
                "id": {"value": "uav"},
                "lla": ["latitude", "longitude", "altitude"],
                "sigma": [{"path": f"position_covariance[{i}]", "sqrt": True} for i in (0, 4, 8)],
            },
        },
        "/mocap": {
            "record": "truth",
            "fields": {
                "id": {"value": "uav"},
                "xyz": ["pose.position.x", "pose.position.y", "pose.position.z"],
                "yaw": {"yaw_of": "pose.orientation"},
            },
        },
    },
}


def _quaternion(bag: Bag, yaw: float) -> Any:
    return bag.msg(
        "geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
    )


def _fill(bag: Bag, n: int = 20, stamp_lag_s: float = 0.0) -> None:
    """Rounds at 5 Hz from t = 1000 s: each a list of two ranges (tag "7"), one sonar range,
    a GPS point, a NavSatFix and a mocap pose; the mocap's stamps `stamp_lag_s` behind."""
    for k in range(n):
        t = 1000.0 + 0.2 * k
        items = [
            bag.msg("fgloc_test/msg/UwbRange", distance=5.0 + 0.01 * k, peer="beacon1"),
            bag.msg("fgloc_test/msg/UwbRange", distance=6.0 + 0.01 * k, peer="beacon2"),
        ]
        ranges = bag.msg("fgloc_test/msg/UwbRanges", header=bag.header(t), tag="7", ranges=items)
        bag.add("/uwb/ranges", "fgloc_test/msg/UwbRanges", t + 0.01, ranges)
        sonar = bag.msg(
            "sensor_msgs/msg/Range",
            header=bag.header(t + 0.05),
            radiation_type=0,
            field_of_view=0.1,
            min_range=0.0,
            max_range=100.0,
            range=np.float32(7.25),
        )
        sonar.header.frame_id = "beacon2"
        bag.add("/uwb/sonar", "sensor_msgs/msg/Range", t + 0.06, sonar)
        point = bag.msg("geometry_msgs/msg/Point", x=1.0 + k, y=2.0, z=3.0)
        gps = bag.msg("geometry_msgs/msg/PointStamped", header=bag.header(t + 0.1), point=point)
        bag.add("/gps", "geometry_msgs/msg/PointStamped", t + 0.11, gps)
        status = bag.msg("sensor_msgs/msg/NavSatStatus", status=0, service=1)
        cov = np.array([4.0, 0, 0, 0, 4.0, 0, 0, 0, 9.0])
        nav = bag.msg(
            "sensor_msgs/msg/NavSatFix",
            header=bag.header(t + 0.12),
            status=status,
            latitude=48.1 + 1e-6 * k,
            longitude=11.5,
            altitude=520.0,
            position_covariance=cov,
            position_covariance_type=2,
        )
        bag.add("/navsat", "sensor_msgs/msg/NavSatFix", t + 0.13, nav)
        pose = bag.msg(
            "geometry_msgs/msg/Pose",
            position=bag.msg("geometry_msgs/msg/Point", x=float(k), y=0.5, z=2.0),
            orientation=_quaternion(bag, 0.1 * k - 1.0),
        )
        stamped = bag.msg(
            "geometry_msgs/msg/PoseStamped", header=bag.header(t - stamp_lag_s), pose=pose
        )
        bag.add("/mocap", "geometry_msgs/msg/PoseStamped", t + 0.15, stamped)


def _lines(path: Path) -> list[dict[str, Any]]:
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f]


def _digest(path: Path) -> str:
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return hashlib.sha256(b"".join(p.read_bytes() for p in files)).hexdigest()


def _bag(tmp_path: Path, fmt: str, **options: Any) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    bag = Bag(tmp_path / f"in-{fmt}", fmt)
    _fill(bag, **options)
    return bag.write()


@pytest.mark.parametrize("fmt", FORMATS)
def test_records_round_trip_through_standard_and_custom_messages(tmp_path: Path, fmt: str) -> None:
    path = _bag(tmp_path, fmt)
    before = _digest(path)
    result = import_rosbag(path, bag_map_from_json(MAP), tmp_path / "out")
    assert _digest(path) == before  # the bag is only read
    assert result.report.bad == 0, result.summary()
    records, report = read_log(result.log_path)
    assert report.bad == 0
    anchors = [r for r in records if isinstance(r, Anchor)]
    assert [a.id for a in anchors] == ["beacon1", "beacon2"]
    assert anchors[1].xyz == (10.0, 0.0, 1.5)
    ranges = [r for r in records if isinstance(r, Range)]
    assert len(ranges) == 60
    listed = [r for r in ranges if r.b == "beacon1"]
    assert [r.a for r in listed] == ["uav"] * 20  # "7" through `ids`
    assert listed[3].t == pytest.approx(1000.6) and listed[3].range == 5.03
    assert listed[3].sigma == 0.1
    sonar = [r for r in ranges if r.sigma is None]
    assert all(r.b == "beacon2" and r.range == 7.25 for r in sonar)
    fixes = [r for r in records if isinstance(r, Fix)]
    # the reader places geo_fix records in ENU: 20 GPS points and 20 NavSatFixes
    assert len(fixes) == 40
    gps = [f for f in fixes if f.sigma == 2.5]
    assert [f.xyz[0] for f in gps] == [1.0 + k for k in range(20)]
    geo = [f for f in fixes if f.sigma != 2.5]
    assert geo[0].sigma == (2.0, 2.0, 3.0)
    times = [r.t for r in records if hasattr(r, "t")]
    assert times == sorted(times)
    truth = _lines(result.truth_path)  # type: ignore[arg-type]
    assert len(truth) == 20
    assert truth[5]["xyz"] == [5.0, 0.5, 2.0]
    assert truth[5]["yaw"] == pytest.approx(0.5 - 1.0)
    assert result.written["range"] == 60 and result.written["anchor"] == 2


def test_rosbag_geo_fix_is_written_as_geo_fix(tmp_path: Path) -> None:
    path = _bag(tmp_path, "mcap", n=3)
    result = import_rosbag(path, bag_map_from_json(MAP), tmp_path / "out")
    geo = [r for r in _lines(result.log_path) if r["type"] == "geo_fix"]
    assert geo[0]["lla"] == [48.1, 11.5, 520.0] and geo[0]["sigma"] == [2.0, 2.0, 3.0]


def test_stamps_overtaken_by_other_topics_are_put_in_order(tmp_path: Path) -> None:
    path = _bag(tmp_path, "ros1", stamp_lag_s=0.9)
    result = import_rosbag(path, bag_map_from_json(MAP), tmp_path / "out")
    assert result.report.bad == 0
    truth = [r["t"] for r in _lines(result.truth_path)]  # type: ignore[arg-type]
    assert truth == sorted(truth) and len(truth) == 20
    log = [r["t"] for r in _lines(result.log_path) if "t" in r]
    assert log == sorted(log)


def test_a_record_later_than_the_window_is_skipped_and_counted_strict_refuses(
    tmp_path: Path,
) -> None:
    path = _bag(tmp_path, "ros1", stamp_lag_s=0.9)
    late_map = MAP | {"reorder_s": 0.0}
    # every mocap pose is stamped 0.9 s before the bag got it, but within 1 s: kept
    loose = import_rosbag(path, bag_map_from_json(late_map), tmp_path / "a")
    assert loose.report.bad == 0
    path2 = _bag(tmp_path / "b", "ros1", stamp_lag_s=3.0)
    mixed = {
        "reorder_s": 0.0,
        "topics": {
            "/mocap": MAP["topics"]["/mocap"],
            "/gps": {
                "record": "truth",
                "fields": {"id": {"value": "g"}, "xyz": ["point.x", "point.y", "point.z"]},
            },
        },
    }
    result = import_rosbag(path2, bag_map_from_json(mixed), tmp_path / "c")
    # every mocap pose is stamped 3 s before the GPS point the bag got just before it
    assert result.report.bad == 20 and result.written["truth"] == 20
    assert "reorder_s" in result.report.first_bad[0].reason
    assert result.report.first_bad[0].reason.startswith("/mocap")
    with pytest.raises(LogFormatError, match="reorder_s"):
        import_rosbag(path2, bag_map_from_json(mixed), tmp_path / "d", strict=True)


def test_bad_values_are_skipped_and_counted_by_message_number(tmp_path: Path) -> None:
    bag = Bag(tmp_path / "bad", "sqlite3")
    _fill(bag, n=4)
    for k, value in enumerate((-1.0, math.nan, 1e9)):
        items = [bag.msg("fgloc_test/msg/UwbRange", distance=value, peer="beacon1")]
        msg = bag.msg(
            "fgloc_test/msg/UwbRanges", header=bag.header(1001.0 + k), tag="7", ranges=items
        )
        bag.add("/uwb/ranges", "fgloc_test/msg/UwbRanges", 1001.0 + k, msg)
    result = import_rosbag(bag.write(), bag_map_from_json(MAP), tmp_path / "out")
    assert result.report.bad == 3, result.summary()
    assert all(b.reason.startswith("/uwb/ranges: ") for b in result.report.first_bad)
    assert result.written["range"] == 12
    assert "3 bad lines skipped" in result.summary()


def _map(**topic: Any) -> dict[str, Any]:
    """MAP's GPS topic alone, its keys replaced by `topic`'s."""
    return {"topics": {"/gps": MAP["topics"]["/gps"] | topic}}


@pytest.mark.parametrize(
    ("doc", "words"),
    [
        ({"topics": {"/gps": {"record": "fixx", "fields": {}}}}, "'record' must be one of"),
        (
            _map(fields={"id": "a", "xyz": [1, 2, 3], "sigma": 1, "sigam": 1}),
            "has no field(s) ['sigam']",
        ),
        (_map(fields={"xyz": [1, 2, 3]}), "needs field(s) ['id', 'sigma']"),
        (_map(fields={"id": "a", "xyz": "b[", "sigma": 1}), "is not a field path"),
        (_map(fields={"id": {"vlaue": 1}, "xyz": [1, 2, 3], "sigma": 1}), "needs 'value'"),
        ({"topics": {}}, "at least one topic"),
        ({"topics": {"/gps": {"record": "fix"}}, "reorder_s": -1}, "reorder_s"),
        ({"topics": {"/gps": {"record": "fix", "fields": {}, "colour": 1}}}, "unknown key"),
    ],
)
def test_a_wrong_map_is_a_mapping_error(doc: dict[str, Any], words: str) -> None:
    with pytest.raises(MappingError) as err:
        bag_map_from_json(doc)
    assert words in str(err.value)


def test_a_path_the_message_lacks_is_a_mapping_error_naming_what_is_there(tmp_path: Path) -> None:
    path = _bag(tmp_path, "mcap", n=2)
    wrong = _map(
        fields={"id": {"value": "uav"}, "xyz": ["point.x", "pont.y", "point.z"], "sigma": 1.0}
    )
    with pytest.raises(MappingError, match=r"no field 'pont'.*'point'"):
        import_rosbag(path, bag_map_from_json(wrong), tmp_path / "out")
    absent = {
        "topics": {"/nothing": {"record": "fix", "fields": wrong["topics"]["/gps"]["fields"]}}
    }
    with pytest.raises(MappingError, match="none of the map's topics"):
        import_rosbag(path, bag_map_from_json(absent), tmp_path / "out2")


def test_not_a_bag_is_a_log_format_error(tmp_path: Path) -> None:
    fake = tmp_path / "x.bag"
    fake.write_bytes(b"not a bag at all")
    with pytest.raises(LogFormatError, match="not a readable ROS bag"):
        import_rosbag(fake, bag_map_from_json(MAP), tmp_path / "out")
    with pytest.raises(LogFormatError, match="no such bag"):
        import_rosbag(tmp_path / "missing.mcap", bag_map_from_json(MAP), tmp_path / "out")


def test_a_users_file_in_the_output_folder_is_never_overwritten(tmp_path: Path) -> None:
    path = _bag(tmp_path, "ros1", n=2)
    out = tmp_path / "out"
    out.mkdir()
    (out / "log.jsonl.gz").write_bytes(b"the user's own")
    with pytest.raises(UnsafeOutputError):
        import_rosbag(path, bag_map_from_json(MAP), out)
    assert (out / "log.jsonl.gz").read_bytes() == b"the user's own"
    again = tmp_path / "again"
    first = import_rosbag(path, bag_map_from_json(MAP), again)
    data = first.log_path.read_bytes()
    import_rosbag(path, bag_map_from_json(MAP), again)  # fgloc's own: replaced, same bytes
    assert first.log_path.read_bytes() == data


def test_describe_lists_each_topic_with_its_field_paths(tmp_path: Path) -> None:
    text = describe_bag(_bag(tmp_path, "ros1", n=2))
    assert "/uwb/ranges  fgloc_test/msg/UwbRanges  2 messages" in text
    assert "ranges: a list of 2" in text and "ranges[0].distance = 5.0" in text
    assert "pose.orientation.w" in text and "header.stamp = 1000.0" in text


def test_euler_angles_follow_the_log_formats_zyx_convention() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)

    class Q:
        def __init__(self, xyzw: Iterable[float]) -> None:
            self.x, self.y, self.z, self.w = xyzw

    for _ in range(20):
        rot = Rotation.from_euler("ZYX", rng.uniform([-3, -1.5, -3], [3, 1.5, 3]))
        yaw, pitch, roll = rot.as_euler("ZYX")
        q = Q(rot.as_quat())
        got = [euler_angle(q, axis, "q") for axis in (0, 1, 2)]
        np.testing.assert_allclose(got, [roll, pitch, yaw], atol=1e-9)


SIM_TYPES = {
    "fgloc_test/msg/Uwb": "std_msgs/Header header\nstring a\nstring b\nfloat64 range\n"
    "float64 sigma\nfloat32 rx_dbm\n",
    "fgloc_test/msg/Anchor": "string id\nfloat64[3] xyz\nfloat64 sigma\n",
    "fgloc_test/msg/Height": "std_msgs/Header header\nfloat64 z\nfloat64 sigma\n",
}
SIM_MAP: dict[str, Any] = {
    "topics": {
        "/uwb": {
            "record": "range",
            "fields": {"a": "a", "b": "b", "range": "range", "sigma": "sigma", "rx_dbm": "rx_dbm"},
        },
        "/anchors": {
            "record": "anchor",
            "fields": {"id": "id", "xyz": ["xyz[0]", "xyz[1]", "xyz[2]"], "sigma": "sigma"},
        },
        "/gps": {
            "record": "fix",
            "fields": {
                "id": "header.frame_id",
                "xyz": ["point.x", "point.y", "point.z"],
                "sigma": 2.5,
            },
        },
        "/height": {
            "record": "altitude",
            "fields": {"id": "header.frame_id", "z": "z", "sigma": "sigma"},
        },
    }
}


def test_a_simulated_testbed_log_through_a_bag_is_the_same_log(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The testbed's log written as a ROS 2 bag of custom and standard messages (anchors
    published once, on a topic, after the first ranges), imported on the command line: the
    same records."""
    from rosbags.typesys import get_types_from_msg

    from fgloc.core.records import Altitude
    from tests.helpers import run_main, simulated_testbed

    sim = simulated_testbed(seed=1, duration_s=8.0)
    bag = Bag(tmp_path / "testbed", "mcap")
    for name, text in SIM_TYPES.items():
        bag.store.register(get_types_from_msg(text, name))
    for r in sim.records:
        if isinstance(r, Anchor):
            msg = bag.msg("fgloc_test/msg/Anchor", id=r.id, xyz=np.array(r.xyz), sigma=r.sigma)
            bag.add("/anchors", "fgloc_test/msg/Anchor", 0.5, msg)
        elif isinstance(r, Range):
            header = bag.header(r.t)
            rx = np.float32(r.rx_dbm)
            msg = bag.msg(
                "fgloc_test/msg/Uwb",
                header=header,
                a=r.a,
                b=r.b,
                range=r.range,
                sigma=r.sigma,
                rx_dbm=rx,
            )
            bag.add("/uwb", "fgloc_test/msg/Uwb", r.t + 0.002, msg)
        elif isinstance(r, Fix):
            header = bag.header(r.t)
            header.frame_id = r.id
            point = bag.msg("geometry_msgs/msg/Point", x=r.xyz[0], y=r.xyz[1], z=r.xyz[2])
            msg = bag.msg("geometry_msgs/msg/PointStamped", header=header, point=point)
            bag.add("/gps", "geometry_msgs/msg/PointStamped", r.t + 0.002, msg)
        elif isinstance(r, Altitude):
            header = bag.header(r.t)
            header.frame_id = r.id
            msg = bag.msg("fgloc_test/msg/Height", header=header, z=r.z, sigma=r.sigma)
            bag.add("/height", "fgloc_test/msg/Height", r.t + 0.002, msg)
    path = bag.write()
    map_path = tmp_path / "map.yaml"
    import yaml

    map_path.write_text(yaml.safe_dump(SIM_MAP))
    out = tmp_path / "out"
    code = run_main(
        ["import", "rosbag", str(path), "--map", str(map_path), "--out", str(out)], monkeypatch
    )
    assert code == 0
    said = capsys.readouterr().out
    assert "963 range" in said and "4 anchor" in said and "/uwb: 963 messages" in said
    records, report = read_log(out / "log.jsonl.gz")
    assert report.bad == 0

    def key(r: Any) -> tuple[Any, ...]:
        return (getattr(r, "t", -1.0), type(r).__name__, repr(r))

    def rounded(r: Any) -> Any:  # a ROS time holds nanoseconds; rx_dbm went through a float32
        if hasattr(r, "t"):
            r = dataclasses.replace(r, t=round(r.t, 9))
        return dataclasses.replace(r, rx_dbm=round(r.rx_dbm, 3)) if isinstance(r, Range) else r

    assert sorted(map(rounded, records), key=key) == sorted(map(rounded, sim.records), key=key)
    assert not (out / "truth.jsonl.gz").exists()
    code = run_main(["import", "rosbag", str(path), "--list"], monkeypatch)
    assert code == 0 and "/uwb  fgloc_test/msg/Uwb  963 messages" in capsys.readouterr().out


def test_message_types_the_bag_lacks_come_from_the_map(tmp_path: Path) -> None:
    from fgloc.io.rosmap import read_bag_map

    (tmp_path / "Range.msg").write_text(UWB_RANGE)
    doc = {"types": {"fgloc_test/msg/UwbRange": "Range.msg"}} | MAP
    (tmp_path / "map.json").write_text(json.dumps(doc))
    assert read_bag_map(tmp_path / "map.json").types["fgloc_test/msg/UwbRange"] == UWB_RANGE
    (tmp_path / "bad.json").write_text(json.dumps(doc | {"types": {"x/msg/Y": "Nope.msg"}}))
    with pytest.raises(MappingError, match="cannot read"):
        read_bag_map(tmp_path / "bad.json")
    path = _bag(tmp_path, "ros1", n=1)
    with pytest.raises(MappingError, match=r"not a \.msg definition"):
        describe_bag(path, {"x/msg/Y": "float64 ][ nonsense"})


# -- a helper's hostile probe, kept fixed --------------------------------------------------------


def test_a_failed_import_leaves_no_log_that_looks_whole_and_a_map_error_touches_nothing(
    tmp_path: Path,
) -> None:
    bad = Bag(tmp_path / "bad", "mcap")
    _fill(bad, n=4)
    items = [bad.msg("fgloc_test/msg/UwbRange", distance=-1.0, peer="beacon1")]
    msg = bad.msg("fgloc_test/msg/UwbRanges", header=bad.header(1000.5), tag="7", ranges=items)
    bad.add("/uwb/ranges", "fgloc_test/msg/UwbRanges", 1000.5, msg)
    path = bad.write()
    out = tmp_path / "out"
    with pytest.raises(LogFormatError):
        import_rosbag(path, bag_map_from_json(MAP), out, strict=True)
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == []
    good = import_rosbag(path, bag_map_from_json(MAP), out)
    data = good.log_path.read_bytes()
    wrong = json.loads(json.dumps(MAP))
    wrong["topics"]["/mocap"]["fields"]["xyz"][2] = "pose.position.q"
    with pytest.raises(MappingError, match="no field 'q'"):
        import_rosbag(path, bag_map_from_json(wrong), out)
    assert good.log_path.read_bytes() == data  # checked before anything was replaced


def test_a_signal_stops_the_import(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C lands wherever it lands: in a record's checks, say; it is never counted as a
    bad message and the import stops, leaving no partial log."""
    import fgloc.io.rosbag as rosbag
    from fgloc.core.errors import Interrupted

    path = _bag(tmp_path, "ros1", n=5)
    calls = {"n": 0}
    real = rosbag.parse_record

    def interrupted_once(obj: Any, limits: Any = None) -> Any:
        calls["n"] += 1
        if calls["n"] == 30:
            raise Interrupted("interrupted (Ctrl-C)")
        return real(obj, limits) if limits is not None else real(obj)

    monkeypatch.setattr(rosbag, "parse_record", interrupted_once)
    with pytest.raises(Interrupted):
        import_rosbag(path, bag_map_from_json(MAP), tmp_path / "out")
    assert not (tmp_path / "out" / "log.jsonl.gz").exists()
    assert not list((tmp_path / "out").glob("*.part"))


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_a_damaged_bag_is_one_typed_error_or_counted_messages(tmp_path: Path, fmt: str) -> None:
    path = _bag(tmp_path, fmt, n=200)
    rng = np.random.default_rng(5)
    for seed in range(6):
        damaged = tmp_path / f"damaged{seed}{path.suffix}"
        data = bytearray(
            path.read_bytes() if path.is_file() else next(path.glob("*.mcap")).read_bytes()
        )
        at = int(len(data) * rng.uniform(0.2, 0.8))
        data[at : at + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        damaged.write_bytes(bytes(data))
        try:
            result = import_rosbag(damaged, bag_map_from_json(MAP), tmp_path / f"o{seed}")
        except (LogFormatError, MappingError):
            assert not (tmp_path / f"o{seed}" / "log.jsonl.gz").exists()
        else:
            assert result.log_path.exists()


def test_odd_maps_are_mapping_errors() -> None:
    fields = {"id": {"value": "uav"}, "xyz": [1.0, 2.0, 3.0], "sigma": 1.0}
    for doc in (
        {"topics": {"/gps": {"record": ["fix"], "fields": fields}}},
        {"topics": {"/gps": {"record": "fix", "fields": fields, 2: 1}}},
        {"topics": {"/gps": {"record": "fix", "fields": {**fields, 3: "x"}}}},
        {"topics": {"/gps": {"record": "fix", "fields": fields, "extra": {"": 1}}}},
        {"topics": {"/gps": {"record": "fix", "fields": fields}}, "anchors": {"a": [1, "x", 2]}},
        {
            "topics": {
                "/a": {"record": "anchor", "fields": {"id": "i", "xyz": [1, 2, 3]}, "time": "bag"}
            }
        },
    ):
        with pytest.raises(MappingError):
            bag_map_from_json(doc)
    ns = {
        "topics": {
            "/gps": {"record": "fix", "fields": fields, "time": {"path": "t", "scale": "1e-9"}}
        }
    }
    assert bag_map_from_json(ns).topics["/gps"].time.scale == 1e-9  # type: ignore[union-attr]


def test_ids_by_hex_bytes_and_unused_ones_are_said(tmp_path: Path) -> None:
    from rosbags.typesys import get_types_from_msg

    bag = Bag(tmp_path / "ids", "sqlite3")
    text = "std_msgs/Header header\nuint16 peer\nuint8[4] tag\nfloat64 distance\n"
    bag.store.register(get_types_from_msg(text, "fgloc_test/msg/Coded"))
    for k in range(5):
        tag = np.frombuffer(b"uav\0", dtype=np.uint8)
        msg = bag.msg(
            "fgloc_test/msg/Coded", header=bag.header(10.0 + k), peer=7000, tag=tag, distance=5.0
        )
        bag.add("/coded", "fgloc_test/msg/Coded", 10.0 + k, msg)
    doc = {
        "ids": {"0x1B58": "beacon1", "0x99": "nobody"},
        "anchors": {"beacon1": [0.0, 0.0, 0.0]},
        "topics": {
            "/coded": {"record": "range", "fields": {"a": "tag", "b": "peer", "range": "distance"}}
        },
    }
    result = import_rosbag(bag.write(), bag_map_from_json(doc), tmp_path / "out")
    ranges = [r for r in _lines(result.log_path) if r["type"] == "range"]
    assert [(r["a"], r["b"]) for r in ranges] == [("uav", "beacon1")] * 5
    assert result.unused_ids == ["nobody"] and "never matched: nobody" in result.summary()


def test_one_stamp_off_its_clock_is_skipped_not_a_reason_to_drop_the_rest(tmp_path: Path) -> None:
    bag = Bag(tmp_path / "jump", "ros1")
    for k in range(100):
        t = 1000.0 + 0.1 * k
        stamp = t + (100.0 if k == 50 else 0.0)
        point = bag.msg("geometry_msgs/msg/Point", x=1.0, y=2.0, z=3.0)
        msg = bag.msg("geometry_msgs/msg/PointStamped", header=bag.header(stamp), point=point)
        bag.add("/gps", "geometry_msgs/msg/PointStamped", t, msg)
    result = import_rosbag(bag.write(), bag_map_from_json(_map()), tmp_path / "out")
    assert result.written["fix"] == 99 and result.report.bad == 1
    assert "off its topic's clock" in result.report.first_bad[0].reason


def test_out_inside_a_ros2_bag_folder_is_refused(tmp_path: Path) -> None:
    path = _bag(tmp_path, "sqlite3", n=2)
    for out in (path, path / "inside"):
        with pytest.raises(UnsafeOutputError):
            import_rosbag(path, bag_map_from_json(MAP), out)
    assert sorted(p.name for p in path.iterdir()) == sorted(
        p.name for p in path.iterdir() if not p.name.startswith((".fgloc", "log."))
    )


def test_a_type_the_bag_does_not_define_points_at_the_maps_types() -> None:
    """A ROS 2 bag of rosbag2 before Iron holds no definitions: a custom type is then
    unknown, for every message of its topic; said once, before anything is written."""
    from types import SimpleNamespace

    from fgloc.io.rosbag import _check_map

    reader = SimpleNamespace(typestore=SimpleNamespace(fielddefs={}))
    conn = SimpleNamespace(topic="/uwb/ranges", msgtype="fgloc_test/msg/UwbRanges")
    with pytest.raises(MappingError, match="under the map's 'types'"):
        _check_map(Path("b"), reader, [conn], bag_map_from_json(MAP))
