"""Bad inputs through ``pumhil run``: a clear message naming the file, the key and the value,
exit code 2, and not one frame from the host on the bus.

The input rules (pumhil/config/inputs.py) are here too, each with a real file: duplicate keys, YAML
1.2 numbers, alias bombs, size limits, binary and non-UTF-8 files, a directory and a FIFO
given as a file, ``--set`` values, CSV paths' bounds and the simulator's truth file; and the
same rules through ``pumhil accept``, ``pumhil compare``, ``pumhil check --sim`` and
``python -m firmware_sim --check``.

A simulator runs with a separate socketcand client listening; every case is a ``pumhil run``
against that bus (so a case that slipped through would start the drives there). The cases run
concurrently: each is a process that should exit within a second. The loader-level versions of
some cases are in test_config.py; here it is the whole command line.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from procs import ROOT, Listener, SimServer, env, pumhil

pytestmark = [pytest.mark.timeout(90), pytest.mark.usefixtures("no_leftover_processes")]

HOST_IDS = {0x000, 0x080, 0x201, 0x202}  # NMT, SYNC, RPDO1 x/y: what the host sends
STAGE = yaml.safe_load((ROOT / "configs" / "stage.yaml").read_text())


def stage_file(tmp: Path, name: str, mutate) -> Path:
    data = yaml.safe_load((ROOT / "configs" / "stage.yaml").read_text())
    mutate(data)
    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def exp_file(tmp: Path, name: str, text: str) -> Path:
    p = tmp / f"{name}.yaml"
    p.write_text(text)
    return p


def set_(d: dict, path: str, value) -> None:
    keys = path.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    d[keys[-1]] = value


STAGE_TEXT = (ROOT / "configs" / "stage.yaml").read_text()
TRUTH_TEXT = (ROOT / "firmware_sim" / "truth.yaml").read_text()


def alias_bomb(levels: int = 9) -> str:
    """A flow mapping that expands to 10**levels values (the "billion laughs")."""
    parts = ["l0: &l0 [" + ", ".join(["lol"] * 10) + "]"]
    parts += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]" for i in range(1, levels)]
    return "{" + ", ".join(parts) + "}"


def stage_text(tmp: Path, name: str, text: str | bytes) -> Path:
    p = tmp / f"{name}.yaml"
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def stage_without(key: str) -> str:
    """The stage file's YAML without its top-level ``key`` (for a block written by hand)."""
    data = yaml.safe_load(STAGE_TEXT)
    del data[key]
    return yaml.safe_dump(data, sort_keys=False)


def line_of(text: str, pattern: str, nth: int = 0) -> int:
    return [i + 1 for i, ln in enumerate(text.splitlines()) if re.match(pattern, ln)][nth]


def fifo(tmp: Path, name: str) -> Path:
    p = tmp / name
    os.mkfifo(p)
    return p


