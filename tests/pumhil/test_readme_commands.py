"""Every ``pumhil`` command the README shows: it parses with the real parser, the files it names
exist, each of its subcommand's flags is exercised by some test, and the quick ones run (the
``pumhil run`` ones as ``--lockstep --duration`` variants; the long offline ones under -m slow)."""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from procs import ROOT, env

README = ROOT / "README.md"
TESTS = ROOT / "tests"
OUTPUT_FLAGS = {"--out", "--json", "--markdown", "--plot", "--figures"}


def readme_commands() -> list[list[str]]:
    """``pumhil ...`` argv lists from the README's fenced code blocks (comments, ``&&`` chains
    and pipes split off)."""
    text = README.read_text()
    out = []
    for block in re.findall(r"^```[^\n]*\n(.*?)^```", text, re.S | re.M):
        for line in block.splitlines():
            line = line.split("  #", 1)[0].strip()
            for part in re.split(r"&&|\|", line):
                part = part.strip()
                if part.startswith("pumhil "):
                    out.append(shlex.split(part))
    return out


COMMANDS = readme_commands()


def _id(argv: list[str]) -> str:
    return " ".join(argv)


def _parse(argv: list[str]):
    from pumhil.cli import build_parser

    return build_parser().parse_args(argv[1:])


def test_the_readme_shows_every_subcommand():
    from pumhil.cli import build_parser

    subs = {a[1] for a in COMMANDS}
    choices = set(build_parser()._subparsers._group_actions[0].choices)  # noqa: SLF001
    assert {"run", "compare", "report", "check", "sweep-latency"} <= subs
    assert subs <= choices


@pytest.mark.parametrize("argv", COMMANDS, ids=_id)
def test_command_parses(argv):
    try:
        args = _parse(argv)
    except SystemExit as exc:  # argparse's error exit
        pytest.fail(f"`{_id(argv)}` does not parse (exit {exc.code})")
    assert callable(args.func)


def _inputs(argv: list[str]) -> list[Path]:
    """The repository files a command reads."""
    args = _parse(argv)
    files = []
    if argv[1] == "run":
        from pumhil.config import experiment_path

        files.append(experiment_path(args.experiment))
    for name in ("stage",):
        if getattr(args, name, None):
            files.append(Path(getattr(args, name)))
    for e in getattr(args, "experiment", None) or [] if argv[1] == "compare" else []:
        from pumhil.config import experiment_path

        files.append(experiment_path(e))
    return [f if f.is_absolute() else ROOT / f for f in files]


@pytest.mark.parametrize("argv", COMMANDS, ids=_id)
def test_files_it_names_exist(argv):
    for f in _inputs(argv):
        assert f.exists(), f"`{_id(argv)}`: {f} does not exist"
    if argv[1] == "report":  # a folder a README run writes
        outs = [a[a.index("--out") + 1] for a in COMMANDS if a[1] == "run" and "--out" in a]
        assert argv[2] in outs, f"`{_id(argv)}`: no README run writes {argv[2]}"


def test_links_in_the_readme_exist():
    for link in re.findall(r"\]\(([^)#]+)\)", README.read_text()):
        if "://" in link:
            continue
        assert (ROOT / link).exists(), link


def _flags(argv: list[str]) -> list[str]:
    return [a for a in argv[2:] if a.startswith("-")]


@functools.lru_cache(maxsize=1)
def _test_texts() -> dict[Path, str]:
    """Every test module and test helper (``procs.bus_args()`` holds the bus flags)."""
    return {p: p.read_text(errors="replace") for p in TESTS.rglob("*.py")}


@pytest.mark.parametrize("argv", COMMANDS, ids=_id)
def test_its_subcommand_and_flags_are_exercised_by_a_test(argv):
    sub = argv[1]
    texts = _test_texts()
    with_sub = {p: t for p, t in texts.items() if re.search(rf"[\"']{re.escape(sub)}[\"']", t)}
    if sub == "run":  # procs.pumhil("run", ...) with procs.SimServer.bus_args()
        with_sub[TESTS / "pumhil/procs.py"] = texts[TESTS / "pumhil/procs.py"]
    assert with_sub, f"no test runs `pumhil {sub}`"
    for flag in _flags(argv):
        assert any(re.search(rf"[\"'\s]{re.escape(flag)}[\"'\s=]", t) for t in with_sub.values()), \
            f"no test of `pumhil {sub}` uses {flag}"


