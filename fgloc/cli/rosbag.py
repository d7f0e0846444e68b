"""`fgloc import rosbag`: a thin typer layer over `fgloc.io.rosbag`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgloc.cli.common import CheckedConfigOpt
from fgloc.core.errors import ConfigError


def import_rosbag_cmd(
    bag: Annotated[
        Path, typer.Argument(metavar="BAG", help="a ROS 1 .bag, a ROS 2 bag folder or a .mcap")
    ],
    map_file: Annotated[
        Path | None,
        typer.Option("--map", help="which topic becomes which record (YAML; docs/rosbag.md)"),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="output folder")] = None,
    list_topics: Annotated[
        bool,
        typer.Option("--list", help="print each topic's type and first message's fields, and stop"),
    ] = False,
    strict: Annotated[
        bool, typer.Option("--strict", help="the first bad message is an error")
    ] = False,
    config: CheckedConfigOpt = None,
) -> None:
    """ROS 1 and ROS 2 bags (and MCAP) into DIR/log.jsonl.gz (and DIR/truth.jsonl.gz for the
    map's truth topics), by a map from topics and message fields to records; no ROS install."""
    from fgloc.core.config import load_config
    from fgloc.io.rosbag import import_rosbag
    from fgloc.io.rosmap import read_bag_map
    from fgloc.io.rosread import describe_bag

    cfg = load_config(config)  # the plausibility bands a record must meet (`limits`)
    bag_map = None if map_file is None else read_bag_map(map_file)
    if list_topics:
        typer.echo(describe_bag(bag, None if bag_map is None else bag_map.types))
        return
    if bag_map is None or out is None:
        raise ConfigError("import rosbag needs --map MAP.yaml and --out DIR (or --list)")
    typer.echo(import_rosbag(bag, bag_map, out, strict=strict, limits=cfg.limits).summary())