def input_cases(tmp: Path) -> list[tuple]:
    """The input rules' cases: (what, pumhil run args, fragments, [fragments that must be absent])."""
    out: list[tuple] = []
    circle = "duration_s: 2\nevaluation: {start_s: 1}\ntrajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 1}\n"

    def stage(what, text, fragments, *extra):
        p = stage_text(tmp, what.replace(" ", "-"), text)
        out.append((what, ["circle-10hz", "--stage", str(p), *extra], [str(p), *fragments]))

    dup = STAGE_TEXT + "\nlimits:\n  velocity_mm_s: 50.0\n"
    first, second = line_of(dup, r"limits:"), line_of(dup, r"limits:", 1)
    stage("duplicate key", dup, [f":{second}: duplicate key 'limits' (first at line {first})"])
    nested = STAGE_TEXT.replace("\nlimits:\n", "\nlimits:\n  velocity_mm_s: 50.0\n", 1)
    stage("duplicate nested key", nested, ["duplicate key 'velocity_mm_s' (first at line"])
    stage("YAML 1.2 number in a file", stage_without("loop") + "loop: {period_s: 1E-5}\n",
          ["loop.period_s", "must be >= 0.0002, got 1e-05"])
    bomb = alias_bomb()
    stage("alias bomb under bus.kwargs", stage_without("bus") + f"bus:\n  kwargs: {bomb}\n",
          ["more than 100000 values once aliases are expanded (the limit)"])
    stage("alias bomb in a numeric field",
          stage_without("limits") + f"limits:\n  velocity_mm_s: {bomb}\n",
          ["more than 100000 values", "(the limit)"])
    stage("alias bomb under an unknown key, with --set", STAGE_TEXT + f"\nzzz: {bomb}\n",
          ["more than 100000 values", "(the limit)"], "--set", "limits.velocity_mm_s=50")
    stage("recursive alias", STAGE_TEXT + "\nzzz: &r [*r]\n", ["recursive"])
    stage("nested too deep", STAGE_TEXT + "\nzzz: " + "[" * 150 + "]" * 150 + "\n",
          ["nested more than 100 levels deep (the limit)"])
    stage("too large", STAGE_TEXT + "#" * 1_100_000 + "\n", ["larger than the limit of 1 MB"])
    nul = STAGE_TEXT.encode().replace(b"\nlimits:", b"\nlim\0its:", 1)
    stage("binary file", nul, [f":{line_of(STAGE_TEXT, r'limits:')}: a binary file, not text"])
    stage("not UTF-8", STAGE_TEXT.encode() + b"# caf\xe9\n",
          [f":{len(STAGE_TEXT.splitlines()) + 1}: not UTF-8 text (byte 0xe9)"])
    d = tmp / "a-directory.yaml"
    d.mkdir()
    out.append(("a directory as the stage", ["circle-10hz", "--stage", str(d)],
                [str(d), "not a regular file (a directory)"]))
    f = fifo(tmp, "stage-fifo.yaml")
    out.append(("a FIFO as the stage", ["circle-10hz", "--stage", str(f)], [str(f), "a FIFO"]))
    f = fifo(tmp, "experiment-fifo.yaml")
    out.append(("a FIFO as the experiment", [str(f)], [str(f), "a FIFO"]))
    p = exp_file(tmp, "duplicate-in-experiment", circle + "duration_s: 3\n")
    out.append(("duplicate key in an experiment", [str(p)],
                [f"{p}:4: duplicate key 'duration_s' (first at line 1)"]))
    p = exp_file(tmp, "too-long", circle.replace("duration_s: 2", "duration_s: 4000"))
    out.append(("experiment longer than the limit", [str(p)], [str(p), "duration_s", "must be <= 3600"]))

    # --set: the same loader, and the blame on the --set
    out.append(("--set wrong type", ["circle-10hz", "--set", "limits.velocity_mm_s=fast"],
                [("--set limits.velocity_mm_s=fast: limits.velocity_mm_s: expected a finite "
                  "number, got 'fast'")], ["stage.yaml"]))
    out.append(("--set YAML 1.2 number", ["circle-10hz", "--set", "loop.period_s=1e-5"],
                ["--set loop.period_s=1e-5", "must be >= 0.0002, got 1e-05"], ["stage.yaml"]))
    out.append(("--set malformed value", ["circle-10hz", "--set", "loop.period_s=[1,"],
                ["--set loop.period_s=[1,", "malformed YAML"], ["stage.yaml"]))
    out.append(("--set alias bomb", ["circle-10hz", "--set", f"bus.kwargs={bomb}"],
                ["--set bus.kwargs=", "more than 100000 values", "(the limit)"], ["stage.yaml"]))
    out.append(("--set nested element", ["circle-10hz", "--set",
                                         "controllers.asmc.gamma_y=[10, -1, 1000, 10]"],
                ["--set controllers.asmc.gamma_y=[10, -1, 1000, 10]: controllers.asmc.gamma_y[1]",
                 ">= 0"], ["stage.yaml"]))

    # CSV paths: bounded rows and time span, checked while reading
    def csv_case(what, name, fragments, content=None):
        c = tmp / name
        if content is not None:
            c.write_text(content)
        e = exp_file(tmp, what.replace(" ", "-"), "duration_s: 4\nevaluation: {start_s: 1}\n"
                     f"trajectory: {{kind: csv, path: {name}}}\n")
        out.append((what, [str(e)], [str(e), "trajectory.path", str(c), *fragments]))

    csv_case("CSV spanning 1e9 s", "span.csv", ["line 3", "beyond the limit of 3600 s"],
             "t_s,x_mm,y_mm\n0,0,0\n1e9,0,0\n")
    rows = tmp / "rows.csv"
    with rows.open("w") as fh:
        fh.write("t_s,x_mm,y_mm\n")
        fh.writelines(f"{i / 1000},0,0\n" for i in range(1_000_001))
    csv_case("CSV with more than 1e6 rows", "rows.csv",
             ["line 1000002", "more than 1000000 samples (the limit of a CSV path)"])
    fifo(tmp, "fifo.csv")
    csv_case("a FIFO as the CSV", "fifo.csv", ["a FIFO"])
    (tmp / "binary.csv").write_bytes(b"t_s,x_mm,y_mm\n0,0,0\n\0\x01\x02\n")
    csv_case("a binary CSV", "binary.csv", ["line 3", "binary"])
    (tmp / "latin1.csv").write_bytes(b"# caf\xe9\nt_s,x_mm,y_mm\n0,0,0\n1,0,0\n")
    csv_case("a non-UTF-8 CSV", "latin1.csv", ["not UTF-8"])

    # the simulator's truth file (validated by python -m firmware_sim --check)
    def truth_case(what, path, fragments):
        out.append((what, ["circle-10hz", "--sim", "--set", f"simulation.truth={path}"],
                    ["simulation.truth", str(path), *fragments]))

    truth_case("missing truth file", tmp / "no-truth.yaml", ["file not found"])
    t = tmp / "dup-truth.yaml"
    t.write_text(TRUTH_TEXT + "\nplant: {}\n")
    truth_case("duplicate key in the truth", t,
               [(f":{line_of(t.read_text(), r'plant:', 1)}: duplicate key 'plant' (first at "
                 f"line {line_of(TRUTH_TEXT, r'plant:')})")])
    t = tmp / "bad-truth.yaml"
    t.write_text(re.sub(r"(?m)^(\s*substeps_per_ms:)[^\n]*$", r"\g<1> many", TRUTH_TEXT))
    truth_case("invalid value in the truth", t, ["plant.substeps_per_ms", "many"])
    t = tmp / "bomb-truth.yaml"
    t.write_text(TRUTH_TEXT + f"\nzzz: {bomb}\n")
    truth_case("alias bomb in the truth", t, ["more than 100000 values", "(the limit)"])
    truth_case("a FIFO as the truth", fifo(tmp, "truth-fifo.yaml"), ["a FIFO"])
    truth_case("a directory as the truth", d, ["a directory"])
    f = fifo(tmp, "faults-fifo.yaml")
    out.append(("a FIFO as the fault file", ["circle-10hz", "--sim", "--sim-faults", str(f)],
                ["--sim-faults", str(f), "a FIFO"]))
    return out


