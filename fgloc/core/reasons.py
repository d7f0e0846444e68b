"""Why the log reader skips a line: the keys it counts bad lines by (`ReadReport.by_reason`,
printed by its summary and written to status.json as `by_reason`), defined once for the
reader, the plausibility checks and the tests.

A key is the start of a reason, without its values ("not valid JSON" for "not valid JSON
(Expecting value)"). Those that never vary are the members of `Skip`; those that name a
record type, a field or a setting are built by the functions below, which the messages
start with too.
"""

from __future__ import annotations

from enum import StrEnum


class Skip(StrEnum):
    """The reasons with one fixed key (a member is its key: `Skip.NOT_JSON == "not valid
    JSON"`)."""

    NOT_UTF8 = "not UTF-8"
    TOO_LONG = "line longer than 1048576 bytes"  # `fgloc.io.sources.MAX_LINE_BYTES`
    NOT_JSON = "not valid JSON"
    NOT_OBJECT = "line is not a JSON object"
    NO_TYPE = "missing 'type' string"
    SAME_NODE = "'a' and 'b' are the same node"
    ODOMETRY_BACKWARDS = "odometry: 't' is before 't0'"
    FROM_FUTURE = "from the future"
    OUT_OF_ORDER = "out of order by more than 1 s"  # at the default bound, `MAX_LATE_S`
    OTHER = "other reasons"  # every class beyond the first `MAX_REASON_CLASSES`


def out_of_order(max_late_s: float) -> str:
    """The key of a record more than `max_late_s` behind the log's clock."""
    return f"out of order by more than {max_late_s:g} s"


def missing_field(kind: str, name: str) -> str:
    """The key of a record of type `kind` without its required field `name`."""
    return f"{kind}: missing field '{name}'"


def implausible(kind: str, name: str, knob: str) -> str:
    """The key of a value beyond the plausibility limit `knob` (`max_range_m`...)."""
    return f"implausible {kind}: field '{name}' beyond limits.{knob}"


def implausible_sigma(kind: str, name: str, band: str) -> str:
    """The key of a sigma outside its band (`sigma_m`, `sigma_rad`: limits.min_ to max_)."""
    return f"implausible {kind}: field '{name}' outside limits.min_{band}..max_{band}"
