"""Value types of the command line: seed ranges, lists of whole numbers and durations, parsed
and checked where typer reads them, so that a bad value is a usage error (exit code 2, one
line naming the option) before any work starts, never a traceback or an empty table.

One parser per kind of value, shared by every command that takes one (`--seeds 1-5`,
`--workers 1,2`, `--nodes 9,50`, `--duration-s 60`).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, TypeVar

import typer
from pydantic import BaseModel, ValidationError

from fgloc.core.errors import ConfigError
from fgloc.core.lists import counts_from, seeds_from
from fgloc.sim import MAX_DURATION_S

M = TypeVar("M", bound=BaseModel)
MAX_LIVE_S = 366 * 86_400.0  # a live run's --duration-s, --until-idle-s: a year (inf, nan: typos)


class IntList(tuple[int, ...]):
    """Whole numbers parsed from the command line; prints as the text the user typed."""

    text: str

    def __new__(cls, values: list[int], text: str) -> IntList:
        self = super().__new__(cls, values)
        self.text = text
        return self

    def __str__(self) -> str:
        return self.text


def seeds_of(text: str) -> IntList:
    """The seeds of `text` (a default for `seeds_option`); ValueError if it is not one."""
    return IntList(seeds_from(text), text)


def counts_of(text: str) -> IntList:
    """The counts of `text` (a default for `counts_option`); ValueError if it is not one."""
    return IntList(counts_from(text), text)


def parse_seeds(text: str | IntList) -> IntList:
    """`seeds_from` as a typer parser: a bad value is a usage error naming the option."""
    return text if isinstance(text, IntList) else _parsed(seeds_of, text)


def parse_counts(text: str | IntList) -> IntList:
    """`counts_from` as a typer parser."""
    return text if isinstance(text, IntList) else _parsed(counts_of, text)


def _parsed(parse: Any, text: str) -> IntList:
    try:
        return parse(text)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


def parse_positive(text: Any, most: float) -> float:
    """A finite number above 0 and at most `most`."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise typer.BadParameter(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and 0 < value <= most):
        raise typer.BadParameter(f"{text} is not a number above 0 and at most {most:g}")
    return value


def _seconds(text: Any, most: float, most_name: str) -> float:
    """A finite number of seconds above 0 and at most `most` (`most_name`: a day, a year)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise typer.BadParameter(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value <= 0:
        raise typer.BadParameter(f"{text} is not a duration: give seconds above 0")
    if value > most:
        raise typer.BadParameter(f"{text} s is longer than {most_name} ({most:.0f} s)")
    return value


def parse_duration(text: Any) -> float:
    """Seconds: a finite number above 0 and at most MAX_DURATION_S (inf or 1e12 would run
    for ever, with memory growing)."""
    return _seconds(text, MAX_DURATION_S, "a day")


def parse_live_duration(text: Any) -> float:
    """A live run's seconds (`track --duration-s`, `--until-idle-s`): finite, above 0 and at most
    MAX_LIVE_S (nan never compares, so it never stopped; 0 meant no limit)."""
    return _seconds(text, MAX_LIVE_S, "a year")


def scenario_from(model: type[M], values: dict[str, Any], command: str) -> M:
    """`model` validated from option values; a bad one is a ConfigError (exit 2) naming the
    field, one line."""
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise ConfigError(f"{command}: {where}: {err['msg']}") from None


def seeds_option(help: str = "first-last, or a comma list of seeds and ranges") -> Any:
    return typer.Option(parser=parse_seeds, metavar="SEEDS", help=help)


def counts_option(help: str, *names: str) -> Any:
    return typer.Option(*names, parser=parse_counts, metavar="N,N,...", help=help)


def positive_option(help: str, most: float) -> Any:
    return typer.Option(parser=lambda text: parse_positive(text, most), help=help)


def duration_option(help: str = "seconds", name: str = "--duration-s") -> Any:
    return typer.Option(name, parser=parse_duration, metavar="SECONDS", help=help)


def live_duration_option(help: str, *names: str) -> Any:
    return typer.Option(*names, parser=parse_live_duration, metavar="SECONDS", help=help)


def parse_names(text: Any, choices: tuple[str, ...], many: bool) -> str:
    """`text` if it is one of `choices` (many: a comma list of them, or `all`), as given, for
    the library functions that take such a spec; a bad one is a usage error that names the
    option and the choices."""
    names = [n.strip() for n in str(text).split(",") if n.strip()]
    if many and names == ["all"]:
        return str(text)
    wrong = [n for n in names if n not in choices]
    if wrong or not names or (not many and len(names) != 1):
        given = wrong[0] if wrong else text
        rule = "a comma list of " if many else "one of "
        tail = ", or all" if many and "all" not in choices else ""
        raise typer.BadParameter(f"'{given}' is not {rule}{', '.join(choices)}{tail}")
    return ",".join(names)


def names_option(choices: Any, help: str, *names: str, many: bool = True) -> Any:
    """An option whose value is one of the names `choices()` gives (many: a comma list of
    them, or `all`); `choices` is called on parsing, so that --help imports nothing heavy."""
    return typer.Option(
        *names,
        parser=lambda text: parse_names(text, tuple(choices()), many),
        metavar="NAME,..." if many else "NAME",
        help=help,
    )


def parse_radio(text: Any, many: bool) -> str:
    """Radio profile name(s): a profile, `PROFILE+FAMILY[@STRENGTH]` (a noise family of
    `fgloc.world.noise`), and with `many` a comma list of them, `all` or `families`."""
    from fgloc.core.errors import ConfigError
    from fgloc.world.radio import radio_names

    try:
        names = radio_names(str(text))
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from None
    if not names or (not many and len(names) != 1):
        raise typer.BadParameter(f"'{text}' is not one radio profile")
    return str(text).strip() if many else names[0]


def radio_option(many: bool = False) -> Any:
    shape = "clean, typical, harsh, PROFILE+FAMILY[@STRENGTH] (docs/noise.md)"
    return typer.Option(
        parser=lambda text: parse_radio(text, many),
        metavar="NAME,..." if many else "NAME",
        help=f"noise profile(s): {shape}, a comma list, all, or families"
        if many
        else f"noise profile: {shape}",
    )


def space_choices() -> tuple[str, ...]:
    from fgloc.world.spaces import SPACES

    return tuple(SPACES)


def protocol_choices() -> tuple[str, ...]:
    from fgloc.io.live.protocols import protocol_names

    return tuple(protocol_names())


def pnploc_methods() -> tuple[str, ...]:
    from fgloc.bench.pnploc import METHODS

    return tuple(METHODS)


def locate3d_methods() -> tuple[str, ...]:
    from fgloc.bench.locate3d import METHODS, SMALL_METHODS

    return tuple(dict.fromkeys(METHODS + SMALL_METHODS))


def locate3d_scenarios() -> tuple[str, ...]:
    from fgloc.sim.locate3d import SCENARIOS

    return tuple(SCENARIOS)


def locate3d_bench_scenarios() -> tuple[str, ...]:
    """The simulator's scenarios and `free` (the room without anchors, over time)."""
    return (*locate3d_scenarios(), "free")


def peer_profiles() -> tuple[str, ...]:
    from fgloc.sim.locate3d import PEER_PROFILES

    return tuple(PEER_PROFILES)


RadioOpt = Annotated[str, radio_option()]
RadiosOpt = Annotated[str, radio_option(many=True)]
ProtocolOpt = Annotated[
    str, names_option(protocol_choices, "jsonl, dwm1001-shell or dwm1001-tlv", many=False)
]