def cases(tmp: Path) -> list[tuple[str, list[str], list[str]]]:
    """(what, pumhil run args, fragments the message must hold)."""
    circle = "duration_s: 2\nevaluation: {start_s: 1}\ntrajectory: "
    malformed = tmp / "malformed.yaml"
    malformed.write_text("axes:\n  x: {node_id: 1\n  y: 2\n")
    out = []

    def stage_case(what, path, value, fragments, raw=None):
        p = stage_file(tmp, what.replace(" ", "-"), lambda d: set_(d, path, value))
        if raw is not None:  # text the YAML dumper would not write (.nan, .inf, units)
            p.write_text(p.read_text() + raw)
        out.append((what, ["circle-10hz", "--stage", str(p)], [str(p), *fragments]))

    out.append(("malformed YAML", ["circle-10hz", "--stage", str(malformed)],
                [f"{malformed}:3: malformed YAML"]))
    stage_case("unknown key", "limits.soft_strok_mm", 9.0,
               ["limits.soft_strok_mm", "did you mean 'soft_stroke_mm'"])
    stage_case("wrong type", "limits.velocity_mm_s", "fast",
               ["limits.velocity_mm_s", "expected a finite number, got 'fast'"])
    stage_case("a unit in the value", "limits.soft_stroke_mm", "9.5 mm",
               ["limits.soft_stroke_mm", "'9.5 mm'"])
    stage_case("NaN", "limits.following_error_mm", float("nan"),
               ["limits.following_error_mm", "got nan"])
    stage_case("infinity", "limits.velocity_mm_s", float("inf"),
               ["limits.velocity_mm_s", "got inf"])
    stage_case("not Hurwitz", "controllers.feedback.k1", {"x": -628.0, "y": 502.0},
               ["controllers.feedback.k1.x", "Hurwitz", "-628"])
    stage_case("negative adaptation rate", "controllers.asmc.gamma_y", [10.0, -10.0, 1000.0, 10.0],
               ["controllers.asmc.gamma_y[1]", ">= 0", "-10"])
    stage_case("node id used twice", "axes.y.node_id", 1,
               ["axes.y.node_id", "used twice"])
    for what, traj, frags in (
            ("beyond the stroke", "{kind: circle, amplitude_mm: 6, frequency_hz: 0.2}", ["position"]),
            ("beyond the velocity", "{kind: circle, amplitude_mm: 1, frequency_hz: 20}", ["velocity"]),
            ("beyond the acceleration", "{kind: triangle, frequency_hz: 2, corner_blend_s: 0.001}",
             ["acceleration"])):
        p = exp_file(tmp, what.replace(" ", "-"), circle + traj + "\n")
        out.append((what, [str(p)], [str(p), "trajectory", *frags, "axis ", "at t = "]))
    p = exp_file(tmp, "nan-duration", "duration_s: .nan\nevaluation: {start_s: 1}\n"
                 "trajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 1}\n")
    out.append(("NaN in an experiment", [str(p)], [str(p), "duration_s", "nan"]))
    out.append(("unknown controller", ["circle-10hz", "--controller", "asmcc"],
                ["--controller", "asmcc", "did you mean 'asmc'"]))
    out.append(("unknown experiment", ["circle-10hzz"], ["circle-10hzz", "file not found"]))
    out.append(("bad --set value", ["circle-10hz", "--set", "loop.period_s=-1"],
                ["--set loop.period_s=-1: loop.period_s", "-1"]))
    out.append(("bad simulator fault", ["circle-10hz", "--sim", "--sim-fault", "drop:frme=tpdo,at=1"],
                ["--sim-fault", "frme", "did you mean 'frame'"]))
    out.append(("bad host fault", ["circle-10hz", "--host-fault", "send_eror:after=1"],
                ["--host-fault", "send_eror", "did you mean 'send_error'"]))
    return out


