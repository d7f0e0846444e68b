"""The three indoor spaces of PnPLoc's evaluation (§IV-A) as floor plans: outline, walls, the
anchors deployed in them, a walking route and static tag spots.

- `atrium`: Atrium A, an open 24.5 m x 28.3 m hall; anchors on tripods around it.
- `building-l`: Building L, 1208 m² in two wings (48 m x 14 m and 14 m x 38.3 m) of rooms
  either side of a corridor.
- `building-k`: Building K, 2241 m² (60 m x 37.35 m): 30 rooms around an open area, with
  corridors between; the tag's route goes into rooms, so most links cross a wall.
- `office`: not one of the paper's: a 60 m x 40 m office floor of 16 rooms off a corridor
  grid (two corridors along x, one along y), 10 anchors on the ceiling (all at one height),
  written from a description of someone else's simulation (fgloc issue 24) to test PnPLoc
  off its home spaces; tags walk the corridors and into rooms.

Anchors stand in corridors and open spaces (as in the paper's deployment) at heights from
1.6 m to 2.8 m, so that the tag's height is weakly observable; tags are held at about 1.2 m.
Positions are metres in the floor's ENU frame, z up from the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

from fgloc.core.errors import ConfigError
from fgloc.world.radio import Wall

Point3 = tuple[float, float, float]
TAG_Z_M = 1.2
EXTERIOR = (0.25, 8.0)  # bias_m, loss_db of an outer wall (concrete)
INTERIOR = (0.06, 2.5)  # of a drywall partition
DOOR_M = 1.0


Point2 = tuple[float, float]  # (x, y), m


@dataclass(frozen=True)
class Space:
    """A floor plan: `outline` is a list of axis-aligned rectangles (x0, y0, x1, y1) whose
    union is the floor; `walls` are what the radio crosses; `anchors` are deployed."""

    name: str
    outline: tuple[tuple[float, float, float, float], ...]
    walls: tuple[Wall, ...]
    anchors: dict[str, Point3]
    route: tuple[Point2, ...]  # a walking tag's closed loop
    spots: tuple[Point2, ...]  # static tags

    @property
    def area_m2(self) -> float:
        return sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in self.outline)

    def contains(self, x: float, y: float) -> bool:
        return any(x0 <= x <= x1 and y0 <= y <= y1 for x0, y0, x1, y1 in self.outline)


def _wall(x1: float, y1: float, x2: float, y2: float, kind: tuple[float, float]) -> Wall:
    return Wall(x1, y1, x2, y2, kind[0], kind[1])


def _box(x0: float, y0: float, x1: float, y1: float) -> list[Wall]:
    return [
        _wall(x0, y0, x1, y0, EXTERIOR),
        _wall(x1, y0, x1, y1, EXTERIOR),
        _wall(x1, y1, x0, y1, EXTERIOR),
        _wall(x0, y1, x0, y0, EXTERIOR),
    ]


def _partition_x(y: float, x0: float, x1: float, doors: list[float]) -> list[Wall]:
    """A wall along y from x0 to x1 with a door of `DOOR_M` starting at each of `doors`."""
    edges = [x0, *sorted(e for d in doors for e in (d, d + DOOR_M)), x1]
    return [_wall(a, y, b, y, INTERIOR) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _partition_y(x: float, y0: float, y1: float, doors: list[float]) -> list[Wall]:
    edges = [y0, *sorted(e for d in doors for e in (d, d + DOOR_M)), y1]
    return [_wall(x, a, x, b, INTERIOR) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _anchors(points: list[Point3]) -> dict[str, Point3]:
    return {f"A{k + 1}": p for k, p in enumerate(points)}


def atrium() -> Space:
    w, h = 24.5, 28.3
    anchors = _anchors(
        [
            (1.0, 1.0, 1.8),
            (12.25, 0.8, 2.6),
            (23.5, 1.0, 2.0),
            (23.7, 14.15, 2.8),
            (23.5, 27.3, 1.8),
            (12.25, 27.5, 2.4),
            (1.0, 27.3, 2.8),
            (0.8, 14.15, 2.0),
            (12.25, 14.15, 1.6),
        ]
    )
    route = ((3.0, 3.0), (21.0, 4.0), (20.0, 12.0), (6.0, 14.0), (5.0, 24.0), (21.5, 25.0))
    spots = ((6.0, 6.0), (18.0, 8.0), (12.0, 20.0), (4.0, 20.0))
    return Space("atrium", ((0.0, 0.0, w, h),), tuple(_box(0.0, 0.0, w, h)), anchors, route, spots)


def building_l() -> Space:
    """Wing A along x (rooms north and south of a corridor at y 5.75-8.25), wing B along y
    (rooms west and east of a corridor at x 5.75-8.25); their corner is an open lobby."""
    walls = [
        *_box(0.0, 0.0, 48.0, 14.0)[:2],
        _wall(48.0, 14.0, 14.0, 14.0, EXTERIOR),
        _wall(14.0, 14.0, 14.0, 52.3, EXTERIOR),
        _wall(14.0, 52.3, 0.0, 52.3, EXTERIOR),
        _wall(0.0, 52.3, 0.0, 0.0, EXTERIOR),
    ]
    for y in (5.75, 8.25):  # wing A's corridor sides, a door into each 6 m room
        walls += _partition_x(y, 14.0, 48.0, [16.5 + 6.0 * k for k in range(6)])
    for bay_x in (20.0, 26.0, 32.0, 38.0, 44.0):
        walls += [
            _wall(bay_x, 0.0, bay_x, 5.75, INTERIOR),
            _wall(bay_x, 8.25, bay_x, 14.0, INTERIOR),
        ]
    for x in (5.75, 8.25):  # wing B's corridor sides
        walls += _partition_y(x, 14.0, 52.3, [16.0 + 6.0 * k for k in range(6)])
    for bay_y in (20.0, 26.0, 32.0, 38.0, 44.0, 50.0):
        walls += [
            _wall(0.0, bay_y, 5.75, bay_y, INTERIOR),
            _wall(8.25, bay_y, 14.0, bay_y, INTERIOR),
        ]
    anchors = _anchors(
        [
            (1.0, 1.0, 1.8),
            (13.0, 1.0, 2.6),
            (1.0, 13.0, 2.2),
            (13.0, 13.0, 2.8),
            (20.0, 6.0, 2.4),
            (27.0, 8.0, 1.8),
            (34.0, 6.0, 2.6),
            (41.0, 8.0, 2.0),
            (47.0, 7.0, 2.8),
            (6.0, 20.0, 2.0),
            (8.0, 27.0, 2.6),
            (6.0, 34.0, 1.8),
            (8.0, 41.0, 2.4),
            (7.0, 51.3, 2.8),
        ]
    )
    route = ((3.0, 3.0), (11.0, 7.0), (46.0, 7.0), (11.0, 7.0), (7.0, 11.0), (7.0, 50.0))
    spots = ((6.0, 10.0), (24.0, 3.0), (38.0, 11.0), (3.0, 30.0), (11.0, 45.0))
    return Space(
        "building-l",
        ((0.0, 0.0, 48.0, 14.0), (0.0, 14.0, 14.0, 52.3)),
        tuple(walls),
        anchors,
        route,
        spots,
    )


def building_k() -> Space:
    """Rooms south (y 0-7) and north (y 30.35-37.35) in 5 m bays, three rooms west and east,
    corridors 2.5 m wide inside them, and an open area (x 9.5-50.5, y 9.5-27.85)."""
    w, h = 60.0, 37.35
    walls = _box(0.0, 0.0, w, h)
    walls += _partition_x(7.0, 0.0, w, [2.0 + 5.0 * k for k in range(12)])
    walls += _partition_x(30.35, 0.0, w, [2.0 + 5.0 * k for k in range(12)])
    for bay_x in (5.0 * k for k in range(1, 12)):
        walls += [_wall(bay_x, 0.0, bay_x, 7.0, INTERIOR), _wall(bay_x, 30.35, bay_x, h, INTERIOR)]
    walls += _partition_y(7.0, 9.5, 27.85, [11.0, 17.0, 23.0])
    walls += _partition_y(53.0, 9.5, 27.85, [11.0, 17.0, 23.0])
    for y in (15.6, 21.7):
        walls += [_wall(0.0, y, 7.0, y, INTERIOR), _wall(53.0, y, w, y, INTERIOR)]
    anchors = _anchors(
        [
            (8.2, 8.2, 2.6),
            (20.0, 8.2, 1.8),
            (32.0, 8.2, 2.8),
            (44.0, 8.2, 2.0),
            (51.8, 8.2, 2.6),
            (51.8, 18.7, 1.8),
            (51.8, 29.1, 2.4),
            (40.0, 29.1, 2.8),
            (28.0, 29.1, 1.8),
            (16.0, 29.1, 2.6),
            (8.2, 29.1, 2.0),
            (8.2, 18.7, 2.8),
            (20.0, 18.7, 2.2),
            (30.0, 14.0, 1.6),
            (30.0, 23.5, 2.6),
            (40.0, 18.7, 2.0),
        ]
    )
    route = (
        (8.2, 8.2),
        (24.5, 8.2),
        (24.5, 3.0),  # into a south room through its door
        (24.5, 8.2),
        (51.8, 8.2),
        (51.8, 18.7),
        (56.5, 18.7),  # into an east room
        (51.8, 18.7),
        (51.8, 29.1),
        (34.5, 29.1),
        (34.5, 34.0),  # into a north room
        (34.5, 29.1),
        (8.2, 29.1),
        (8.2, 18.7),
        (30.0, 18.7),
        (8.2, 12.0),
    )
    spots = ((3.5, 3.5), (27.0, 12.0), (45.0, 25.0), (57.0, 33.0), (12.0, 33.0), (3.5, 18.0))
    return Space("building-k", ((0.0, 0.0, w, h),), tuple(walls), anchors, route, spots)


OFFICE_CEILING_M = 2.9
OFFICE_ROOM_X = (0.0, 14.375, 28.75, 31.25, 45.625, 60.0)  # rooms' x edges, a corridor between
OFFICE_DOORS_X = (6.69, 21.06, 37.94, 52.31)  # each room's door (1 m) onto its corridor


def office() -> Space:
    """Corridors 2.5 m wide along x (y 9-11.5 and 28.5-31) and along y (x 28.75-31.25);
    rooms 14.4 m x 9 m south (y 0-9) and north (y 31-40) of them, and two deep between
    (y 11.5-20 and 20-28.5), four across each band: 16 rooms, each with a door onto the
    nearest corridor. Ten anchors on the 2.9 m ceiling: six in the corridors, four in rooms."""
    w, h = 60.0, 40.0
    west, east = (0.0, 28.75), (31.25, 60.0)
    walls = _box(0.0, 0.0, w, h)
    for y, doors in ((9.0, True), (11.5, True), (28.5, True), (31.0, True), (20.0, False)):
        for x0, x1 in (west, east):
            at = [d for d in OFFICE_DOORS_X if x0 < d < x1] if doors else []
            walls += _partition_x(y, x0, x1, at)
    for x in (28.75, 31.25):  # the corridor along y, between the bands
        for y0, y1 in ((0.0, 9.0), (11.5, 28.5), (31.0, h)):
            walls += _partition_y(x, y0, y1, [])
    for x in (14.375, 45.625):  # between the two rooms of each band's half
        for y0, y1 in ((0.0, 9.0), (11.5, 28.5), (31.0, h)):
            walls += _partition_y(x, y0, y1, [])
    z = OFFICE_CEILING_M
    anchors = _anchors(
        [
            (4.0, 10.25, z),
            (30.0, 10.25, z),
            (56.0, 10.25, z),
            (4.0, 29.75, z),
            (30.0, 29.75, z),
            (56.0, 29.75, z),
            (15.0, 16.0, z),  # in rooms
            (45.0, 24.0, z),
            (15.0, 4.5, z),
            (45.0, 35.5, z),
        ]
    )
    d1, d2, d3, d4 = (d + 0.5 for d in OFFICE_DOORS_X)
    route = (
        (2.0, 10.25),
        (d1, 10.25),
        (d1, 4.0),  # into a south room
        (d1, 10.25),
        (d2, 10.25),
        (d2, 16.0),  # into a middle room
        (d2, 10.25),
        (30.0, 10.25),
        (30.0, 29.75),
        (d3, 29.75),
        (d3, 24.0),  # into a middle room, from the north corridor
        (d3, 29.75),
        (d4, 29.75),
        (d4, 36.0),  # into a north room
        (d4, 29.75),
        (30.0, 29.75),
        (30.0, 10.25),
    )
    spots = ((10.0, 5.0), (30.0, 20.0), (50.0, 15.0), (20.0, 35.0), (45.0, 10.25), (5.0, 24.0))
    return Space("office", ((0.0, 0.0, w, h),), tuple(walls), anchors, route, spots)


SPACES = {
    "atrium": atrium,
    "building-l": building_l,
    "building-k": building_k,
    "office": office,
}


def space_named(name: str) -> Space:
    """The named built-in space; a `ConfigError` naming the choices for an unknown name."""
    if name not in SPACES:
        raise ConfigError(f"unknown space '{name}': use one of {', '.join(SPACES)}")
    return SPACES[name]()


def space_names(spec: str) -> list[str]:
    """Space names from `all`, one name, or a comma-separated list (each checked)."""
    names = list(SPACES) if spec == "all" else [s.strip() for s in spec.split(",")]
    for name in names:
        space_named(name)
    return names
