"""The option spellings fgloc took before its command line had one spelling per concept,
still taken so that existing scripts keep working, and never shown in help or docs.

One rule now (docs/cli.md): `--out` is a folder; a duration is `--NAME-s`, in seconds; a
benchmark takes `--seeds LIST`, a command that writes one log (`simulate`, `emulate`, `demo`)
`--seed N`. `modern` rewrites an old spelling into the new one before click parses the
command line (a value in other units is converted: `--batch-hours 2` is `--batch-s 7200`).
"""

from __future__ import annotations

EVERYWHERE = {
    "--duration": "--duration-s",
    "--until-idle": "--until-idle-s",
    "--connect-timeout": "--connect-timeout-s",
    "--t0": "--t0-s",
    "--unplug-at": "--unplug-at-s",
    "--unplug-for": "--unplug-for-s",
}
# command -> old spelling -> (new spelling, the old unit in seconds; 0: the same unit)
BY_COMMAND: dict[tuple[str, ...], dict[str, tuple[str, float]]] = {
    ("bench", "trackio"): {"--batch-hours": ("--batch-s", 3600.0)},
    ("bench", "scale"): {"--batch-duration": ("--batch-s", 0.0)},
    ("bench", "memory"): {"--short-min": ("--short-s", 60.0), "--long-min": ("--long-s", 60.0)},
    ("bench", "rerun"): {"--batch-minutes": ("--batch-s", 60.0), "--hours": ("--long-s", 3600.0)},
    ("bench", "virtual"): {"--window": ("--window-s", 0.0)},
    ("simulate", "pnploc"): {"--slot-ms": ("--slot-s", 1e-3)},
    ("snapshot",): {"--at": ("--at-s", 0.0)},
    ("plan", "anchors"): {"--png": ("--out", 0.0)},
}


def modern(args: list[str]) -> list[str]:
    """`args` with the old spellings replaced by the new ones (see the module's doc)."""
    words = [a for a in args[:2] if not a.startswith("-")]
    renames: dict[str, tuple[str, float]] = {k: (v, 0.0) for k, v in EVERYWHERE.items()}
    for command, table in BY_COMMAND.items():
        if tuple(words[: len(command)]) == command:
            renames |= table
    bench = words[:1] == ["bench"]
    out: list[str] = []
    i = 0

    def value_of(eq: str, value: str) -> str:
        nonlocal i
        if eq:
            return value
        i += 1
        return args[i] if i < len(args) else ""

    while i < len(args):
        arg = args[i]
        name, eq, value = arg.partition("=")
        if name == "--":
            out += args[i:]
            break
        if not name.startswith("--") or (
            name == "--simulated" and not eq and not _number(args[i + 1 : i + 2])
        ):  # a word, or today's `--simulated/--no-simulated` flag (not the old count)
            out.append(arg)
        elif bench and name in ("--seed", "--count", "--simulated"):
            out += _seeds(name, value_of(eq, value))
        elif name in renames:
            new, unit = renames[name]
            out += [new, _scaled(value_of(eq, value), unit)]
        else:
            out.append(arg)
        i += 1
    return out


def _seeds(name: str, text: str) -> list[str]:
    """A benchmark's `--seed N` is `--seeds N`; `bench logs --count N` and `bench protocol
    --simulated N` were seeds 1..N (`--simulated 0`: none)."""
    if name == "--seed":
        return ["--seeds", text]
    if name == "--simulated" and text.strip() == "0":
        return ["--no-simulated"]
    return ["--seeds", f"1-{text}" if text.strip().isdigit() else text]


def _scaled(text: str, unit_s: float) -> str:
    if not unit_s:
        return text
    try:
        return repr(float(text) * unit_s)
    except ValueError:
        return text  # the new option says what is wrong with it


def _number(rest: list[str]) -> bool:
    """Whether the next word is a whole number (the old `--simulated N` took one)."""
    return bool(rest) and rest[0].strip().isdigit()
