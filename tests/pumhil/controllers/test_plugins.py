"""Controller plugins: the registry's rules (entry points faked in-process), and the example
plugin (examples/pumhil-pd-plugin) installed with pip and run as a real ``pumhil`` process.

The install goes into a virtual environment layered on the test environment
(``--system-site-packages``: the same pumhil, python-can, numpy...) in a temporary folder,
from a copy of the example: the interpreter's own site-packages and the source tree are never
written (other test runs share them; in tools/vcan-uml's guest the tree is read-only), and
nothing is left behind when a test dies. pip builds it offline (``--no-index
--no-build-isolation``) with the setuptools (and wheel) of the test environment.
"""

from __future__ import annotations

import csv
import importlib.metadata as md
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/pumhil: procs

from pumhil.controllers import Controller, registry

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "examples" / "pumhil-pd-plugin"
PLUGIN = "pd_example"
TEL = ("e_x_mm", "e_y_mm", "u_ff_x_v", "u_ff_y_v")


# ---------------------------------------------------------------------------- fake plugins

GOOD = '''
from pumhil.controllers.base import Controller

class Good(Controller):
    def __init__(self, stage=None, *, gain=1.0):
        self.stage, self.gain = stage, gain
        self.reset((0.0, 0.0))
    def reset(self, q_mm):
        self.e = 0.0
    def update(self, q_mm, qd_mm_s, ref, dt_s):
        self.e = q_mm[0] - ref.pos_mm[0]
        return (-self.gain * self.e, 0.0)
    def telemetry(self):
        return {"e_x_mm": self.e}

def make(stage, **options):
    return Good(stage, **options)

class Duck:  # no base class: the methods are what counts
    def __init__(self, stage=None):
        pass
    def reset(self, q_mm):
        pass
    def update(self, q_mm, qd_mm_s, ref, dt_s):
        return (0.0, 0.0)
    def telemetry_names(self):
        return ()
    def telemetry(self):
        return {}

class NoUpdate:
    def __init__(self, stage=None):
        pass
    def reset(self, q_mm):
        pass
    def telemetry_names(self):
        return ()
    def telemetry(self):
        return {}

class Abstract(Controller):
    def __init__(self, stage=None):
        pass
    def reset(self, q_mm):
        pass

class WrongOrder(Good):
    def telemetry_names(self):
        return ("b", "a")
    def telemetry(self):
        return {"a": 1.0, "b": 2.0}

class BadName(Good):
    def telemetry_names(self):
        return ("e x",)
    def telemetry(self):
        return {"e x": 0.0}

class OneCommand(Good):
    def update(self, q_mm, qd_mm_s, ref, dt_s):
        return 0.5

class Exploding(Good):
    def update(self, q_mm, qd_mm_s, ref, dt_s):
        raise ZeroDivisionError("oops")

def no_reset(stage):
    class Half:
        def update(self, q_mm, qd_mm_s, ref, dt_s):
            return (0.0, 0.0)
    return Half()

NOT_CALLABLE = 42
'''


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """``plugins({"name": "module:attr", ...})``: these entry points and no others; the modules
    ``fakeplug`` (above) and ``brokenplug`` (fails to import) are importable."""
    (tmp_path / "fakeplug.py").write_text(textwrap.dedent(GOOD))
    (tmp_path / "brokenplug.py").write_text("import a_module_that_is_not_installed\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for m in ("fakeplug", "brokenplug"):
        sys.modules.pop(m, None)

    def install(eps: dict[str, str] | list[tuple[str, str]]):
        items = eps.items() if isinstance(eps, dict) else eps
        found = [md.EntryPoint(n, v, registry.GROUP) for n, v in items]
        monkeypatch.setattr(registry, "_entry_points", lambda: list(found))
        registry.refresh()

    yield install
    registry.refresh()
    for m in ("fakeplug", "brokenplug"):
        sys.modules.pop(m, None)


def test_a_plugin_is_listed_after_the_built_ins_and_builds(plugins):
    plugins({"good": "fakeplug:Good", "made": "fakeplug:make", "duck": "fakeplug:Duck"})
    assert registry.names() == ("pid", "smc_eso", "asmc", "asmc_no_coupling", "duck", "good", "made")
    assert registry.plugin_names() == ("duck", "good", "made")
    assert not registry.info("good").builtin and registry.info("good").family is None
    assert "fakeplug:Good" in registry.info("good").origin
    c = registry.build("good", "STAGE", gain=2.0)
    assert isinstance(c, Controller) and c.stage == "STAGE" and c.gain == 2.0
    assert c.name == "good"  # the registry names an unnamed controller
    assert c.telemetry_names() == ("e_x_mm",)
    # a factory; options given as None mean "as configured" and are not passed on
    assert registry.build("made", None, gain=3.0, delay_compensation_s=None).gain == 3.0
    assert registry.build("duck").telemetry_names() == ()
    assert registry.label("good") == "good" and registry.check("good").name == "good"


def test_unknown_name_suggests_the_closest_plugin_too(plugins):
    plugins({"pd_example": "fakeplug:Good"})
    with pytest.raises(registry.UnknownControllerError) as err:
        registry.build("pd_exampel")
    msg = str(err.value)
    assert "unknown controller 'pd_exampel' (did you mean 'pd_example'?)" in msg
    assert "known: pid, smc_eso, asmc, asmc_no_coupling, pd_example" in msg
    with pytest.raises(ValueError, match="did you mean 'asmc'"):  # a ValueError: exit 2 upstream
        registry.info("asmcc")


def test_no_plugins_says_how_to_add_one(plugins):
    plugins({})
    with pytest.raises(registry.UnknownControllerError, match="entry point group 'pumhil.controllers'"):
        registry.build("lqr")


def test_a_plugin_that_fails_to_import_hides_nothing_else(plugins):
    plugins({"broken": "brokenplug:Anything", "gone": "no_such_module:X", "good": "fakeplug:Good"})
    assert "broken" in registry.names()  # discovery reads metadata only
    for name, what in (("broken", "a_module_that_is_not_installed"), ("gone", "no_such_module")):
        with pytest.raises(registry.ControllerPluginError) as err:
            registry.build(name)
        msg = str(err.value)
        assert f"controller {name!r}" in msg and "failed to import" in msg and what in msg
        with pytest.raises(registry.ControllerPluginError):
            registry.check(name)  # what an acceptance script's validation calls
    assert registry.build("asmc").name == "asmc"
    assert registry.build("good").name == "good"


@pytest.mark.parametrize(("attr", "words"), [
    ("NoUpdate", ["does not satisfy the controller interface", "has no update"]),
    ("Abstract", ["leaves update abstract"]),
    ("NOT_CALLABLE", ["neither a controller class nor a factory"]),
    ("no_reset", ["has no reset, telemetry_names, telemetry"]),
    ("WrongOrder", ["keys of telemetry_names() in the same order", "('b', 'a')", "('a', 'b')"]),
    ("BadName", ["'e x'", "tel_<name>"]),
    ("OneCommand", ["two finite commands", "0.5"]),
    ("Exploding", ["update() at rest failed", "ZeroDivisionError: oops"]),
])
def test_the_interface_is_checked_before_first_use(plugins, attr, words):
    plugins({"bad": f"fakeplug:{attr}"})
    with pytest.raises(registry.ControllerPluginError) as err:
        registry.build("bad")
    msg = str(err.value)
    assert msg.startswith("controller 'bad' (plugin ") and f"fakeplug:{attr}" in msg
    for w in words:
        assert w in msg, msg


def test_a_bad_option_names_the_plugin(plugins):
    plugins({"good": "fakeplug:Good"})
    with pytest.raises(registry.ControllerPluginError, match=r"controller 'good'.*building it failed.*TypeError"):
        registry.build("good", None, no_such_option=1)
    with pytest.raises(TypeError, match="no option 'no_such_option'"):  # a built-in's own words
        registry.build("asmc", None, no_such_option=1)


def test_the_check_runs_once_on_an_instance_of_its_own(plugins, monkeypatch):
    plugins({"good": "fakeplug:Good"})
    import fakeplug

    made = []
    orig = fakeplug.Good.__init__

    def counting(self, *a, **k):
        made.append(self)
        orig(self, *a, **k)

    monkeypatch.setattr(fakeplug.Good, "__init__", counting)
    a = registry.build("good")
    assert len(made) == 2 and a is made[0]  # the caller's, then the checked one
    assert a.e == 0.0  # untouched by the check's update
    registry.build("good")
    assert len(made) == 3


def test_built_in_names_cannot_be_taken_and_bad_names_are_ignored(plugins):
    plugins([("asmc", "fakeplug:Good"), ("bad/name", "fakeplug:Good"), ("ok", "fakeplug:Good")])
    with pytest.warns(RuntimeWarning) as warned:
        names = registry.names()
    assert names.count("asmc") == 1 and "bad/name" not in names and "ok" in names
    assert type(registry.build("asmc")).__name__ == "AsmcController"
    text = " ".join(str(w.message) for w in warned)
    assert "built-in controller's name: ignored" in text and "not a usable controller name" in text
    assert len(registry.problems()) == 2


def test_two_plugins_with_one_name_is_an_error(plugins):
    plugins([("twin", "fakeplug:Good"), ("twin", "fakeplug:Duck")])
    with pytest.raises(registry.ControllerPluginError, match="registered by more than one plugin"):
        registry.build("twin")


def test_run_and_accept_refuse_a_broken_plugin_with_exit_2(plugins, tmp_path, capsys):
    """In-process (the fake entry points live in this process): nothing is started."""
    from pumhil.cli import main

    plugins({"broken": "brokenplug:Anything"})
    out = tmp_path / "run"
    assert main(["run", "circle-10hz", "--sim", "--lockstep", "--controller", "broken",
                 "--no-dashboard", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--controller" in err and "controller 'broken'" in err and "failed to import" in err
    assert not out.exists()
    script = tmp_path / "s.yaml"
    script.write_text("steps:\n  - experiment: {file: circle-10hz, controller: broken}\n"
                      "  - compare: {experiment: circle-10hz, metric: x.rms_um, better: asmc, than: [brokn]}\n")
    assert main(["accept", str(script), "--sim", "--out", str(tmp_path / "acc")]) == 2
    err = capsys.readouterr().err
    assert f"{script}:2: " in err and "failed to import" in err
    assert f"{script}:3: " in err and "unknown controller 'brokn' (did you mean 'broken'?)" in err
    assert not (tmp_path / "acc").exists()


def test_compare_controller_flag_runs_only_those(tmp_path, capsys):
    from pumhil.cli import main

    js = tmp_path / "c.json"
    assert main(["compare", "-e", "circle-1hz", "--controller", "pid", "--json", str(js), "-j", "1"]) == 0
    doc = json.loads(js.read_text())
    assert set(doc) == {"circle-1hz"} and set(doc["circle-1hz"]) == {"pid"}
    assert doc["circle-1hz"]["pid"]["paper"]["x"]["rms_um"] > 0 and doc["circle-1hz"]["pid"]["x"]["rms_um"] > 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "PID X" in out and "ASMC X" not in out
    assert main(["compare", "-e", "circle-1hz", "--controller", "asmcc"]) == 2
    assert "--controller: asmcc: unknown controller 'asmcc' (did you mean 'asmc'?)" in capsys.readouterr().err


# ---------------------------------------------------------------------------- the dashboard


def test_the_dashboard_shows_any_controllers_telemetry():
    import io

    from rich.console import Console

    from pumhil.ops.dashboard import DashSpec, DashState, RecordsTail, render

    spec = DashSpec(snapshot_ring="none", loop_pid=0, run_dir="/nonexistent", experiment="circle-10hz",
                    controller=PLUGIN, mode="simulator, lockstep", duration_s=1.0, evaluation_start_s=2.0,
                    evaluation_end_s=None, node_ids=(1, 2), bitrate=1e6, pdo_dlcs=(8, 4), heartbeats=2,
                    telemetry_names=TEL)
    st = DashState(spec)
    cols = RecordsTail.WANT + tuple(f"tel_{n}" for n in TEL)
    idx = {n: i for i, n in enumerate(cols)}
    rows = np.zeros((3, len(cols)))
    rows[:, idx["phase"]] = 2
    rows[:, idx["tel_e_x_mm"]] = (0.001, -0.002, 0.0005)
    rows[:, idx["tel_u_ff_y_v"]] = 1.25
    st.on_records(rows, idx)
    c = Console(record=True, width=160, force_terminal=True, file=io.StringIO())
    c.print(render(st))
    text = c.export_text()
    assert "Controller telemetry" in text and "Adaptive estimates" not in text
    assert "pd_example" in text
    import re

    assert re.search(r"e_x_mm\s+0\.0005\s+-0\.002\s+0\.001", text), text
    assert re.search(r"u_ff_y_v\s+1\.25\s+1\.25\s+1\.25", text)


# ---------------------------------------------------------------------------- installed, for real


def _pip(python: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pip", "--python", str(python),
                           "--disable-pip-version-check", *args],
                          capture_output=True, text=True, timeout=300, check=False)


@pytest.fixture(scope="module")
def plugin_python(tmp_path_factory):
    """A Python that has the test environment and the example plugin, pip-installed
    (editable) from a copy; uninstalled at the end."""
    base = tmp_path_factory.mktemp("plugin")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)],
                   check=True, timeout=120)
    python = venv / "bin" / "python"
    src = base / "pumhil-pd-plugin"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("*.egg-info", "__pycache__", "build"))
    r = _pip(python, "install", "--no-deps", "--no-build-isolation", "--no-index", "-e", str(src))
    assert r.returncode == 0, f"pip install of the example plugin failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    yield python
    r = _pip(python, "uninstall", "--yes", "pumhil-pd-plugin")
    assert r.returncode == 0, r.stderr
    left = subprocess.run([str(python), "-c", "from pumhil.controllers import registry; print(registry.names())"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT, env=_env(), check=False)
    assert PLUGIN not in left.stdout, left.stdout


def _env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _pumhil(python: Path, *args: str, timeout: float = 100) -> subprocess.CompletedProcess:
    return subprocess.run([str(python), "-m", "pumhil", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=_env(), check=False)


@pytest.mark.process
@pytest.mark.usefixtures("no_leftover_processes")
def test_the_installed_plugin_runs_in_lockstep(plugin_python, tmp_path):
    out = tmp_path / "run"
    r = _pumhil(plugin_python, "run", "circle-10hz", "--sim", "--lockstep", "--duration", "1",
                "--controller", PLUGIN, "--no-dashboard", "--no-report", "--out", str(out))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    with open(out / "records.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [c for c in rows[0] if c.startswith("tel_")] == [f"tel_{n}" for n in TEL]
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["exit_code"] == 0 and m["controller"] == PLUGIN
    assert m["timing"]["experiment_cycles"] == 1000 and m["records"]["dropped"] == 0
    exp = [r for r in rows if r["phase"] == "2"]
    assert len(exp) == 1000
    e = np.array([float(r["pos_x_mm"]) - float(r["ref_x_mm"]) for r in exp])
    tel = np.array([float(r["tel_e_x_mm"]) for r in exp])
    assert np.max(np.abs(tel - e)) < 1e-12  # the controller's own error, recorded in its cycle
    ff_peak_v = float(np.max(np.abs([float(r["tel_u_ff_x_v"]) for r in exp])))
    # the 10 Hz circle's feedforward, in volts: well above nothing, below saturation
    assert ff_peak_v > 1.0, ff_peak_v
    assert ff_peak_v < 10.0, ff_peak_v
    # it tracks: a PD's error on the 1 mm, 10 Hz circle (ASMC: a few µm), no divergence
    assert np.sqrt(np.mean(e[500:] ** 2)) * 1000 < 100 and np.max(np.abs(e)) * 1000 < 200


@pytest.mark.process
@pytest.mark.usefixtures("no_leftover_processes")
def test_the_installed_plugin_in_compare_check_and_accept(plugin_python, tmp_path):
    js = tmp_path / "cmp.json"
    r = _pumhil(plugin_python, "compare", "-e", "circle-10hz", "--controller", PLUGIN, "--controller", "asmc",
                "--json", str(js), "-j", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(js.read_text())["circle-10hz"]
    assert set(doc) == {PLUGIN, "asmc"} and doc[PLUGIN]["paper"] is None and not doc[PLUGIN]["diverged"]
    assert doc["asmc"]["x"]["rms_um"] < doc[PLUGIN]["x"]["rms_um"] < 100
    assert "Other controllers" in r.stdout and PLUGIN in r.stdout and "Table 1" in r.stdout

    r = _pumhil(plugin_python, "check", "--sim", "--no-bus", "--controller", PLUGIN)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "not checked" in r.stdout and "pumhil-pd-plugin" in r.stdout

    script = tmp_path / "plugin.yaml"
    script.write_text(textwrap.dedent(f"""\
        description: the example plugin through the acceptance runner
        sim: {{lockstep: true}}
        steps:
          - experiment: {{file: circle-10hz, controller: {PLUGIN}, duration_s: 1,
                          thresholds: {{timing.lateness_p99_us: 100000}}}}
          - compare: {{experiment: circle-10hz, metric: x.rms_um, better: asmc, than: [{PLUGIN}],
                       duration_s: 2.5}}
        """))
    r = _pumhil(plugin_python, "accept", str(script), "--sim", "--out", str(tmp_path / "acc"), timeout=110)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "2 passed" in r.stdout
    runs = [p for p in (tmp_path / "acc").rglob("records.csv")]
    assert any("tel_u_ff_x_v" in p.read_text().split("\n", 1)[0] for p in runs)
