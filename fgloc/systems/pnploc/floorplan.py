"""Floor plans for anchor planning: a JSON file format, and the received power a floor plan
predicts for a link.

The JSON format, for a building that is not one of `fgloc.world.spaces.SPACES`:

    {"outline": [[x0, y0, x1, y1], ...],
     "walls": [[x1, y1, x2, y2, bias_m, loss_db], ...],
     "anchors": {"A1": [x, y, z], ...}}

`outline` is a list of axis-aligned rectangles whose union is the floor (x0 < x1, y0 < y1),
`walls` are vertical walls over segments with the range excess of an NLOS crossing and the
power they take off a link (`fgloc.world.radio.Wall`), `anchors` (optional) are deployed.
Metres in the floor's ENU frame, z up from the floor. A plan loads as a `Space` with no route
and no static spots.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fgloc.core.errors import ConfigError
from fgloc.world.radio import Wall, crossed_walls
from fgloc.world.spaces import Point3, Space, space_named

RX_AT_1M_DBM = -40.0  # RadioModel.rx_dbm's power at 1 m in line of sight


def read_floor_plan_json(path: str | Path) -> Space:
    """The floor plan in a JSON file (format above); a `ConfigError` that names the file and
    the bad field for a file that is missing, not JSON or not this format."""
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"cannot read floor plan {path}: {err.strerror or err}") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"floor plan {path} is not valid JSON: {err}") from err
    try:
        return floor_plan_from_json(obj, name=Path(path).stem)
    except ConfigError as err:
        raise ConfigError(f"floor plan {path}: {err}") from err


def floor_plan_from_json(obj: Any, name: str = "plan") -> Space:
    """A `Space` from the decoded JSON object; a `ConfigError` on any bad field."""
    if not isinstance(obj, dict):
        raise ConfigError("expected a JSON object with 'outline' and 'walls'")
    unknown = set(obj) - {"outline", "walls", "anchors"}
    if unknown:
        raise ConfigError(f"unknown field(s) {sorted(unknown)}: outline, walls, anchors")
    outline = tuple(_rect(r, f"outline[{k}]") for k, r in enumerate(_list(obj, "outline")))
    if not outline:
        raise ConfigError("'outline' needs at least one rectangle")
    walls = tuple(_wall(w, f"walls[{k}]") for k, w in enumerate(_list(obj, "walls")))
    anchors_obj = obj.get("anchors", {})
    if not isinstance(anchors_obj, dict):
        raise ConfigError("'anchors' must be an object of id: [x, y, z]")
    anchors = {str(k): _point3(v, f"anchors.{k}") for k, v in anchors_obj.items()}
    return Space(name, outline, walls, anchors, route=(), spots=())


def floor_plan_to_json(space: Space) -> dict[str, Any]:
    """The JSON object of a floor plan (outline, walls, anchors), for `write_floor_plan_json`."""
    return {
        "outline": [list(r) for r in space.outline],
        "walls": [[w.x1, w.y1, w.x2, w.y2, w.bias_m, w.loss_db] for w in space.walls],
        "anchors": {k: list(v) for k, v in space.anchors.items()},
    }


def write_floor_plan_json(path: str | Path, space: Space) -> None:
    Path(path).write_text(json.dumps(floor_plan_to_json(space), indent=1) + "\n", "utf-8")


def load_floor_plan(space: str | None, plan: str | Path | None) -> Space:
    """A built-in space by name or a floor-plan file: exactly one of them."""
    if (space is None) == (plan is None):
        raise ConfigError("give a floor plan: --space NAME or --plan FILE.json (one of them)")
    if plan is not None:
        return read_floor_plan_json(plan)
    assert space is not None
    return space_named(space)


def predicted_rx_dbm(
    world_p_from: np.ndarray, world_p_to: np.ndarray, walls: tuple[Wall, ...]
) -> np.ndarray:
    """The received power (dBm) that `RadioModel.rx_dbm` gives without its noise, from each of
    the points `world_p_from` (n x 3) to `world_p_to` (3,): −40 − 20·log10(max(d, 1 m)) − the
    loss of every wall the straight path crosses in plan view."""
    p = np.atleast_2d(np.asarray(world_p_from, dtype=float))
    q = np.asarray(world_p_to, dtype=float)
    return rx_dbm_of(np.linalg.norm(p - q, axis=1), wall_loss_db(p, q, walls))


def rx_dbm_of(dist_m: np.ndarray, loss_db: np.ndarray) -> np.ndarray:
    """The noise-free power (dBm) over distances `dist_m` through walls of `loss_db`."""
    return np.asarray(RX_AT_1M_DBM - 20.0 * np.log10(np.maximum(dist_m, 1.0)) - loss_db)


def wall_loss_db(
    world_p_from: np.ndarray, world_p_to: np.ndarray, walls: tuple[Wall, ...]
) -> np.ndarray:
    """The summed `loss_db` of the walls each path from `world_p_from` (n x 2 or 3) to
    `world_p_to` crosses, by the strict test of `RadioModel.crossings` (touching is not
    crossing)."""
    p = np.atleast_2d(np.asarray(world_p_from, dtype=float))
    if not walls:
        return np.zeros(len(p))
    loss = np.array([w.loss_db for w in walls])
    return np.asarray(crossed_walls(p, np.asarray(world_p_to, dtype=float), walls) @ loss)


def anchor_array(anchors: Mapping[str, Point3]) -> tuple[list[str], np.ndarray]:
    """Anchor ids in name order and their positions (n x 3)."""
    names = sorted(anchors)
    return names, np.array([anchors[n] for n in names], dtype=float).reshape(len(names), 3)


def _list(obj: dict[str, Any], key: str) -> list[Any]:
    value = obj.get(key)
    if not isinstance(value, list):
        raise ConfigError(f"'{key}' must be a list (got {type(value).__name__})")
    return value


def _numbers(value: Any, n: int, where: str) -> list[float]:
    ok = isinstance(value, list) and len(value) == n
    if ok:
        ok = all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    if not ok or not all(math.isfinite(v) for v in value):
        raise ConfigError(f"{where} must be {n} finite numbers (got {json.dumps(value)[:60]})")
    return [float(v) for v in value]


def _rect(value: Any, where: str) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = _numbers(value, 4, where)
    if not (x0 < x1 and y0 < y1):
        raise ConfigError(f"{where} must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1")
    return (x0, y0, x1, y1)


def _wall(value: Any, where: str) -> Wall:
    x1, y1, x2, y2, bias_m, loss_db = _numbers(value, 6, where)
    if bias_m < 0 or loss_db < 0:
        raise ConfigError(f"{where}: bias_m and loss_db must be >= 0")
    return Wall(x1, y1, x2, y2, bias_m, loss_db)


def _point3(value: Any, where: str) -> Point3:
    x, y, z = _numbers(value, 3, where)
    return (x, y, z)