def test_every_bad_input_exits_2_naming_file_key_value_and_sends_nothing(tmp_path):
    sim = SimServer()
    lis = Listener(sim.port)
    try:
        procs = []
        for what, args, frags, *absent in cases(tmp_path) + input_cases(tmp_path):
            bus = [] if "--sim" in args else sim.bus_args()
            out = tmp_path / f"out-{len(procs)}"
            procs.append((what, frags, absent[0] if absent else [], out,
                          pumhil("run", *args, "--no-dashboard", "--out", str(out), *bus)))
        failures = []
        for what, frags, absent, out, p in procs:
            stdout, err = p.communicate(timeout=60)
            if p.returncode != 2:
                failures.append(f"{what}: exit {p.returncode}: {err[-500:]}")
                continue
            line = err.strip().splitlines()[-1] if err.strip() else ""
            missing = [f for f in frags if f not in err]
            wrong = [f for f in absent if f in err]
            if missing or wrong or "Traceback" in err + stdout:
                failures.append(f"{what}: message {line!r} lacks {missing} or holds {wrong}")
            if out.exists() and any(out.iterdir()):
                failures.append(f"{what}: left files in {out}")
        time.sleep(0.3)
        assert not failures, "\n".join(failures)
        assert not (lis.ids() & HOST_IDS), sorted(hex(i) for i in lis.ids() & HOST_IDS)
        assert lis.ids() & {0x701, 0x702}  # the listener did hear the drives' heartbeats
    finally:
        lis.close()
        sim.close()


