"""What the Rerun view of a peer network draws, as plain data (no rerun here): a colour per
rigid group, the links sorted into the kinds drawn apart, a subsample of the measured links
for a city, the length of the body axes, the truth at an epoch, and the summary's counts.

Colours: the reference groups (the anchors' world, or a component's own local frame) share
one calm slate blue; each floating group gets its own saturated hue, stepped by the golden
angle and kept away from the reference's blue and the anchors' orange, so a group's nodes
read as one body and its neighbours as others.
"""

from __future__ import annotations

import colorsys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgloc.core.records import Peer, Truth
from fgloc.systems.locate3d.plan import EdgePlan
from fgloc.systems.locate3d.rigidity import Determinacy

Color = tuple[int, int, int]
Pair = tuple[str, str]

REFERENCE = (110, 140, 180)  # calm slate blue
ANCHOR = (240, 150, 20)  # as every fgloc view's (`fgloc.viz.style.ANCHOR`)
GOLDEN = 0.618033988749895
RESERVED_HUES = (colorsys.rgb_to_hsv(*(c / 255 for c in REFERENCE))[0], 30 / 360)
HUE_GAP = 0.05  # a floating group's hue stays this far from a reserved one
MAX_LINKS_DRAWN = 50_000
AXIS_SHARE = 0.3  # of the nodes' mean spacing


def group_colours(state: Determinacy) -> dict[int, Color]:
    """The colour of each rigid group: `REFERENCE` for reference groups, a distinct hue for
    each floating one (in the order `state.groups` lists them: largest first)."""
    out: dict[int, Color] = {}
    hues = _hues()
    for group in state.groups:
        out[group.id] = REFERENCE if group.reference else next(hues)
    return out


def _hues() -> Iterator[Color]:
    """Saturated colours on the golden-angle sequence of hues, skipping the reserved ones;
    every other colour a little darker, so neighbours in the sequence differ twice."""
    k = 0
    while True:
        hue = (0.02 + k * GOLDEN) % 1.0
        if all(min(abs(hue - r), 1 - abs(hue - r)) >= HUE_GAP for r in RESERVED_HUES):
            value = 0.95 if k % 2 == 0 else 0.75
            r, g, b = colorsys.hsv_to_rgb(hue, 0.85, value)
            yield (round(r * 255), round(g * 255), round(b * 255))
        k += 1


@dataclass
class LinkSets:
    """Unordered pairs by kind: measured with angles (either end) or range only; planned as
    the spanning tree or as a critical link. A planned pair may also be measured."""

    angles: list[Pair] = field(default_factory=list)
    range_only: list[Pair] = field(default_factory=list)
    tree: list[Pair] = field(default_factory=list)
    critical: list[Pair] = field(default_factory=list)

    @property
    def planned(self) -> set[Pair]:
        return set(self.tree) | set(self.critical)


def classify_links(peers: Sequence[Peer], plan: EdgePlan | None = None) -> LinkSets:
    """Each measured pair once (angles if either end measured them), and the plan's links
    (critical where the plan marks them so)."""
    angles: dict[Pair, bool] = {}
    for p in peers:
        pair = _pair(p.a, p.b)
        angles[pair] = angles.get(pair, False) or p.azimuth is not None
    out = LinkSets(
        angles=[pq for pq, seen in angles.items() if seen],
        range_only=[pq for pq, seen in angles.items() if not seen],
    )
    for m in plan.measures if plan is not None else ():
        (out.critical if m.extra.get("critical") else out.tree).append(_pair(m.a, m.b))
    return out


def downsample_links(
    links: LinkSets, limit: int = MAX_LINKS_DRAWN, seed: int = 0
) -> tuple[LinkSets, int]:
    """At most `limit` measured links (plus any the plan holds): every planned and critical
    link stays, and so does every measured one the plan holds; the rest is a uniform
    random subsample. Returns the links to draw and how many measured ones were left out."""
    measured = [(pq, True) for pq in links.angles] + [(pq, False) for pq in links.range_only]
    if len(measured) <= limit:
        return links, 0
    planned = links.planned
    keep = [k for k, (pq, _) in enumerate(measured) if pq in planned]
    rest = np.array([k for k, (pq, _) in enumerate(measured) if pq not in planned], dtype=int)
    room = max(limit - len(keep), 0)
    rng = np.random.default_rng(seed)
    chosen = sorted(keep + rng.choice(rest, size=min(room, len(rest)), replace=False).tolist())
    drawn = [measured[k] for k in chosen]
    out = LinkSets(
        angles=[pq for pq, seen in drawn if seen],
        range_only=[pq for pq, seen in drawn if not seen],
        tree=links.tree,
        critical=links.critical,
    )
    return out, len(measured) - len(drawn)


def axis_length(xyz: np.ndarray) -> float:
    """`AXIS_SHARE` of the mean spacing of the points, (volume / n)^(1/3) of their bounding
    box, each side at least 1 % of the longest (a flat network still has a volume)."""
    if len(xyz) < 2:
        return 1.0
    sides = np.ptp(xyz, axis=0)
    sides = np.maximum(sides, max(float(sides.max()) * 0.01, 1e-3))
    return AXIS_SHARE * float(np.prod(sides) / len(xyz)) ** (1 / 3)


def truth_at(truth: Sequence[Truth], t: float | None) -> dict[str, Truth]:
    """Each node's truth nearest to epoch `t` (its latest where `t` is None)."""
    out: dict[str, Truth] = {}
    for rec in truth:
        old = out.get(rec.id)
        if old is None or (
            rec.t > old.t if t is None else abs(rec.t - t) < abs(old.t - t)
        ):  # fmt: skip
            out[rec.id] = rec
    return out


def _pair(a: str, b: str) -> Pair:
    return (a, b) if a <= b else (b, a)


def summary_markdown(
    state: Determinacy,
    n_nodes: int,
    n_anchors: int,
    no_heading: int,
    local_frame: int,
    links: LinkSets,
    left_out: int,
) -> str:
    """The counts beside the 3-D view, and what its colours mean."""
    floating = sum(1 for g in state.groups if not g.reference)
    undetermined = n_nodes + n_anchors - len(state.placed)
    rows = [
        ("nodes", f"{n_nodes} (and {n_anchors} anchors)"),
        ("rigid groups", f"{len(state.groups)}: {len(state.groups) - floating} reference, "
                         f"{floating} floating"),
        ("undetermined nodes (in a floating group)", str(undetermined)),
        ("nodes in a local frame (no anchor in reach)", str(local_frame)),
        ("nodes without heading (measured no angle)", str(no_heading)),
        ("links with angles", str(len(links.angles))),
        ("links with range only", str(len(links.range_only))),
        ("planned tree links", str(len(links.tree))),
        ("critical links", str(len(links.critical))),
    ]  # fmt: skip
    table = "\n".join(f"| {k} | {v} |" for k, v in rows)
    note = (
        f"\n\n**Drawn: a subsample of the measured links** ({left_out} of them left out; "
        "every planned and critical link is drawn)."
        if left_out
        else ""
    )
    return (
        f"### Peer network\n\n| | |\n|---|---|\n{table}{note}\n\n"
        "Slate blue: reference groups (determined). Other colours: one per floating group. "
        "Grey halo: undetermined. Orange: anchors. Axes: red x (boresight), green y, blue z. "
        "Links: cyan with angles, dim grey range only; plan: pale gold tree, magenta critical; "
        "truth: white points, red error lines."
    )
