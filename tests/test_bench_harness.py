"""The benchmark harness: the grid's order and the one table printer's layout."""

from __future__ import annotations

import pytest

from fgloc.bench.harness import Col, grid, table


def test_grid_simulates_each_scenario_once_and_runs_methods_in_order() -> None:
    simulated: list[tuple[str, int]] = []

    def simulate(profile: str, seed: int) -> str:
        simulated.append((profile, seed))
        return f"{profile}{seed}"

    cells = list(grid(["a", "b"], [1, 2], ["m", "n"], simulate, lambda m, sim: m + sim))
    assert simulated == [("a", 1), ("a", 2), ("b", 1), ("b", 2)]
    assert [c.result for c in cells] == ["ma1", "na1", "ma2", "na2", "mb1", "nb1", "mb2", "nb2"]
    assert (cells[5].profile, cells[5].seed, cells[5].method) == ("b", 1, "n")


def test_table_lays_out_fixed_width_columns_with_groups_rule_and_dashes() -> None:
    columns = [
        Col("method", 8, align="<"),
        Col("med", 6, ".2f", group="static"),
        Col("p90", 6, ".2f", group="static"),
        Col("in95", 6, lambda v: f"{100 * v:.0f}%", before=" "),
    ]
    text = table(columns, [["a", 0.123, None, 0.951]], title=["T"], notes=["n"])
    assert text.splitlines() == [
        "T",
        "        -- static --",
        "method     med   p90   in95",
        "-" * 27,
        "a         0.12     -    95%",
        "n",
    ]


def test_table_without_rule_and_as_markdown() -> None:
    assert table([Col("x", 4)], [[1]], rule=False) == "   x\n   1"
    md = table([Col("a"), Col("b")], [["1", None]], markdown=True)
    assert md.splitlines() == ["| a | b |", "|---|---|", "| 1 | - |"]


def test_table_rejects_a_row_of_the_wrong_length() -> None:
    with pytest.raises(ValueError, match="2 values for 1 columns"):
        table([Col("x", 4)], [[1, 2]])