def test_a_bus_that_does_not_open_is_a_bus_failure_exit_4_with_the_fix(tmp_path):
    """Nothing listens at a socketcand address: exit 4 (as pumhil check and accept say), the
    bus named, the fix given, nothing started."""
    out = tmp_path / "out"
    p = pumhil("run", "circle-10hz", "--no-dashboard", "--out", str(out), "-i", "socketcand",
               "-c", "vcan0", "--bus-kwargs", "host=127.0.0.1", "port=1")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 4, err
    for frag in ("command line", "bus", "port=1", "no socketcand server", "fix: start the simulator"):
        assert frag in err, (frag, err)
    assert "Traceback" not in err and not (out.exists() and any(out.iterdir()))


def cli(*args: str, timeout: float = 60) -> tuple[int, str, str]:
    """``python -m ARGS`` from the repository, stdin closed: (exit code, stdout, stderr)."""
    r = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env(), capture_output=True,
                       text=True, timeout=timeout, stdin=subprocess.DEVNULL, check=False)
    return r.returncode, r.stdout, r.stderr


def test_acceptance_scripts_follow_the_same_input_rules(tmp_path):
    script = tmp_path / "dup.yaml"
    script.write_text("steps:\n  - nodes: {}\nsteps: []\n")
    d = tmp_path / "dir.yaml"
    d.mkdir()
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(f"description: {alias_bomb()}\nsteps:\n  - nodes: {{}}\n")
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"steps:\n  - nodes: {}\n\0\n")
    merged = tmp_path / "merge.yaml"  # a '<<' merge may be overridden: not a duplicate
    merged.write_text("description: merge\nsteps:\n  - nodes: &n {listen_s: 0.5}\n"
                      "  - nodes: {<<: *n, listen_s: 0.6}\n")
    for path, fragment in ((script, f"{script}:3: duplicate key 'steps' (first at line 1)"),
                           (fifo(tmp_path, "fifo.yaml"), "a FIFO"),
                           (d, "a directory"),
                           (bomb, "more than 100000 values once aliases are expanded (the limit)"),
                           (binary, f"{binary}:3: a binary file")):
        code, out, err = cli("pumhil", "accept", str(path), "--sim", "--check")
        assert code == 2 and str(path) in err and fragment in err, (path, code, err)
        assert "Traceback" not in out + err
    code, out, err = cli("pumhil", "accept", str(merged), "--sim", "--check")
    assert code == 0, err


def truth_with(tmp: Path, name: str, text: str) -> Path:
    p = tmp / name
    p.write_text(text)
    return p


def test_compare_refuses_a_bad_truth_file_with_exit_2(tmp_path):
    """Before: a traceback, one character per line (the error crossed the process pool)."""
    bad = truth_with(tmp_path, "t.yaml", TRUTH_TEXT + "\nplant: {}\n")
    for truth, fragment in ((bad, "duplicate key 'plant'"), (tmp_path / "none.yaml", "file not found")):
        code, out, err = cli("pumhil", "compare", "-e", "circle-10hz", "--set",
                             f"simulation.truth={truth}")
        assert code == 2, err
        assert f"simulation.truth: {truth}" in err and fragment in err, err
        assert "Traceback" not in out + err and len(err.splitlines()) == 1, err


def test_check_sim_validates_and_reports_the_truth_file(tmp_path):
    bad = truth_with(tmp_path, "t.yaml", TRUTH_TEXT.replace("plant:", "plant: &p", 1)
                     + "\nzzz: [*p, *p]\nzzz: 1\n")
    code, out, err = cli("pumhil", "check", "--sim", "--no-bus", "--set", f"simulation.truth={bad}")
    assert code == 2 and f"simulation.truth: {bad}:" in err and "duplicate key 'zzz'" in err, err
    assert "Traceback" not in out + err
    good = truth_with(tmp_path, "good.yaml", TRUTH_TEXT)
    code, out, err = cli("pumhil", "check", "--sim", "--no-bus", "--set", f"simulation.truth={good}")
    assert f"truth ok ({good})" in out, out + err
    assert code in (0, 4) and "Traceback" not in out + err  # 4: a host check (e.g. real-time)
