"""``pumhil accept SCRIPT.yaml``: scripted acceptance tests of a stage (or of the simulator).

A script is an ordered list of steps; each step makes one or more **checks**, each a measured
value against its threshold, and passes when all its checks pass. Everything in the script is
validated before anything moves: an unknown step (with a did-you-mean), a bad threshold, an
unknown metric, a missing experiment file, a stage override that does not validate... each is
reported with the script's file and line, and the exit code is 2.

Exit codes (pumhil/exitcodes.py): 0 every step passed (skipped steps do not count against it),
1 a step failed, 2 a bad script (nothing moved), 4 a bus failure (the bus could not be used;
the remaining steps are not run), 130 stopped by the operator.

Script::

    description: one line for the report
    stage: configs/stage.yaml        # optional; --stage overrides it
    set: [loop.ramp_down_s=0.05]     # optional stage overrides for every step
    sim: {lockstep: true}            # with --sim only: the simulator's lockstep clock
    steps:
      - nodes: {}                    # every step is a one-key mapping: kind -> settings
      - move: {to_mm: [0.2, 0.0], thresholds: {settling_time_s: 0.3}}
      - experiment: {file: circle-10hz, controller: asmc, thresholds: {x.rms_um: 10}}
      - compare: {experiment: circle-10hz, metric: x.rms_um, better: asmc, than: [pid, smc_eso]}

A threshold is ``{max: V}``, ``{min: V}``, both, or a bare number (a maximum). Every step takes
``name:`` (shown in the report and selected with ``--steps``) and ``set:`` (stage overrides
for that step only).

The package:

* ``lines``: the YAML with the line of every key (on pumhil's strict loader);
* ``model``, ``problems``, ``script``: the script, its steps and checks; every problem with
  its line; reading a script into typed steps;
* ``kinds/``: one class per step kind (nodes, move, experiment, soft_limit, drive_fault, stop,
  compare), each with its settings, metrics, validation, run and checks, in one table
  (:data:`STEP_KEYS`, :data:`STEP_METRICS`); ``checks``: the checks several kinds make;
* ``runner``: executing the steps through ``pumhil run``'s own code, sharing runs between
  experiment and compare steps;
* ``render``, ``junit``, ``cli``: the table, the JUnit XML, the command line.
"""

from pumhil.ops.accept.cli import add_parser, main
from pumhil.ops.accept.junit import write_junit
from pumhil.ops.accept.kinds import KINDS, STEP_KEYS, STEP_METRICS
from pumhil.ops.accept.metrics import EXPERIMENT_METRICS
from pumhil.ops.accept.model import Check, Script, ScriptError, Step
from pumhil.ops.accept.runner import run_script
from pumhil.ops.accept.script import load_script

__all__ = ["ScriptError", "Script", "Step", "Check", "load_script", "run_script", "main",
           "add_parser", "EXPERIMENT_METRICS", "STEP_KEYS", "STEP_METRICS", "KINDS", "write_junit"]
