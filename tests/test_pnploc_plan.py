"""Anchor deployment guidance (PnPLoc §II-D): T1-T3, the maps, the heat map PNG, the floor
plan format and `fgloc plan anchors`."""

from __future__ import annotations

import io
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import typer
from PIL import Image
from typer.testing import CliRunner

from fgloc.cli.plan import plan_app
from fgloc.core.errors import ConfigError, LogFormatError, NoAnchorsError
from fgloc.core.records import Anchor, Range
from fgloc.io.logformat import read_log, write_log
from fgloc.systems.pnploc.floorplan import (
    floor_plan_from_json,
    predicted_rx_dbm,
    read_floor_plan_json,
    wall_loss_db,
    write_floor_plan_json,
)
from fgloc.systems.pnploc.plan import (
    MIN_MOVE_M,
    Thresholds,
    advise_at,
    advise_measured,
    apex_distance_m,
    bisector_offset_m,
    deployed_anchors,
    gabriel_pairs,
    measured_at,
    network_edges,
    third_strongest_dbm,
)
from fgloc.systems.pnploc.plan_map import plan_map
from fgloc.viz.plan_image import ANCHOR, plan_heatmap_rgb
from fgloc.viz.png import PNG_SIGNATURE, colormap, encode_png, write_png
from fgloc.world.radio import RadioModel, Wall
from fgloc.world.spaces import SPACES, Space

SIDE_M = 10.0
# an equilateral triangle of side 10 m, anchors at one height, on an open 60 m x 50 m floor
TRIANGLE = {
    "A1": (20.0, 10.0, 2.2),
    "A2": (30.0, 10.0, 2.2),
    "A3": (25.0, 10.0 + SIDE_M * math.sqrt(3) / 2, 2.2),
}
OPEN = Space("open", ((0.0, 0.0, 60.0, 50.0),), (), dict(TRIANGLE), (), ())
APEX_BELOW = (25.0, 10.0 - SIDE_M * math.sqrt(3) / 2, 2.2)  # closes A1-A2's other triangle
LOOSE = Thresholds(t1_m=1.0, t2_m=8.0, t3_dbm=-70.0)


class _ZeroNoise:
    def normal(self, mean: float, sigma: float) -> float:
        return mean


def _pixel(png: bytes, row: int, col: int) -> tuple[int, ...]:
    """Decode a PNG (with Pillow) and read one pixel."""
    return tuple(int(v) for v in _decoded(png)[row, col])


