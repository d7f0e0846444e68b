"""Virtual anchors (Locate3D §3.2): the `camera_track` record, registration of unlabelled
camera tracks to nodes by trajectory correlation, the fixes it yields, and the CLI."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgloc.cli.main import app
from fgloc.core.errors import ConfigError, LogFormatError
from fgloc.core.records import CameraTrack, Estimate
from fgloc.io.logformat import (
    ReadReport,
    iter_records,
    parse_record,
    read_log,
    record_to_json,
    write_records,
)
from fgloc.sim.camera import (
    CameraScenario,
    companion_walk,
    gauss_markov,
    random_waypoint_walk,
    simulate_camera,
)
from fgloc.systems.locate3d.virtual import (
    RegistrationParams,
    fit_pair,
    node_trajectories,
    register_tracks,
    virtual_anchor_fixes,
)

# ---------------------------------------------------------------------------------------------
# the record


def test_camera_track_round_trips_in_memory() -> None:
    records = [
        CameraTrack(1.0, "cam1", "17", (4.2, 3.1, 1.7), 0.08),
        CameraTrack(1.1, "cam2", "3", (4.3, 3.0, 1.7), None, {"person": "p1"}),
    ]
    stream = io.StringIO()
    write_records(stream, records)
    back = list(iter_records(stream.getvalue().splitlines(), ReadReport()))
    assert back == records
    assert [r.extra for r in back] == [{}, {"person": "p1"}]
    assert record_to_json(records[0])["type"] == "camera_track"


BAD_CAMERA_TRACKS = [
    ('{"type": "camera_track", "t": 1, "camera": "c", "xyz": [1, 2, 3]}', "missing field 'track'"),
    ('{"type": "camera_track", "t": 1, "camera": "", "track": "1", "xyz": [1, 2, 3]}',
     "non-empty string"),
    ('{"type": "camera_track", "t": 1, "camera": "c", "track": 4, "xyz": [1, 2, 3]}',
     "non-empty string"),
    ('{"type": "camera_track", "t": 1, "camera": "c", "track": "1", "xyz": [1, 2]}',
     "3 numbers"),
    ('{"type": "camera_track", "t": 1, "camera": "c", "track": "1", "xyz": [1, 2, 3], '
     '"sigma": 0}', "> 0"),
]  # fmt: skip


@pytest.mark.parametrize("line,reason", BAD_CAMERA_TRACKS)
def test_a_bad_camera_track_is_skipped_with_its_line_number(line: str, reason: str) -> None:
    good = '{"type": "camera_track", "t": 1, "camera": "c", "track": "1", "xyz": [1, 2, 3]}'
    report = ReadReport()
    records = list(iter_records([good, line, good], report))
    assert len(records) == 2
    assert report.bad == 1 and report.first_bad[0].line_no == 2
    assert reason in report.first_bad[0].reason
    with pytest.raises(LogFormatError) as err:
        list(iter_records([good, line], ReadReport(), strict=True))
    assert err.value.line_no == 2 and reason in err.value.reason


def test_a_camera_track_names_no_node() -> None:
    record = parse_record(
        {"type": "camera_track", "t": 2.0, "camera": "c", "track": "9", "xyz": [0, 0, 1.7]}
    )
    assert isinstance(record, CameraTrack) and record.sigma is None
    assert not hasattr(record, "id")


# ---------------------------------------------------------------------------------------------
# registration

RATE_HZ = 10.0
T_S = np.arange(0.0, 60.0, 1.0 / RATE_HZ)
REGION = (0.0, 0.0, 20.0, 15.0)
NODE_SIGMA_M = 0.3
PARAMS = RegistrationParams(node_sigma_m=NODE_SIGMA_M)


def _walk(seed: int) -> np.ndarray:
    return random_waypoint_walk(np.random.default_rng(seed), REGION, T_S)


def _track(xy: np.ndarray, track: str, seed: int = 0, camera: str = "cam1") -> list[CameraTrack]:
    noisy = xy + np.random.default_rng(seed).normal(0, 0.05, xy.shape)
    return [
        CameraTrack(float(t), camera, track, (float(p[0]), float(p[1]), 1.7), 0.05)
        for t, p in zip(T_S, noisy, strict=True)
    ]


def _node(
    xy: np.ndarray, seed: int, yaw: float = 0.0, offset: tuple[float, float] = (0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """A UWB estimate of a walk at 4 Hz (correlated 0.3 m error), in a frame at `yaw`."""
    t_node = T_S[:: int(RATE_HZ / 4)]
    err = gauss_markov(np.random.default_rng(seed), len(t_node), 0.25, 1.5)[:, :2]
    world = xy[:: int(RATE_HZ / 4)] + NODE_SIGMA_M * err
    c, s = np.cos(yaw), np.sin(yaw)
    local = world @ np.array([[c, -s], [s, c]]).T + np.asarray(offset)
    return t_node, np.column_stack([local, np.full(len(t_node), 1.7)])


def test_fit_pair_recovers_the_frame_and_its_chi_square_is_about_its_dof() -> None:
    world = _walk(1)[::10]
    yaw, offset = 1.1, np.array([30.0, -12.0])
    c, s = np.cos(yaw), np.sin(yaw)
    local = world @ np.array([[c, -s], [s, c]]).T + offset
    exact = fit_pair(world, local, 0.3)
    assert exact.yaw_rad == pytest.approx(yaw) and exact.offset_m == pytest.approx(offset)
    noisy = fit_pair(world, local + np.random.default_rng(2).normal(0, 0.3, local.shape), 0.3)
    assert noisy.chi2 == pytest.approx(noisy.dof, rel=0.3) and noisy.score > 0.9


def test_a_simulated_run_registers_the_right_pairs_and_no_false_one() -> None:
    sim = simulate_camera(CameraScenario(seed=2, duration_s=90.0, local_frame=True))
    registrations = register_tracks(sim.tracks, sim.nodes, PARAMS)
    person_of_node = {node: person for person, node in sim.node_of.items()}
    truths = [sim.person_of[(r.camera, r.track)] == person_of_node[r.node] for r in registrations]
    assert len(truths) >= 3 and all(truths)
    assert all(sim.person_of[(r.camera, r.track)] in sim.node_of for r in registrations)


def test_a_person_without_a_node_is_never_registered() -> None:
    stranger, carrier = _walk(3), _walk(4)  # the carrier is out of the camera's view
    assert register_tracks(_track(stranger, "1"), {"n1": _node(carrier, 5)}, PARAMS) == []


def test_a_node_in_a_rotated_and_shifted_local_frame_still_registers() -> None:
    walk = _walk(6)
    node = _node(walk, 7, yaw=2.5, offset=(40.0, -25.0))
    tracks = _track(walk, "1") + _track(_walk(8), "2", seed=1)
    [reg] = register_tracks(tracks, {"n1": node, "n2": _node(_walk(9), 10)}, PARAMS)
    assert (reg.track, reg.node) == ("1", "n1")
    assert abs(np.angle(np.exp(1j * (reg.local_yaw_rad - 2.5)))) < np.deg2rad(3.0)
    assert reg.p_value >= PARAMS.alpha and reg.rival_p < PARAMS.beta and reg.score > 0.8


def test_two_people_walking_side_by_side_in_lockstep_are_not_registered() -> None:
    leader = _walk(11)
    node = {"n1": _node(leader, 12)}
    alone = register_tracks(_track(leader, "1"), node, PARAMS)
    assert [r.track for r in alone] == ["1"]  # the leader alone registers
    beside = leader + [0.0, 0.7]  # the same motion 0.7 m to the north: no test can tell
    both = _track(leader, "1") + _track(beside, "2", seed=1)
    assert register_tracks(both, node, PARAMS) == []
    at_left = companion_walk(leader, T_S, 0.6)  # to the left: their turns may tell
    turning = register_tracks(_track(leader, "1") + _track(at_left, "2", seed=1), node, PARAMS)
    assert [r.track for r in turning] in ([], ["1"])


def test_people_standing_still_are_not_registered() -> None:
    here = np.tile([5.0, 5.0], (len(T_S), 1))
    there = np.tile([15.0, 9.0], (len(T_S), 1))  # the node's person, out of view
    assert register_tracks(_track(here, "1"), {"n1": _node(there, 13)}, PARAMS) == []


def test_a_registered_track_gives_fixes_of_its_node_with_the_camera_sigma() -> None:
    walk = _walk(14)
    tracks = _track(walk, "1")
    registrations = register_tracks(tracks, {"n1": _node(walk, 15)}, PARAMS)
    fixes = virtual_anchor_fixes(tracks, registrations, period_s=1.0)
    assert len(fixes) == 60 and {f.id for f in fixes} == {"n1"}
    assert {f.sigma for f in fixes} == {0.05} and fixes[0].extra["track"] == "1"
    truth = walk[np.searchsorted(T_S, [f.t for f in fixes])]
    error = np.linalg.norm(np.array([f.xyz[:2] for f in fixes]) - truth, axis=1)
    assert float(np.max(error)) < 0.25


# ---------------------------------------------------------------------------------------------
# the command line


def test_simulate_camera_writes_a_log_the_reader_takes_and_node_trajectories(
    tmp_path: Path,
) -> None:
    result = CliRunner().invoke(
        app, ["simulate", "camera", "--out", str(tmp_path), "--duration", "20", "--local-frame"]
    )
    assert result.exit_code == 0, result.output
    records, report = read_log(tmp_path / "log.jsonl", strict=True)
    assert records and all(isinstance(r, CameraTrack) for r in records) and report.bad == 0
    estimates = read_log(tmp_path / "nodes.jsonl", strict=True)[0]
    nodes = node_trajectories(e for e in estimates if isinstance(e, Estimate))
    assert len(nodes) == 6 and all(len(t) == 80 for t, _ in nodes.values())


def test_bench_virtual_prints_its_table() -> None:
    result = CliRunner().invoke(
        app,
        [
            "bench",
            "virtual",
            *("--seeds", "1", "--duration", "45", "--people", "6", "--nodes", "3"),
            *("--curve", ""),  # the curve over the medium network: tests/test_virtual_network.py
        ],
    )
    assert result.exit_code == 0, result.output
    assert "Locate3D medium network" not in result.output
    assert "FALSE" in result.output and "seeds 1 (parameters chosen on seeds 1-3)" in result.output
    rows = [line for line in result.output.splitlines() if line.endswith("%") and " all " in line]
    assert len(rows) == 8 and all(line.split()[-6] == "0" for line in rows)  # no false


def test_a_bad_curve_is_one_clear_error() -> None:
    result = CliRunner().invoke(app, ["bench", "virtual", "--curve", "0,-5", "--seeds", "1"])
    assert isinstance(result.exception, ConfigError) and "--curve" in str(result.exception)


def test_a_bad_camera_count_is_one_clear_error() -> None:
    result = CliRunner().invoke(app, ["bench", "virtual", "--cameras", "3", "--seeds", "1"])
    assert isinstance(result.exception, ConfigError) and "1 or 2" in str(result.exception)
