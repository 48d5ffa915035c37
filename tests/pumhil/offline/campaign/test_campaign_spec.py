"""A campaign file validated at the edge: every bad key or value is one error naming the file,
the key and the value (exit 2 through the CLI), before any simulation; the draws and the
expansion into runs as pure functions."""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest
from procs import ROOT

from pumhil.config.schema import ConfigError
from pumhil.offline.campaign import draws as dr
from pumhil.offline.campaign.plan import plan, points
from pumhil.offline.campaign.spec import Distribution, MonteCarlo, load_campaign, normal_mass
from pumhil.protocol.timing import lockstep_latency_s

EXAMPLE = ROOT / "configs" / "campaigns" / "robustness-10hz.yaml"
BASE = "experiments: [circle-10hz]\ncontrollers: [pid]\nduration_s: 2.1\n"


def write(tmp_path, text: str, name: str = "c.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_the_shipped_example_is_valid_and_has_the_runs_its_comment_says():
    spec = load_campaign(EXAMPLE)
    p = plan(spec)
    assert len(p.runs) == 3 * 2 * 3 * 12 * 2 == 432
    assert spec.varied_keys == ("controllers.feedback.bandwidth_hz.x", "truth.plant.x.b0_factor",
                                "truth.plant.y.b0_factor")


BAD = [
    # (spec text, the key the message names, a piece of the message)
    (BASE + "controlers: [asmc]\n", "controlers", "did you mean 'controllers'"),
    (BASE + "grid: {controllers.feedback.bandwith_hz.x: [80.0]}\n", "grid.controllers.feedback.bandwith_hz.x",
     "did you mean 'bandwidth_hz'"),
    (BASE + "grid: {controllers.feedback.bandwidth_hz.x: [80.0, -5.0]}\n", "grid.controllers.feedback.bandwidth_hz.x",
     "-5.0"),
    (BASE + "grid: {controllers.feedback.bandwidth_hz.x: []}\n", "grid.controllers.feedback.bandwidth_hz.x",
     "non-empty"),
    (BASE + "set: {limits.command_v: 11.0}\n", "set.limits.command_v", "must be <= 10"),
    (BASE + "grid: {truth.plant.x.b0_factor: [0.5, -0.1]}\n", "grid.truth.plant.x.b0_factor", "-0.1"),
    (BASE + "grid: {truth.plant.x.b0_fctor: [0.5]}\n", "grid.truth.plant.x.b0_fctor", "did you mean 'b0_factor'"),
    (BASE + "monte_carlo: {n: 3, vary: {truth.plant.x.b0_factor: {dist: uniform, min: 0.5}}}\n",
     "monte_carlo.vary.truth.plant.x.b0_factor.max", "missing"),
    (BASE + "monte_carlo: {n: 3, vary: {truth.plant.x.b0_factor: {dist: uniform, min: 0.5, max: 0.4}}}\n",
     "monte_carlo.vary.truth.plant.x.b0_factor.max", "above min"),
    (BASE + "monte_carlo: {n: 3, vary: {truth.plant.x.b0_factor: {dist: normal, mean: 0.5, std: 0.01, min: 0.9, "
     "max: 1.0}}}\n", "monte_carlo.vary.truth.plant.x.b0_factor.min", "do not fit"),
    (BASE + "monte_carlo: {n: 3, vary: {truth.plant.x.b0_factor: {dist: gauss, mean: 0.5, std: 0.1}}}\n",
     "monte_carlo.vary.truth.plant.x.b0_factor.dist", "expected one of uniform, normal, got 'gauss'"),
    (BASE + "monte_carlo: {n: 0, vary: {}}\n", "monte_carlo.n", ">= 1"),
    (BASE + "monte_carlo: {n: 4, vary: {truth.plant.x.b0_factor: {dist: uniform, min: -1.0, max: 0.1}}}\n",
     "monte_carlo.vary.truth.plant.x.b0_factor", "must be > 0"),
    (BASE + "latency_us: [50, 1200]\n", "latency_us[1]", "within one control period"),
    (BASE + "latency_us: [canbus]\n", "latency_us[0]", "bus or stage"),
    (BASE + "latency_us: [[565, 660, 1]]\n", "latency_us[0]", "[X, Y]"),
    (BASE + "seeds: [0, -1]\n", "seeds[1]", "integer >= 0"),
    (BASE + "seeds: [1, 1]\n", "seeds", "twice"),
    (BASE + "seeds: 2\ngrid: {simulation.seed: [3]}\n", "grid.simulation.seed", "vary it there"),
    (BASE + "set: {truth.encoder.noise_um: 0.0}\ngrid: {truth.encoder.noise_um: [0.1]}\n",
     "grid.truth.encoder.noise_um", "each key in one place"),
    ("experiments: [circle-10hz]\nduration_s: 1.5\n", "duration_s", "before its evaluation"),
    (BASE.replace("[pid]", "[asmcc]"), "controllers", "did you mean"),
    (BASE.replace("circle-10hz", "circle-11hz"), "experiments[0]", "did you mean 'circle-1hz'"),
    ("experiments: []\n", "experiments", "at least one"),
]


@pytest.mark.parametrize("text,key,piece", BAD, ids=[b[1] or b[2] for b in BAD])
def test_a_bad_campaign_names_the_file_the_key_and_the_value(tmp_path, text, key, piece):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        plan(load_campaign(p))
    msg = str(info.value)
    assert piece in msg
    if key:
        assert msg.startswith(f"{p}: {key}: "), msg
    assert msg.startswith(str(p))


def test_a_bad_campaign_through_the_cli_is_exit_2_and_writes_nothing(tmp_path, capsys):
    from pumhil.cli import main

    p = write(tmp_path, BASE + "grid: {controllers.feedback.bandwidth_hz.x: [80.0, -5.0]}\n")
    out = tmp_path / "out"
    assert main(["campaign", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{p}: grid.controllers.feedback.bandwidth_hz.x: -5.0" in err
    assert not out.exists()


def test_normal_mass_by_hand():
    assert normal_mass(0.0, 1.0, None, None) == pytest.approx(1.0)
    assert normal_mass(0.0, 1.0, None, 0.0) == pytest.approx(0.5)
    assert normal_mass(0.0, 1.0, -1.0, 1.0) == pytest.approx(0.682689492, abs=1e-9)
    assert normal_mass(5.0, 2.0, 7.0, None) == pytest.approx(0.158655254, abs=1e-9)


def test_draws_respect_their_bounds_and_are_each_keys_own_stream():
    u = Distribution(dist="uniform", min=0.4, max=1.0)
    n = Distribution(dist="normal", mean=0.8, std=0.1, min=0.7, max=0.85)
    one = dr.draws(MonteCarlo(n=2000, seed=3, vary={"a": u}))
    two = dr.draws(MonteCarlo(n=2000, seed=3, vary={"b": n, "a": u}))
    a = np.array([d["a"] for d in one])
    assert [d["a"] for d in two] == list(a)  # adding key b changes nothing of a
    assert a.min() >= 0.4 and a.max() < 1.0 and abs(a.mean() - 0.7) < 0.02
    b = np.array([d["b"] for d in two])
    assert b.min() >= 0.7 and b.max() <= 0.85
    # truncated normal on [-1 sigma, +0.5 sigma]: its mean is mu + sigma (phi(-1) - phi(0.5)) / mass
    phi = lambda z: math.exp(-z * z / 2) / math.sqrt(2 * math.pi)
    want = 0.8 + 0.1 * (phi(-1.0) - phi(0.5)) / normal_mass(0.0, 1.0, -1.0, 0.5)
    assert b.mean() == pytest.approx(want, abs=0.003)
    assert dr.draws(MonteCarlo(n=5, seed=4, vary={"a": u})) != dr.draws(MonteCarlo(n=5, seed=3, vary={"a": u}))


def test_points_are_every_grid_combination_with_every_draw_the_last_key_fastest(tmp_path):
    p = write(tmp_path, BASE + textwrap.dedent("""\
        grid:
          controllers.feedback.bandwidth_hz.x: [60.0, 80.0]
          controllers.feedback.beta.x: [0.001, 0.002, 0.003]
        monte_carlo: {n: 2, vary: {truth.plant.x.b0_factor: {dist: uniform, min: 0.5, max: 0.9}}}
        """))
    pts = points(load_campaign(p))
    assert len(pts) == 12
    assert [(s, d["controllers.feedback.bandwidth_hz.x"], d["controllers.feedback.beta.x"]) for s, d in pts[:4]] == \
        [(0, 60.0, 0.001), (1, 60.0, 0.001), (0, 60.0, 0.002), (1, 60.0, 0.002)]
    draw0 = {d["truth.plant.x.b0_factor"] for s, d in pts if s == 0}
    assert len(draw0) == 1  # the same draw at every grid point


def test_a_runs_configs_carry_its_values_and_its_latency(tmp_path):
    p = write(tmp_path, """\
        experiments: [circle-10hz]
        controllers: [pid, asmc]
        seeds: [4, 5]
        latency_us: [[565, 660], bus, stage, 300]
        set: {loop.host_time_s: 0.0002}
        grid: {controllers.feedback.bandwidth_hz.y: [70.0]}
        monte_carlo: {n: 1, vary: {truth.plant.y.b0_factor: {dist: uniform, min: 0.7, max: 0.9}}}
        """)
    pl = plan(load_campaign(p))
    assert len(pl.runs) == 4 * 2 * 2
    assert [r.controller for r in pl.runs[:4]] == ["pid", "asmc", "pid", "asmc"]
    assert [r.seed for r in pl.runs[:4]] == [4, 4, 5, 5]
    for run, task in zip(pl.runs, pl.tasks):
        assert task.stage.controllers.feedback.bandwidth_hz.y == 70.0
        assert task.stage.loop.host_time_s == 0.0002
        assert task.truth.plant.y.b0_factor == run.params["truth.plant.y.b0_factor"]
        assert 0.7 <= task.truth.plant.y.b0_factor < 0.9
        assert task.seed == run.seed and task.controller == run.controller
    by_lat = {r.latency: (r, t) for r, t in zip(pl.runs, pl.tasks)}
    assert set(by_lat) == {"565,660", "bus", "stage", "300"}
    assert by_lat["565,660"][1].latency_s == (565e-6, 660e-6)
    assert by_lat["300"][1].latency_s == 300e-6
    bus_run, bus_task = by_lat["bus"]
    want = lockstep_latency_s(bus_task.stage)  # from the run's own stage: host time 200 µs
    assert bus_task.bus is not None and bus_task.latency_s is None
    assert (bus_run.latency_x_us, bus_run.latency_y_us) == (round(want[0] * 1e6), round(want[1] * 1e6))
    assert by_lat["stage"][0].latency_x_us == pytest.approx(bus_task.stage.simulation.latency_s * 1e6)


def test_an_experiment_file_is_relative_to_the_campaign_file(tmp_path):
    (tmp_path / "exps").mkdir()
    src = (ROOT / "configs" / "experiments" / "circle-5hz.yaml").read_text()
    (tmp_path / "exps" / "mine.yaml").write_text(src)
    p = write(tmp_path, "experiments: [exps/mine.yaml]\ncontrollers: [pid]\n")
    pl = plan(load_campaign(p))
    assert [r.experiment for r in pl.runs] == ["mine"]


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "campaigns").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_campaign_is_valid(path):
    assert plan(load_campaign(path)).runs
