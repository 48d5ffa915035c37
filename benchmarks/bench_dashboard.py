"""Does the live dashboard slow the 1 kHz loop? The same real-time simulator run with and
without it, alternated, lateness p99 from each run's metrics.json.

    python benchmarks/bench_dashboard.py [--runs 3] [--duration 6] [--experiment circle-10hz]

"with": ``pumhil run`` in a pseudo-terminal (160x50; its output drained), so the dashboard
process runs and renders at its 10 Hz; "without": the same command with ``--no-dashboard`` and
its output in a pipe (the one-line-per-second progress instead). Unless ``--strict``, both
sides get a wider TPDO window and missing-sample limit, so that a shared machine's hiccups do
not end runs early. Prints per run the cycle
lateness p50/p99 and host-time p99, then the median p99 of each side and their ratio
(target: with / without <= 1.2).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import tempfile
import termios
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# On a shared machine a Python simulator's TPDO is now and then later than 0.6 ms a few times
# in a row; this keeps such a run from stopping early (the lateness is measured either way).
TOLERANT = ["--set", "loop.sample_timeout_s=0.0009", "--set", "safety.missing_samples_limit=20"]


def _env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.pop("COLUMNS", None)
    e.pop("LINES", None)
    e.setdefault("TERM", "xterm-256color")
    return e


def _take_terminal() -> None:
    """In the child, after setsid: stdin (the pty) becomes the session's controlling terminal."""
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


def run_once(args, out: Path, dashboard: bool) -> tuple[dict, str]:
    cmd = [sys.executable, "-m", "pumhil", "run", args.experiment, "--controller", args.controller,
           "--sim", "--duration", str(args.duration), "--no-report", "--out", str(out)]
    if not args.strict:
        cmd += TOLERANT
    if not dashboard:
        r = subprocess.run(cmd + ["--no-dashboard"], cwd=ROOT, env=_env(), capture_output=True,
                           text=True, timeout=args.duration + 60)
        text = r.stdout + r.stderr
    else:
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 160, 0, 0))
        # a session of its own with the pty as its controlling terminal, in its foreground:
        # otherwise pumhil run is not in the terminal's foreground group and shows plain lines
        p = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdin=slave, stdout=slave, stderr=slave,
                             start_new_session=True, preexec_fn=_take_terminal)
        os.close(slave)
        chunks: list[bytes] = []

        def drain() -> None:
            while True:
                try:
                    b = os.read(master, 65536)
                except OSError:
                    return
                if not b:
                    return
                chunks.append(b)

        t = threading.Thread(target=drain, daemon=True)
        t.start()
        p.wait(timeout=args.duration + 60)
        t.join(2.0)
        os.close(master)
        text = b"".join(chunks).decode(errors="replace")
    m = json.loads((out / "metrics.json").read_text())
    return m, text


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per side, alternated (default 3)")
    ap.add_argument("--duration", type=float, default=6.0, help="experiment seconds per run")
    ap.add_argument("--experiment", default="circle-10hz")
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("--strict", action="store_true",
                    help="the stage config's own sample timeout and missing-sample limit")
    args = ap.parse_args()
    p99 = {False: [], True: []}
    with tempfile.TemporaryDirectory(prefix="bench-dashboard-") as tmp:
        print(f"{'run':>4} {'dashboard':>9} {'status':>7} {'late p50':>9} {'late p99':>9} "
              f"{'host p99':>9} {'overruns':>8}")
        k = 0
        for _ in range(args.runs):
            for dash in (False, True):
                k += 1
                out = Path(tmp) / f"run{k}"
                m, text = run_once(args, out, dash)
                if dash and "Tracking (µm)" not in text:
                    print("error: the dashboard did not show in the pseudo-terminal", file=sys.stderr)
                    return 1
                if not dash and "\x1b[" in text:
                    print("error: escape codes in the piped output", file=sys.stderr)
                    return 1
                t = m.get("timing") or {}
                lat, host = t.get("lateness_us") or {}, t.get("host_us") or {}
                print(f"{k:>4} {'with' if dash else 'without':>9} {m.get('status', '?'):>7} "
                      f"{lat.get('p50') or float('nan'):>9.1f} {lat.get('p99') or float('nan'):>9.1f} "
                      f"{host.get('p99') or float('nan'):>9.1f} {t.get('overruns', 0):>8}"
                      + (f"  {m['stop_reason']}" if m.get("stop_reason") else ""), flush=True)
                if lat.get("p99") is not None:
                    p99[dash].append(float(lat["p99"]))
    if not p99[False] or not p99[True]:
        print("error: no timing figures", file=sys.stderr)
        return 1

    def med(v: list[float]) -> float:
        v = sorted(v)
        n = len(v)
        return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])

    a, b = med(p99[False]), med(p99[True])
    print(f"\ncycle lateness p99, median of {args.runs} runs of {args.duration:g} s "
          f"({args.experiment}, {args.controller}, real-time simulator):")
    print(f"  without dashboard: {a:.1f} us")
    print(f"  with dashboard:    {b:.1f} us")
    print(f"  ratio:             {b / a:.2f} (target <= 1.2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
