"""Each acceptance step kind's validation, in-process (no run, no bus, no simulator): the
typed settings it makes from a script, and each mistake with its line."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from pumhil.config import REPO_CONFIGS
from pumhil.ops.accept import KINDS, STEP_KEYS, STEP_METRICS, ScriptError, Step, load_script
from pumhil.ops.accept.kinds import Compare, DriveFault, Experiment, Move, Nodes, SoftLimit, Stop
from pumhil.ops.accept.model import Threshold


def write(tmp_path: Path, steps: str, head: str = "") -> Path:
    p = tmp_path / "script.yaml"
    p.write_text(head + "steps:\n" + textwrap.indent(textwrap.dedent(steps), "  "))
    return p


def steps(tmp_path: Path, text: str, *, sim: bool = False, head: str = "") -> list[Step]:
    return load_script(write(tmp_path, text, head), sim=sim).steps


def one(tmp_path: Path, text: str, **kw: object) -> Step:
    (s,) = steps(tmp_path, text, **kw)  # type: ignore[arg-type]
    return s


def problems(tmp_path: Path, text: str, *, sim: bool = False, head: str = "") -> list[tuple[int, str]]:
    with pytest.raises(ScriptError) as exc:
        load_script(write(tmp_path, text, head), sim=sim)
    return exc.value.problems


def has(found: list[tuple[int, str]], line: int, fragment: str) -> bool:
    return any(ln == line and fragment in msg for ln, msg in found)


# ---------------------------------------------------------------------------- the table

def test_one_table_of_kinds_with_their_keys_and_metrics():
    assert list(KINDS) == ["nodes", "move", "experiment", "soft_limit", "drive_fault", "stop",
                           "compare"]
    for name, kind in KINDS.items():
        assert kind.kind == name
        assert STEP_KEYS[name][:2] == ("name", "set")
        assert STEP_METRICS[name] is kind.metrics
        assert ("thresholds" in STEP_KEYS[name]) == bool(kind.metrics), name
    assert STEP_KEYS["experiment"] == ("name", "set", "file", "controller", "duration_s",
                                       "thresholds")
    assert {"settling_time_s", "x.rms_um"} <= set(STEP_METRICS["move"])


def test_the_commissioning_script_validates_into_typed_steps():
    s = load_script(REPO_CONFIGS / "acceptance" / "commissioning.yaml", sim=False)
    assert {st.kind for st in s.steps} == set(KINDS) - {"compare"}
    assert all(isinstance(st.prepared, KINDS[st.kind]) and st.name for st in s.steps)


def test_an_unknown_kind_or_key_names_the_known_ones(tmp_path):
    found = problems(tmp_path, "- nodse: {}\n- nodes: {listn_s: 1}\n- 7\n")
    assert has(found, 2, "unknown step 'nodse' (did you mean 'nodes'?); known: nodes, move,")
    assert has(found, 3, "unknown key 'listn_s' (did you mean 'listen_s'?); known: name, set,")
    assert has(found, 4, "a step is a one-key mapping")


# ---------------------------------------------------------------------------- thresholds

def test_thresholds_a_bare_number_is_a_maximum_and_bounds_are_checked(tmp_path):
    s = one(tmp_path, "- experiment: {file: circle-10hz, thresholds: {x.rms_um: 10, "
                      "ae_um: {min: 1, max: 2}, y.rms_um: {min: 0.5}}}\n")
    assert s.thresholds == {"x.rms_um": Threshold(hi=10.0), "ae_um": Threshold(lo=1.0, hi=2.0),
                            "y.rms_um": Threshold(lo=0.5)}
    assert s.thresholds["ae_um"].text("µm") == "1..2 µm" and not s.thresholds["ae_um"].passes(None)
    found = problems(tmp_path, """\
        - experiment:
            file: circle-10hz
            thresholds: {x.rms_um: {mx: 1}, y.rms_um: {}, ae_um: {min: 3, max: 1}, x.max_um: .inf}
        """)
    for fragment in ("unknown bound 'mx' (did you mean 'max'?)", "y.rms_um: give max: and/or min:",
                     "ae_um: min 3 is above max 1", "x.max_um: expected a finite number"):
        assert has(found, 4, fragment), (fragment, found)


def test_thresholds_only_on_the_kinds_own_metrics(tmp_path):
    found = problems(tmp_path, "- compare: {experiment: circle-10hz, metric: x.rms_um, than: pid,"
                               " thresholds: {x.rms_um: 1}}\n"
                               "- nodes: {thresholds: {settling_time_s: 1}}\n")
    assert has(found, 2, "unknown key 'thresholds'")
    assert has(found, 3, "unknown metric 'settling_time_s'; known for this step: noise_um, "
                         "heartbeat_period_ms")


# ---------------------------------------------------------------------------- nodes

def test_nodes_defaults_and_names(tmp_path):
    s = one(tmp_path, "- nodes: {}\n")
    assert isinstance(s.prepared, Nodes) and s.name == "both drives answer"
    p = s.prepared
    assert (p.listen, p.samples, p.nmt, p.state) == (0.5, 100,
                                                     ["pre_operational", "operational", "stopped"],
                                                     None)
    p = one(tmp_path, "- nodes: {listen_s: 2, samples: 7, nmt: operational, state: fault}\n").prepared
    assert (p.listen, p.samples, p.nmt, p.state) == (2.0, 7, ["operational"], ["fault"])


def test_nodes_mistakes(tmp_path):
    found = problems(tmp_path, "- nodes: {listen_s: 0.01, samples: true, nmt: [operatonal], "
                               "state: 5}\n")
    assert has(found, 2, "listen_s: must be >= 0.1, got 0.01")
    assert has(found, 2, "samples: expected an integer 1..10000")
    assert has(found, 2, "unknown nmt 'operatonal' (did you mean 'operational'?)")
    assert has(found, 2, "state: expected a name or a list of names")


# ---------------------------------------------------------------------------- move

def test_move_generates_a_point_to_point_experiment(tmp_path):
    s = one(tmp_path, "- move: {from_mm: [0.1, 0], to_mm: [0.3, 0.1], speed_mm_s: 0.5, dwell_s: 1}\n")
    p = s.prepared
    assert isinstance(p, Move) and s.name == "move to [0.3, 0.1] mm"
    assert p.segment_s == pytest.approx(0.4) and p.band_um == 2.0 and p.controller == "asmc"
    assert p.experiment.duration_s == pytest.approx(1.4)
    assert p.experiment.evaluation.start_s == pytest.approx(0.4)
    assert one(tmp_path, "- move: {to_mm: [0.001, 0]}\n").prepared.segment_s == 0.1  # the minimum


def test_move_mistakes(tmp_path):
    found = problems(tmp_path, "- move: {}\n- move: {to_mm: [1, x], speed_mm_s: 60, dwell_s: 0,"
                               " band_um: 0}\n- move: {to_mm: [12, 0]}\n")
    assert has(found, 2, "to_mm: is required ([x_mm, y_mm])")
    for fragment in ("to_mm: expected [x_mm, y_mm]", "speed_mm_s: must be <= 50",
                     "dwell_s: must be >= 0.05", "band_um: must be > 0"):
        assert has(found, 3, fragment), fragment
    assert has(found, 4, "the generated move is not possible")


# ---------------------------------------------------------------------------- experiment

def test_experiment_typed_and_named(tmp_path):
    s = one(tmp_path, "- experiment: {file: circle-10hz, controller: pid, duration_s: 0.5}\n")
    p = s.prepared
    assert isinstance(p, Experiment) and s.name == "circle-10hz pid"
    assert (p.experiment.name, p.controller, p.duration) == ("circle-10hz", "pid", 0.5)
    assert one(tmp_path, "- experiment: {file: circle-1hz}\n").prepared.duration is None


def test_an_experiment_file_next_to_the_script(tmp_path):
    src = (REPO_CONFIGS / "experiments" / "circle-10hz.yaml").read_text()
    (tmp_path / "mine.yaml").write_text(src)
    p = one(tmp_path, "- experiment: {file: mine.yaml}\n").prepared
    assert Path(p.experiment.source) == tmp_path / "mine.yaml"


def test_experiment_mistakes(tmp_path):
    found = problems(tmp_path, "- experiment: {controller: asmcc}\n"
                               "- experiment: {file: circle-10hzz, duration_s: 0}\n")
    assert has(found, 2, "file: is required")
    assert has(found, 2, "unknown controller 'asmcc' (did you mean 'asmc'?)")
    assert has(found, 3, "experiment file not found") and has(found, 3, "did you mean 'circle-10hz'")
    assert has(found, 3, "duration_s: must be > 0")


# ---------------------------------------------------------------------------- soft_limit

def test_soft_limit_lowers_the_limit_for_the_step(tmp_path):
    s = one(tmp_path, "- soft_limit: {axis: y, soft_limit_mm: -0.3, beyond_mm: 0.1, speed_mm_s: 0.5}\n")
    p = s.prepared
    assert isinstance(p, SoftLimit) and s.name == "soft limit y at -0.3 mm"
    assert (p.axis, p.soft, p.hard) == ("y", 0.3, 10.0)
    assert p.stage.limits.soft_stroke_mm == 0.3
    assert p.reasons == ["soft_limit", "stopping_distance"]
    assert p.experiment.trajectory.waypoints_mm[-1][1] == pytest.approx(-0.4)
    assert one(tmp_path, "- soft_limit: {soft_limit_mm: 0.3, expect_reason: soft_limit}\n"
               ).prepared.reasons == ["soft_limit"]


def test_soft_limit_mistakes(tmp_path):
    found = problems(tmp_path, "- soft_limit: {axis: z}\n"
                               "- soft_limit: {soft_limit_mm: 0}\n"
                               "- soft_limit: {soft_limit_mm: 9.6}\n"
                               "- soft_limit: {soft_limit_mm: 0.3, from_mm: [0.4, 0], expect_reason: [3]}\n")
    assert has(found, 2, "axis: expected x or y, got 'z'") and has(found, 2, "soft_limit_mm: is required")
    assert has(found, 3, "must be inside the stage's soft stroke ±9.5 mm and not 0")
    assert has(found, 4, "must be inside the stage's soft stroke")
    assert has(found, 5, "from_mm: the start must be inside the lowered soft limit 0.3 mm")
    assert has(found, 5, "expect_reason: 3 is no stop reason")


# ---------------------------------------------------------------------------- drive_fault

def test_drive_fault_defaults_and_the_simulators_fault(tmp_path):
    s = one(tmp_path, "- drive_fault: {axis: y, code: '0x2310'}\n")
    p = s.prepared
    assert isinstance(p, DriveFault) and s.name == "drive fault on y"
    assert (p.axis, p.at, p.code, p.real) == ("y", 0.5, 0x2310, None)
    assert p.fault == "drive_fault:axis=y,at=0.5,code=0x2310"
    assert p.reasons == ["emcy", "drive_fault"] and p.experiment.duration_s == pytest.approx(1.5)


def test_drive_fault_on_a_real_stage_waits_for_the_operator(tmp_path):
    p = one(tmp_path, "- drive_fault: {real_stage: {operator_action: press STOP, within_s: 12}}\n"
            ).prepared
    assert p.real == {"operator_action": "press STOP", "within_s": 12}
    assert p.experiment.duration_s == 12.0


def test_drive_fault_mistakes(tmp_path):
    found = problems(tmp_path, "- drive_fault: {axis: q, at_s: 61, code: 0x10000}\n"
                               "- drive_fault: {code: nope, real_stage: {within_s: 3}}\n"
                               "- drive_fault: {real_stage: {operator_action: x, whithin_s: 3}}\n")
    assert has(found, 2, "axis: expected x or y") and has(found, 2, "at_s: must be <= 60")
    assert has(found, 2, "code: expected an EMCY code 0x0001..0xFFFF, got 65536")
    assert has(found, 3, "code: expected an EMCY code") and has(found, 3, "real_stage: expected {operator_action")
    assert has(found, 4, "real_stage: unknown key 'whithin_s' (did you mean 'within_s'?)")


# ---------------------------------------------------------------------------- stop

def test_stop_defaults_to_a_sine_long_enough(tmp_path):
    s = one(tmp_path, "- stop: {after_s: 2}\n")
    p = s.prepared
    assert isinstance(p, Stop) and s.name == "operator stop after 2 s"
    assert p.after == 2.0 and p.experiment.duration_s == 7.0 and p.controller == "asmc"
    assert one(tmp_path, "- stop: {file: circle-1hz}\n").prepared.experiment.name == "circle-1hz"


def test_stop_mistakes(tmp_path):
    found = problems(tmp_path, "- stop: {after_s: 0.01, controller: pidd}\n"
                               "- stop: {set: [limits.soft_stroke_mm=99]}\n")
    assert has(found, 2, "after_s: must be >= 0.05") and has(found, 2, "unknown controller 'pidd'")
    assert has(found, 3, "steps[2] (stop): --set limits.soft_stroke_mm=99")


# ---------------------------------------------------------------------------- compare

def test_compare_typed_and_named(tmp_path):
    s = one(tmp_path, "- compare: {experiment: circle-10hz, metric: ae_um, better: asmc, "
                      "than: [pid, smc_eso], margin: 0.1}\n")
    p = s.prepared
    assert isinstance(p, Compare)
    assert s.name == "circle-10hz: asmc better than pid, smc_eso in ae_um"
    assert (p.metric, p.better, p.than, p.margin, p.duration) == ("ae_um", "asmc",
                                                                  ["pid", "smc_eso"], 0.1, None)
    assert one(tmp_path, "- compare: {experiment: circle-1hz, metric: x.rms_um, than: pid}\n"
               ).prepared.than == ["pid"]


def test_compare_mistakes(tmp_path):
    found = problems(tmp_path, "- compare: {}\n"
                               "- compare: {experiment: circle-10hz, metric: x.rms, than: [asmc, pidd],"
                               " margin: 1}\n")
    for key in ("experiment", "metric", "than"):
        assert has(found, 2, f"{key}: is required")
    assert has(found, 3, "unknown metric 'x.rms' (did you mean 'x.rms_um'?)")
    assert has(found, 3, "'asmc' is compared with itself") and has(found, 3, "unknown controller 'pidd'")
    assert has(found, 3, "margin: must be <= 0.99")


# ---------------------------------------------------------------------------- the script

def test_script_settings_and_step_overrides(tmp_path):
    head = "description: d\nset: {loop.ramp_down_s: 0.05}\nsim: {lockstep: true}\n"
    (s,) = steps(tmp_path, "- nodes: {set: [loop.period_s=0.001]}\n", head=head)
    assert s.overrides == ["loop.ramp_down_s=0.05", "loop.period_s=0.001"]
    script = load_script(write(tmp_path, "- nodes: {}\n", head), sim=True, lockstep=False)
    assert (script.description, script.lockstep) == ("d", False)


def test_select_by_number_name_or_kind(tmp_path):
    p = write(tmp_path, "- nodes: {}\n- stop: {name: halt}\n- experiment: {file: circle-1hz}\n")
    status = [s.status for s in load_script(p, sim=False, select=["1", "halt"]).steps]
    assert status == ["not run", "not run", "deselected"]
    with pytest.raises(ScriptError, match="no step matches"):
        load_script(p, sim=False, select=["nothing"])


# ---------------------------------------------------------------------------- fixed on the way


def test_expect_reason_must_name_stop_reasons(tmp_path):
    found = problems(tmp_path, """\
        - drive_fault: {axis: x, expect_reason: 5}
        - soft_limit: {axis: x, soft_limit_mm: 0.2, expect_reason: [soft_limt]}
        """)
    assert has(found, 2, "expect_reason: expected a reason name or a list")
    assert has(found, 3, "'soft_limt' is no stop reason") and any("soft_limit" in m for _, m in found)


def test_a_real_stage_time_must_be_seconds(tmp_path):
    found = problems(tmp_path, """\
        - drive_fault: {axis: x, real_stage: {operator_action: press the e-stop, within_s: soon}}
        """)
    assert any("real_stage.within_s: expected seconds" in m and "soon" in m for _, m in found)


def test_than_as_one_name_is_named_whole(tmp_path):
    s = one(tmp_path, """\
        - compare: {experiment: circle-10hz, metric: x.rms_um, better: asmc, than: pid}
        """)
    assert s.name.endswith("asmc better than pid in x.rms_um")