# ------------------------------------------------------------------------------ quick runs


def _quick(argv: list[str], tmp: Path) -> list[str]:
    """A quick variant: outputs into ``tmp``; ``run`` in lockstep for 0.5 s against the
    simulator (hardware bus flags replaced by --sim), no dashboard, no report (``pumhil
    report`` is one of the commands)."""
    out = list(argv[1:])
    i = 0
    while i < len(out):
        if out[i] in OUTPUT_FLAGS and i + 1 < len(out):
            out[i + 1] = str(tmp / out[i + 1])
            Path(out[i + 1]).parent.mkdir(parents=True, exist_ok=True)
            i += 2
            continue
        i += 1
    if out[0] == "run":
        if "-i" in out:  # a stage on a real bus: the same command against the simulator
            for flag in ("-i", "-c", "-b"):
                if flag in out:
                    j = out.index(flag)
                    del out[j:j + 2]
            out.append("--sim")
        if "--out" not in out:
            out += ["--out", str(tmp / f"run-{len(list(tmp.iterdir()))}")]
        for extra in ("--lockstep", "--no-dashboard", "--no-report"):
            if extra not in out:
                out.append(extra)
        if "--duration" in out:
            out[out.index("--duration") + 1] = "0.5"
        else:
            out += ["--duration", "0.5"]
    if out[0] == "report":
        out[1] = str(tmp / out[1])
    return out


def _pumhil(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pumhil", *args], cwd=ROOT, env=env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(120)
def test_sweep_latency_cli(tmp_path):
    """The README's sweep, on two latencies of the 1 Hz circle."""
    md, png = tmp_path / "sweep.md", tmp_path / "sweep.png"
    r = _pumhil(["sweep-latency", "-e", "circle-1hz", "--from-us", "50", "--to-us", "100",
                 "--step-us", "50", "--delay-compensation", "--markdown", str(md), "--plot", str(png)])
    assert r.returncode == 0, r.stderr
    assert "| 50 |" in md.read_text() and png.stat().st_size > 10_000


@pytest.mark.timeout(120)
def test_the_run_section_runs(tmp_path, no_leftover_processes):
    """``A run over the bus``: the runs (quick variants), then ``pumhil report`` on the folder
    the first one wrote."""
    runs = [a for a in COMMANDS if a[1] in ("run", "report") and "-i" not in a]
    runs.sort(key=lambda a: a[1] == "report")  # every run before the report of its folder
    assert runs
    for argv in runs:
        q = _quick(argv, tmp_path)
        r = _pumhil(q)
        assert r.returncode == 0, f"`pumhil {' '.join(q)}`: {r.stderr[-2000:]}"
    assert (tmp_path / "runs/demo/summary.md").exists()


@pytest.mark.timeout(60)
def test_check_commands_run(no_leftover_processes):
    unique = {tuple(a) for a in COMMANDS if a[1] == "check"}
    for argv in sorted(map(list, unique)):
        r = _pumhil(argv[1:] + ["--listen", "0.3"])
        if "--sim" in argv:
            assert r.returncode == 0, r.stdout + r.stderr
        else:  # a stage on can0: ready (0) or not (4), never a crash or a bad flag (2)
            assert r.returncode in (0, 4), r.stdout + r.stderr
            assert "can0" in r.stdout


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_every_command_runs(tmp_path, no_leftover_processes):
    """All of them: the offline comparisons in full, the sweep and the hardware runs against the
    simulator."""
    for argv in COMMANDS:
        q = _quick(argv, tmp_path)
        if q[0] == "check":
            q += ["--listen", "0.3"]
        if q[0] == "report" and not Path(q[1]).exists():
            continue
        r = _pumhil(q, timeout=600)
        ok = (0, 4) if q[0] == "check" and "--sim" not in q else (0,)
        assert r.returncode in ok, f"`pumhil {' '.join(q)}`: {r.stderr[-2000:]}"
