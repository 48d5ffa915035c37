"""firmware_sim's strict YAML (firmware_sim/inputs.py): the rules of every file it reads, and
``python -m firmware_sim --check`` refusing bad sim.yaml, truth and fault files with exit 2.

The module is a twin of pumhil/config/inputs.py (neither package may import the other): the first
test keeps the two identical.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import pytest
from fwsim_support import ROOT

from firmware_sim.config import SimConfigError, load_sim_config
from firmware_sim.faults import FaultSpecError, load_faults_file
from firmware_sim.inputs import MAX_NODES, InputError, StrictLoader, load_yaml, read_text
from firmware_sim.truth import DEFAULT_TRUTH_PATH, TruthConfigError, load_truth

SIM_YAML = (ROOT / "firmware_sim" / "sim.yaml").read_text()


def bomb(levels: int = 9) -> str:
    parts = ["l0: &l0 [" + ", ".join(["lol"] * 10) + "]"]
    parts += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]" for i in range(1, levels)]
    return "{" + ", ".join(parts) + "}"


def refused(text: str) -> InputError:
    with pytest.raises(InputError) as ei:
        load_yaml(text)
    return ei.value


def test_the_host_and_the_simulator_read_yaml_with_the_same_code():
    assert (ROOT / "firmware_sim" / "inputs.py").read_text() == (ROOT / "pumhil" / "config" / "inputs.py").read_text()


# ---------------------------------------------------------------------------- the loader

@pytest.mark.parametrize("text, value", [
    ("1e-3", 1e-3), ("1E3", 1000.0), (".5", 0.5), ("+1.0e+2", 100.0), ("1.0e3", 1000.0),
    ("-2e-6", -2e-6), ("1.", 1.0), (".inf", float("inf")), ("-.inf", float("-inf")),
])
def test_numbers_follow_yaml_1_2(text, value):
    v = load_yaml(f"a: {text}")["a"]
    assert isinstance(v, float) and v == value


@pytest.mark.parametrize("text, value", [("12", 12), ("-3", -3), ("0x10", 16), ("'1e-3'", "1e-3"),
                                         ("e3", "e3"), ("1e", "1e"), ("1.2.3", "1.2.3")])
def test_integers_stay_integers_and_text_stays_text(text, value):
    v = load_yaml(f"a: {text}")["a"]
    assert type(v) is type(value) and v == value


def test_a_duplicate_key_names_both_lines():
    e = refused("a: 1\nb:\n  c: 1\n  d: 2\n  c: 3\n")
    assert (e.line, e.message) == (5, "duplicate key 'c' (first at line 3)")
    assert e.where("x.yaml") == "x.yaml:5: duplicate key 'c' (first at line 3)"


def test_a_merge_may_be_overridden_without_a_duplicate():
    assert load_yaml("a: &a {x: 1, y: 2}\nb: {<<: *a, x: 3}\n")["b"] == {"x": 3, "y": 2}


def test_an_alias_bomb_is_refused_before_it_is_expanded():
    """10**9 values once expanded: refused while the document is composed, counted alias by
    alias - not one value is constructed (nor, so, expanded)."""
    built = []

    class Counting(StrictLoader):
        def construct_object(self, node, deep=False):
            built.append(node)
            return super().construct_object(node, deep=deep)

    with pytest.raises(InputError) as ei:
        load_yaml(f"a: {bomb()}\n", Counting)
    assert f"more than {MAX_NODES} values once aliases are expanded (the limit)" == ei.value.message
    assert built == []
    load_yaml("a: [1, 2]\n", Counting)
    assert built                                       # (what it counts when a document is built)
    assert load_yaml(f"a: {bomb(4)}\n")["a"]["l3"][0][0][0][0] == "lol"  # 10**4: within the limit


def test_recursion_and_depth_are_refused():
    assert "recursive" in refused("a: &a [*a]\n").message
    assert refused("[" * 101 + "]" * 101).message == "nested more than 100 levels deep (the limit)"
    chain = "a0: &a0 1\n" + "".join(f"a{i}: &a{i} [*a{i - 1}]\n" for i in range(1, 120))
    assert "levels deep once aliases are expanded" in refused(chain).message
    assert "malformed YAML" in refused("a: [1,\n").message


def test_file_kinds_sizes_and_encodings(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    binary = tmp_path / "b.yaml"
    binary.write_bytes(b"a: 1\nb: \0\n")
    latin = tmp_path / "l.yaml"
    latin.write_bytes(b"a: 1\n# caf\xe9\n")
    big = tmp_path / "big.yaml"
    big.write_text("#" * 1_000_001)
    for path, line, message in ((fifo, 0, "not a regular file (a FIFO)"),
                                (tmp_path, 0, "not a regular file (a directory)"),
                                (tmp_path / "none.yaml", 0, "file not found"),
                                (binary, 2, "a binary file, not text (NUL byte)"),
                                (latin, 2, "not UTF-8 text (byte 0xe9)"),
                                (big, 0, "larger than the limit of 1 MB for this file")):
        with pytest.raises(InputError) as ei:
            read_text(path)
        assert (ei.value.line, ei.value.message) == (line, message), path


# ---------------------------------------------------------------------------- the files

def test_every_simulator_file_goes_through_the_loader(tmp_path):
    sim = tmp_path / "sim.yaml"
    sim.write_text(SIM_YAML + "\nseed: 1\nseed: 2\n")
    with pytest.raises(SimConfigError, match=rf"^{sim}:\d+: duplicate key 'seed'"):
        load_sim_config(sim)
    truth = tmp_path / "truth.yaml"
    truth.write_text(DEFAULT_TRUTH_PATH.read_text() + f"\nzzz: {bomb()}\n")
    with pytest.raises(TruthConfigError, match=rf"^{truth}:\d+: more than {MAX_NODES} values"):
        load_truth(truth)
    faults = tmp_path / "faults.yaml"
    os.mkfifo(faults)
    with pytest.raises(FaultSpecError, match=rf"^{faults}: not a regular file \(a FIFO\)"):
        load_faults_file(faults)


def test_a_truth_error_survives_a_process_pool():
    """pickled, it is rebuilt from its list of problems (it was: one character per line)."""
    e = pickle.loads(pickle.dumps(TruthConfigError(["a.yaml: x: bad", "a.yaml: y: bad"])))
    assert e.errors == ["a.yaml: x: bad", "a.yaml: y: bad"]


def check(*args: str) -> tuple[int, str, str]:
    r = subprocess.run([sys.executable, "-m", "firmware_sim", "--check", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL,
                       check=False)
    return r.returncode, r.stdout, r.stderr


def test_check_validates_and_reports_the_truth_file(tmp_path):
    code, out, err = check()
    assert code == 0 and f"truth ok ({DEFAULT_TRUTH_PATH})" in out, out + err
    good = tmp_path / "good.yaml"
    good.write_text(DEFAULT_TRUTH_PATH.read_text())
    code, out, _ = check("--truth", str(good))
    assert code == 0 and f"truth ok ({good})" in out
    dup = tmp_path / "dup.yaml"
    dup.write_text(DEFAULT_TRUTH_PATH.read_text() + "\nplant: {}\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT_TRUTH_PATH.read_text().replace("substeps_per_ms:", "substeps_per_ms: x #", 1))
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    for path, fragment in ((dup, "duplicate key 'plant' (first at line"),
                           (bad, "plant.substeps_per_ms: expected an integer, got 'x'"),
                           (fifo, "not a regular file (a FIFO)"),
                           (tmp_path / "none.yaml", "file not found")):
        code, out, err = check("--truth", str(path))
        assert code == 2 and f"firmware_sim: truth config: {path}" in err and fragment in err, err
        assert "Traceback" not in out + err


@pytest.mark.parametrize("flag", ["--config", "--faults"])
def test_check_refuses_bad_config_and_fault_files(tmp_path, flag):
    for name, content, fragment in (("dup.yaml", "a: 1\na: 2\n", ":2: duplicate key 'a'"),
                                    ("bomb.yaml", f"a: {bomb()}\n", "(the limit)"),
                                    ("bin.yaml", b"\0\1\2", "a binary file")):
        p = tmp_path / name
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
        code, out, err = check(flag, str(p))
        assert code == 2 and str(p) in err and fragment in err, err
        assert "Traceback" not in out + err
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    for path, fragment in ((tmp_path, "a directory"), (fifo, "a FIFO")):  # a FIFO never blocks
        code, _, err = check(flag, str(path))
        assert code == 2 and f"{path}: not a regular file ({fragment})" in err, err

