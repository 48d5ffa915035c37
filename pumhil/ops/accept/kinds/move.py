"""``move``: a slow move to a point and a dwell there: settling time, noise floor, final error."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from pumhil.config import Experiment, StageConfig
from pumhil.ops.accept.checks import exit_check, experiment_checks, read_records, threshold_check
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.metrics import experiment_units
from pumhil.ops.accept.model import Check, Step
from pumhil.rt.phases import Phase

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner

MOVE_METRICS = {"settling_time_s": ("s", "time after the move until |error| stays inside the band"),
                "noise_um": ("µm", "position noise (RMS about the mean) in the settled dwell, larger axis"),
                "final_error_um": ("µm", "mean |error| in the settled dwell, larger axis"),
                **experiment_units()}
#: settled samples needed for the noise and the final error
MIN_SETTLED = 10


@dataclass
class Move(base.StepKind):
    """A point-to-point move generated from ``from_mm`` to ``to_mm``, then ``dwell_s``."""

    kind = "move"
    keys = ("from_mm", "to_mm", "speed_mm_s", "dwell_s", "band_um", "controller", "thresholds")
    metrics = MOVE_METRICS

    stage: StageConfig
    controller: str
    experiment: Experiment
    segment_s: float
    band_um: float

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> Move | None:
        n0 = len(ctx.v.problems)
        c, v = step.cfg, ctx.v
        stage = base.step_stage(ctx, step)
        ctrl = base.controller(ctx, step, where)
        to = v.point(c, "to_mm", where) if "to_mm" in c else None
        if "to_mm" not in c:
            v.err(step.line, f"{where}: to_mm: is required ([x_mm, y_mm])")
        frm = v.point(c, "from_mm", where) if "from_mm" in c else (0.0, 0.0)
        speed = v.optional(c, "speed_mm_s", where, 1.0, lo=0.0, lo_open=True, hi=50.0)
        dwell = v.optional(c, "dwell_s", where, 0.5, lo=0.05, hi=60.0)
        band = v.optional(c, "band_um", where, 2.0, lo=0.0, lo_open=True)
        if stage is None or to is None or frm is None or speed is None or dwell is None:
            return None
        dist = max(abs(to[0] - frm[0]), abs(to[1] - frm[1]))
        seg = max(0.1, dist / speed)
        data = {"description": f"acceptance move {frm} -> {to} mm",
                "duration_s": round(seg + dwell, 6),
                "trajectory": {"kind": "point_to_point", "waypoints_mm": [list(frm), list(to)],
                               "segment_s": round(seg, 6), "dwell_s": round(dwell, 6)},
                "evaluation": {"start_s": round(seg, 6)}}
        exp = base.generated(ctx, step, where, "move", data, stage)
        if len(v.problems) > n0 or ctrl is None or exp is None or band is None:
            return None
        return cls(stage, ctrl, exp, seg, band)

    def default_name(self, step: Step) -> str:
        return f"move to {step.cfg.get('to_mm')} mm"

    def run(self, runner: Runner, step: Step) -> None:
        res = runner.run(step, self.stage, self.experiment, self.controller, tag="move")
        exit_check(step, res)
        vals = self.measure(*read_records(res.out))
        band = self.band_um
        for metric, th in step.thresholds.items():
            if metric in vals:
                note = "" if vals[metric] is not None else f"never stayed within ±{band:g} µm"
                step.checks.append(threshold_check(metric, th, vals[metric],
                                                   MOVE_METRICS[metric][0], note))
        experiment_checks(step, res.metrics)
        if not step.thresholds:
            settle = vals["settling_time_s"]
            step.checks.append(Check("settling_time_s", settle, f"settles within ±{band:g} µm",
                                     settle is not None, "s"))

    def measure(self, c: dict[str, int], d: Any) -> dict[str, float | None]:
        """Settling time after the move, noise and final error in the settled dwell (µm)."""
        exp = d[d[:, c["phase"]] == Phase.EXPERIMENT]
        t = exp[:, c["t_s"]]
        ex = (exp[:, c["pos_x_mm"]] - exp[:, c["ref_x_mm"]]) * 1000.0
        ey = (exp[:, c["pos_y_mm"]] - exp[:, c["ref_y_mm"]]) * 1000.0
        seg = self.segment_s
        dwell = t >= seg - 1e-9
        out: dict[str, float | None] = {"settling_time_s": None, "noise_um": None,
                                        "final_error_um": None}
        if not dwell.any():
            return out
        td, exd, eyd = t[dwell], ex[dwell], ey[dwell]
        outside = (np.abs(exd) > self.band_um) | (np.abs(eyd) > self.band_um)
        if outside[-1]:
            return out
        last_out = np.nonzero(outside)[0]
        i0 = (last_out[-1] + 1) if len(last_out) else 0
        out["settling_time_s"] = float(td[i0] - seg)
        if len(td) - i0 >= MIN_SETTLED:
            ts = td[i0:] - td[i0]
            settled = exp[dwell][i0:]
            out["noise_um"] = max(_detrended_std(settled[:, c[col]] * 1000.0, ts)
                                  for col in ("pos_x_mm", "pos_y_mm"))
            out["final_error_um"] = float(max(abs(np.mean(exd[i0:])), abs(np.mean(eyd[i0:]))))
        return out


def _detrended_std(q: Any, t: Any) -> float:
    """What is left of a position after a quadratic trend: the slow creep of a settling axis
    is not noise."""
    return float(np.std(q - np.polyval(np.polyfit(t, q, 2), t)))
