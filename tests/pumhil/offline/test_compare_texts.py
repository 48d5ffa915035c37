"""What ``pumhil compare`` prints: the tables it shows for any experiment, and the ranking
sentence computed from the numbers next to it (issue 14)."""

from __future__ import annotations

import io

from rich.console import Console

from pumhil.offline import tables


def _m(x_rms, x_max, y_rms, y_max, ae, paper=None, diverged=False) -> dict:
    return {"x": {"rms_um": x_rms, "max_um": x_max}, "y": {"rms_um": y_rms, "max_um": y_max},
            "ae_um": ae, "diverged": diverged, "paper": paper}


def _p(x_rms, x_max, y_rms=None, y_max=None) -> dict:
    y = None if y_rms is None else {"rms_um": y_rms, "max_um": y_max}
    return {"x": {"rms_um": x_rms, "max_um": x_max}, "y": y, "ae_um": None}


#: ``pumhil compare -e configs/examples/csv-path.yaml --json``'s numbers (SMC-ESO beats ASMC
#: on X's RMS), a circle where the ranking holds, and a triangle whose Y (not in Table 2)
#: breaks it.
DOC = {
    "csv-path": {
        "pid": _m(14.08, 18.07, 10.91, 13.30, 17.69),
        "smc_eso": _m(1.05, 7.78, 0.94, 6.57, 0.73),
        "asmc": _m(1.71, 7.49, 0.65, 4.49, 1.43),
    },
    "circle-1hz": {
        "pid": _m(20.0, 40.0, 15.0, 30.0, 25.0, _p(21.95, 42.77, 15.46, 30.13)),
        "smc_eso": _m(4.0, 9.0, 3.0, 8.0, 5.0, _p(4.23, 9.12, 3.92, 8.65)),
        "asmc": _m(2.5, 6.0, 2.0, 5.0, 3.0, _p(2.59, 6.33, 2.37, 5.78)),
    },
    "triangle-1hz": {
        "pid": _m(30.0, 60.0, 0.1, 0.3, 30.0, _p(35.0, 70.0)),
        "smc_eso": _m(6.0, 20.0, 0.5, 0.9, 6.0, _p(7.0, 25.0)),
        "asmc": _m(5.0, 22.0, 0.9, 1.2, 5.0, _p(5.5, 21.0)),
    },
}


def render(doc: dict) -> str:
    console = Console(width=200, record=True, file=io.StringIO())
    tables.print_tables(doc, console)
    return console.export_text()


def test_an_experiment_outside_the_paper_s_tables_gets_a_table_of_ours():
    text = render({"csv-path": DOC["csv-path"]})
    assert "Other experiments and controllers: ours" in text
    for row in ("│ csv-path   │ SMC-ESO    │  1.05 │  7.78 │", "│ csv-path   │ ASMC       │  1.71 │"):
        assert row in text, text
    # a paper experiment stays in its own table, not in the others'
    assert tables.others_table({"circle-1hz": DOC["circle-1hz"]}) is None


def test_the_ranking_is_computed_per_axis_and_metric_and_names_where_it_fails():
    n, notes = tables.ranking(DOC)
    # csv-path: X, Y x μe, Me; circle-1hz: X, Y x 2; triangle-1hz: X only (Table 2) x 2
    assert n == 4 + 4 + 2
    assert notes == [
        "csv-path X μe: SMC-ESO 1.05 < ASMC 1.71 < PID 14.08 µm",
        "triangle-1hz X Me: SMC-ESO 20.00 < ASMC 22.00 < PID 60.00 µm "
        "(paper: ASMC 21.00 < SMC-ESO 25.00 < PID 70.00)",
    ]
    text = render(DOC)
    assert "holds in every experiment" not in text
    assert "Ranking ASMC < SMC-ESO < PID holds in 8 of 10 cases" in text
    assert "csv-path X μe: SMC-ESO 1.05 < ASMC 1.71 < PID 14.08 µm" in text


def test_the_ranking_says_it_holds_only_when_it_does():
    text = render({"circle-1hz": DOC["circle-1hz"]})
    assert "Ranking ASMC < SMC-ESO < PID holds in every experiment, axis and metric above " \
           "(μe and Me, 4 cases)." in " ".join(text.split("\n"))
    # without all three of the paper's controllers there is nothing to rank
    assert tables.ranking_text({"csv-path": {"asmc": DOC["csv-path"]["asmc"]}}) == []