def _decoded(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as image:
        assert image.format == "PNG" and image.mode == "RGB"
        return np.asarray(image)


def test_the_bisector_offset_from_ranges_is_the_signed_distance_from_the_plane() -> None:
    rng = np.random.default_rng(4)
    for _ in range(50):
        a, b, p = rng.uniform(-20, 20, (3, 3))
        ab = float(np.linalg.norm(b - a))
        u = (b - a) / ab
        signed = float((p - (a + b) / 2) @ u)
        r_a, r_b = float(np.linalg.norm(p - a)), float(np.linalg.norm(p - b))
        assert float(bisector_offset_m(r_a, r_b, ab)) == pytest.approx(signed, abs=1e-9)
        # distance from the apex circle: its nearest point is on the plane, s√3/2 off the axis
        rho = float(np.linalg.norm((p - a) - ((p - a) @ u) * u))
        expect = math.hypot(signed, rho - ab * math.sqrt(3) / 2)
        assert float(apex_distance_m(r_a, r_b, ab)) == pytest.approx(expect, abs=1e-6)


def test_wall_loss_and_power_match_the_radio_model() -> None:
    space = SPACES["building-k"]()
    rng = np.random.default_rng(1)
    spots = np.column_stack([rng.uniform(0, 60, 40), rng.uniform(0, 37, 40), np.full(40, 1.2)])
    anchor = np.array(space.anchors["A7"])
    radio = RadioModel()
    loss = wall_loss_db(spots, anchor, space.walls)
    rx = predicted_rx_dbm(spots, anchor, space.walls)
    for k, p in enumerate(spots):
        walls = radio.crossings(p, anchor, space.walls)
        assert loss[k] == pytest.approx(sum(w.loss_db for w in walls))
        d = float(np.linalg.norm(p - anchor))
        assert rx[k] == pytest.approx(radio.rx_dbm(d, walls, _ZeroNoise()))  # type: ignore[arg-type]
    assert loss.max() > 0


def test_the_equilateral_apex_is_feasible_and_a_spot_at_an_anchor_is_not() -> None:
    good = advise_at(APEX_BELOW, TRIANGLE, LOOSE)
    assert good.feasible and good.pair == ("A1", "A2") and good.move is None
    assert good.t1.value == pytest.approx(0.0, abs=1e-9)
    assert good.t2.value == pytest.approx(SIDE_M)
    assert good.apex_m == pytest.approx(0.0, abs=1e-9)
    at_anchor = advise_at(TRIANGLE["A2"], TRIANGLE, LOOSE)
    assert not at_anchor.feasible and not at_anchor.t2.passed and at_anchor.nearest == "A2"


def test_t2_and_t3_pass_and_fail_where_built_to() -> None:
    near = (25.0, 10.0 - 6.0, 2.2)  # on A1-A2's bisector, 7.8 m from both
    far = (25.0, 10.0 - 9.0, 2.2)  # 10.3 m from both
    assert not advise_at(near, TRIANGLE, LOOSE).t2.passed
    assert advise_at(far, TRIANGLE, LOOSE).t2.passed
    # A3 is 17.3 m from the apex below: -64.8 dBm in the open, -84.8 dBm behind a 20 dB wall
    assert advise_at(APEX_BELOW, TRIANGLE, LOOSE).t3.value == pytest.approx(
        -40 - 20 * math.log10(SIDE_M * math.sqrt(3)), abs=1e-9
    )
    wall = (Wall(0.0, 12.0, 60.0, 12.0, 0.1, 20.0),)  # between A3 and the apex below
    blocked = advise_at(APEX_BELOW, TRIANGLE, LOOSE, wall)
    assert blocked.t1.passed and blocked.t2.passed and not blocked.t3.passed
    assert blocked.heard == ("A1", "A2")


def test_network_edges_are_triangle_sides_not_diagonals() -> None:
    square = {"a": (0.0, 0.0, 2.0), "b": (10.0, 0.0, 2.5), "c": (10.0, 10.0, 2.0)}
    square["d"] = (0.0, 10.0, 1.8)
    assert gabriel_pairs(square) == [("a", "b"), ("a", "d"), ("b", "c"), ("c", "d")]
    assert len(gabriel_pairs(TRIANGLE)) == 3
    # building K's A2, A13, A10: the long A2-A10 passes A13, which sees it at 159 degrees
    k = SPACES["building-k"]().anchors
    sub = {n: k[n] for n in ("A2", "A13", "A10")}
    assert gabriel_pairs(sub) == [("A10", "A13"), ("A13", "A2")]
    behind = (Wall(22.0, 0.0, 22.0, 40.0, 0.25, 30.0),)  # cuts A1 off from A2 and A3
    assert network_edges(TRIANGLE, behind, -68.0) == [("A2", "A3")]


def test_third_strongest_counts_three_and_bootstraps_with_two() -> None:
    assert third_strongest_dbm([-60, -70, -65, -90], 4) == -70
    assert third_strongest_dbm([-60, -70], 5) == -math.inf
    assert third_strongest_dbm([-60, -70], 2) == -70


def test_advice_from_noise_free_ranges_equals_advice_from_the_position(tmp_path: Path) -> None:
    space = SPACES["building-k"]()
    the_map = plan_map(space, space.anchors, Thresholds(), cell_m=1.0)
    spot = (26.0, 4.0, 2.2)
    from_position = advise_at(
        spot, space.anchors, Thresholds(), space.walls, the_map.nearest_feasible
    )
    p = np.array(spot)
    records = [Anchor(k, v) for k, v in space.anchors.items()]
    for t in (0.0, 0.1):
        for k, v in space.anchors.items():
            rx = float(predicted_rx_dbm(p, np.array(v), space.walls)[0])
            rng = float(np.linalg.norm(p - np.array(v)))
            records.append(Range(t, "tech", k, rng, 0.05, rx))
    log = tmp_path / "tech.jsonl"
    write_log(log, records)
    read, _ = read_log(log)
    anchors = deployed_anchors(read)
    ranges, power = measured_at(read, "tech", anchors)
    measured = advise_measured(
        ranges, power, anchors, Thresholds(), space.walls, the_map.nearest_feasible, z_m=2.2
    )
    for got, want in zip(
        (measured.t1, measured.t2, measured.t3),
        (from_position.t1, from_position.t2, from_position.t3),
        strict=True,
    ):
        assert got.value == pytest.approx(want.value, abs=1e-6)
        assert got.passed == want.passed
    assert (measured.pair, measured.nearest, measured.heard) == (
        from_position.pair,
        from_position.nearest,
        from_position.heard,
    )
    assert measured.world_p == pytest.approx(spot, abs=1e-6)
    assert measured.move is not None and from_position.move is not None
    assert measured.move.world_p_to == pytest.approx(from_position.move.world_p_to)


def test_a_spot_found_wanting_is_told_a_real_move_or_that_no_better_place_was_found(
    tmp_path: Path,
) -> None:
    """It said "not a good place" and then "move 0.0 m": the technician's power fell short
    where the plan predicted a pass, and the nearest feasible cell was the spot's own."""
    plan, log = tmp_path / "open.json", tmp_path / "tech.jsonl"
    write_floor_plan_json(plan, OPEN)
    spot = np.array([24.5, 1.5, 2.2])  # a 1 m cell's centre, by the apex below A1-A2
    dist = {k: float(np.linalg.norm(spot - v)) for k, v in TRIANGLE.items()}
    write_log(log, [Range(0.0, "T", k, r, None, -80.0) for k, r in dist.items()])
    args = ["plan", "anchors", "--plan", str(plan), "--measured", str(log), "--tech", "T"]
    result = CliRunner().invoke(_cli(), [*args, "--t1", "1", "--cell-m", "1"])
    assert result.exit_code == 0, result.output
    assert "not a good place" in result.output and "  move " not in result.output
    said = "no better place found: no spot of the floor plan passes once its power is shifted"
    assert said in result.output and "against the plan's prediction; relax" in result.output
    # without a map the move is to the apex of A1-A2: here, so no move either
    at_apex = np.array(APEX_BELOW)
    r = {k: float(np.linalg.norm(at_apex - v)) for k, v in TRIANGLE.items()}
    advice = advise_measured(r, dict.fromkeys(TRIANGLE, -80.0), TRIANGLE, LOOSE, z_m=2.2)
    assert not advice.feasible and advice.move is None
    assert advice.no_move.startswith("no better place found: the equilateral apex of A1-A2 is")


def test_a_move_from_measured_power_carries_its_shortfall_to_the_map() -> None:
    space = SPACES["building-k"]()
    the_map = plan_map(space, space.anchors, Thresholds(), cell_m=1.0)
    p = np.array([10.0, 10.0, 2.2])
    ranges = {k: float(np.linalg.norm(p - np.array(v))) for k, v in space.anchors.items()}
    rx = {
        k: float(predicted_rx_dbm(p, np.array(v), space.walls)[0]) - 3.0
        for k, v in space.anchors.items()
    }
    args = (ranges, rx, space.anchors, Thresholds(), space.walls, the_map.nearest_feasible, 2.2)
    advice = advise_measured(*args)
    assert advice.t3_offset_db == pytest.approx(-3.0) and advice.move is not None
    to = advice.move.world_p_to
    ix, iy = int(np.argmin(abs(the_map.xs - to[0]))), int(np.argmin(abs(the_map.ys - to[1])))
    assert the_map.t3_dbm[iy, ix] - 3.0 >= Thresholds().t3_dbm  # as measured, not as predicted
    assert advice.move.distance_m >= MIN_MOVE_M


def test_measured_input_errors_are_typed() -> None:
    with pytest.raises(NoAnchorsError):
        deployed_anchors([Range(0.0, "tech", "A1", 3.0)])
    with pytest.raises(ConfigError, match="no 'range' records"):
        measured_at([Range(0.0, "x", "A1", 3.0)], "tech", TRIANGLE)
    with pytest.raises(ConfigError, match="two deployed anchors"):
        advise_at((0.0, 0.0, 2.0), {"A1": (1.0, 1.0, 2.0)}, LOOSE)


def test_the_maps_cells_agree_with_the_advice_at_their_centres() -> None:
    space = SPACES["building-k"]()
    th = Thresholds()
    the_map = plan_map(space, space.anchors, th, cell_m=1.0)
    rng = np.random.default_rng(2)
    for iy, ix in zip(
        rng.integers(0, len(the_map.ys), 30), rng.integers(0, len(the_map.xs), 30), strict=True
    ):
        spot = (float(the_map.xs[ix]), float(the_map.ys[iy]), the_map.candidate_z_m)
        advice = advise_at(spot, space.anchors, th, space.walls)
        assert the_map.t1_m[iy, ix] == pytest.approx(advice.t1.value)
        assert the_map.t2_m[iy, ix] == pytest.approx(advice.t2.value)
        assert the_map.t3_dbm[iy, ix] == pytest.approx(advice.t3.value)
        assert the_map.feasible[iy, ix] == advice.feasible
    assert the_map.feasible.any() and not the_map.feasible.all()


def test_the_expected_error_is_lower_inside_the_anchors_hull() -> None:
    square = {"S1": (20.0, 15.0, 2.0), "S2": (35.0, 15.0, 2.6), "S3": (35.0, 30.0, 1.8)}
    square["S4"] = (20.0, 30.0, 2.4)
    space = Space("open", ((0.0, 0.0, 60.0, 50.0),), (), square, (), ())
    the_map = plan_map(space, square, Thresholds(t3_dbm=-75.0), cell_m=1.0)
    gx, gy = np.meshgrid(the_map.xs, the_map.ys)
    hull = (gx > 20) & (gx < 35) & (gy > 15) & (gy < 30)
    outside = ~hull & ((gx < 12) | (gx > 43))
    err = the_map.error_m
    assert np.isfinite(err[hull]).all()
    ok_out = outside & np.isfinite(err)
    assert ok_out.sum() > 50
    assert np.median(err[ok_out]) > 3 * np.median(err[hull])
    s = the_map.summary()
    assert 0 < s.median_error_m < s.p90_error_m and 0 < s.covered_share <= 1
    assert the_map.summary(over=the_map.covered) == s


def test_an_anchor_at_a_feasible_spot_lowers_the_error_where_tags_were_covered() -> None:
    space = SPACES["building-k"]()
    six = {k: space.anchors[k] for k in ("A1", "A2", "A12", "A13", "A11", "A10")}
    before = plan_map(space, six, Thresholds(), cell_m=1.0)
    assert 0.2 < before.summary().covered_share < 0.8
    assert before.summary(over=before.inside).median_error_m == math.inf  # over half uncovered
    spot = (29.0, 13.5, 2.2)
    assert advise_at(spot, six, Thresholds(), space.walls).feasible
    after = plan_map(space, {**six, "next": spot}, Thresholds(), cell_m=1.0)
    same = after.summary(over=before.covered)
    assert same.median_error_m < before.summary().median_error_m
    assert same.p90_error_m < before.summary().p90_error_m
    assert same.covered_share > before.summary().covered_share + 0.05


def test_the_move_lands_in_a_feasible_cell_and_the_apex_without_a_plan() -> None:
    the_map = plan_map(OPEN, TRIANGLE, LOOSE, cell_m=0.5)
    assert the_map.feasible.any()
    advice = advise_at((25.0, 5.0, 2.2), TRIANGLE, LOOSE, (), the_map.nearest_feasible)
    assert not advice.feasible and advice.move is not None
    x, y, _ = advice.move.world_p_to
    ix, iy = int(np.argmin(abs(the_map.xs - x))), int(np.argmin(abs(the_map.ys - y)))
    assert the_map.feasible[iy, ix]
    iys, ixs = np.nonzero(the_map.feasible)
    nearest = np.hypot(the_map.xs[ixs] - 25.0, the_map.ys[iys] - 5.0).min()
    assert advice.move.distance_m == pytest.approx(nearest)
    assert advise_at(advice.move.world_p_to, TRIANGLE, LOOSE).feasible
    # the cell at the apex below is feasible: the map and the spot agree
    iy0 = int(np.argmin(abs(the_map.ys - APEX_BELOW[1])))
    assert the_map.feasible[iy0, int(np.argmin(abs(the_map.xs - 25.0)))]
    free = advise_at((25.0, 5.0, 2.2), TRIANGLE, LOOSE)
    assert free.move is not None and free.move.world_p_to == pytest.approx(APEX_BELOW)
    assert free.move.direction == "south"


def test_png_bytes_decode() -> None:
    image = np.zeros((5, 7, 3), np.uint8)
    image[2, 3] = (10, 200, 30)
    png = encode_png(image)
    assert png[:8] == PNG_SIGNATURE and png[12:16] == b"IHDR"
    assert struct.unpack(">IIBB", png[16:26]) == (7, 5, 8, 2)
    assert _pixel(png, 2, 3) == (10, 200, 30) and _pixel(png, 0, 0) == (0, 0, 0)
    assert tuple(colormap(np.array([0.0, 1.0]), 0.0, 1.0)[1]) == (253, 231, 37)
    with pytest.raises(ValueError):
        encode_png(np.zeros((3, 3), np.uint8))


def test_a_png_decodes_to_the_very_pixels_encoded() -> None:
    noise = np.random.default_rng(0).integers(0, 256, (31, 17, 3), dtype=np.uint8)
    assert np.array_equal(_decoded(encode_png(noise)), noise)


def test_the_heat_map_draws_anchors_where_they_are(tmp_path: Path) -> None:
    the_map = plan_map(OPEN, TRIANGLE, LOOSE, cell_m=0.5)
    rgb = plan_heatmap_rgb(OPEN, the_map, TRIANGLE, px_per_m=10.0)
    assert rgb.shape == (500, 600, 3)
    path = tmp_path / "map.png"
    write_png(path, rgb)
    x, y, _ = TRIANGLE["A1"]
    assert _pixel(path.read_bytes(), int(500 - y * 10), int(x * 10)) == ANCHOR


def test_floor_plan_json_round_trips_and_bad_files_raise_the_typed_error(tmp_path: Path) -> None:
    space = SPACES["building-l"]()
    path = tmp_path / "l.json"
    write_floor_plan_json(path, space)
    back = read_floor_plan_json(path)
    assert (back.outline, back.walls, back.anchors) == (space.outline, space.walls, space.anchors)
    good = {"outline": [[0, 0, 10, 5]], "walls": [[0, 0, 10, 0, 0.2, 8]]}
    assert floor_plan_from_json(good).contains(5.0, 2.5)
    bad = [
        {"walls": []},
        {"outline": [], "walls": []},
        {"outline": [[0, 0, 10]], "walls": []},
        {"outline": [[10, 0, 0, 5]], "walls": []},
        {"outline": [[0, 0, 10, 5]], "walls": [[0, 0, 1, 1, 0.1, -2]]},
        {"outline": [[0, 0, 10, 5]], "walls": [], "anchors": {"A": [1, 2]}},
        {"outline": [[0, 0, 10, 5]], "walls": [], "doors": []},
        [1, 2],
    ]
    for k, obj in enumerate(bad):
        f = tmp_path / f"bad{k}.json"
        f.write_text(json.dumps(obj))
        with pytest.raises(ConfigError, match=f"bad{k}.json"):
            read_floor_plan_json(f)
    (tmp_path / "nojson.json").write_text("{outline")
    for f in (tmp_path / "nojson.json", tmp_path / "missing.json"):
        with pytest.raises(ConfigError):
            read_floor_plan_json(f)


def _cli() -> typer.Typer:
    app = typer.Typer()
    app.add_typer(plan_app, name="plan")

    @app.callback()
    def _root() -> None: ...

    return app


def test_the_cli_prints_advice_and_writes_a_png(tmp_path: Path) -> None:
    png = tmp_path / "k.png"
    args = ["plan", "anchors", "--space", "building-k", "--at", "26,4", "--cell-m", "1"]
    rrd = tmp_path / "plan.rrd"
    more = ["--out", str(png), "--rerun", "save", "--rerun-file", str(rrd)]
    result = CliRunner().invoke(_cli(), [*args, *more])
    assert result.exit_code == 0, result.output
    assert rrd.stat().st_size > 10_000
    assert "candidate (26.00, 4.00, 2.20)" in result.output
    assert "T1 off the bisector of" in result.output and "T3 third-strongest" in result.output
    assert "expected tag error" in result.output and "feasible for the next anchor" in result.output
    assert png.read_bytes()[:8] == PNG_SIGNATURE


def test_the_cli_takes_a_plan_file_and_a_measured_log(tmp_path: Path) -> None:
    plan = tmp_path / "open.json"
    write_floor_plan_json(plan, OPEN)
    log = tmp_path / "tech.jsonl"
    p = np.array(APEX_BELOW)
    write_log(
        log,
        [
            Range(0.0, "T", k, float(np.linalg.norm(p - v)), None, -60.0)
            for k, v in TRIANGLE.items()
        ],
    )
    args = ["plan", "anchors", "--plan", str(plan), "--measured", str(log), "--tech", "T"]
    result = CliRunner().invoke(_cli(), [*args, "--t1", "1", "--cell-m", "1", "--what-if"])
    assert result.exit_code == 0, result.output
    assert "a good place for the next anchor" in result.output
    (before, p90_before), (after, p90_after) = (
        (float(line.split("median ")[1].split(" m")[0]), float(line.split("p90 ")[1][:4]))
        for line in result.output.splitlines()
        if "median" in line
    )
    assert "with an anchor at the spot" in result.output
    assert after < before and p90_after < p90_before


@pytest.mark.parametrize(
    "args",
    [
        ["--space", "nowhere"],
        ["--space", "atrium", "--at", "1,x"],
        ["--space", "atrium", "--measured", "log.jsonl"],
        ["--space", "atrium", "--t1", "-1"],
        ["--space", "atrium", "--measured", "missing.jsonl", "--tech", "T"],
        ["--space", "atrium", "--anchors", "missing.jsonl"],
        ["--space", "atrium", "--rerun", "save"],
        [],
    ],
)
def test_bad_cli_input_is_a_typed_error(args: list[str]) -> None:
    result = CliRunner().invoke(_cli(), ["plan", "anchors", *args, "--cell-m", "2"])
    assert isinstance(result.exception, ConfigError | LogFormatError), result.output
