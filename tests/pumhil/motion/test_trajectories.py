import math

import numpy as np
import pytest

from pumhil.motion import trajectories as tr


def numeric_derivative(f, t, h=1e-6):
    return (np.array(f(t + h)) - np.array(f(t - h))) / (2 * h)


@pytest.mark.parametrize("traj", [
    tr.Circle(1.0, 10.0, 3.0, 0.5),
    tr.Sine("y", 0.5, 5.0, 3.0, 0.3),
    tr.Triangle("x", 2.0, 2.0, 3.0, 0.02),
    tr.PointToPoint([(0, 0), (1, 0.5), (-0.5, 0.2)], 0.3, 0.1),
])
@pytest.mark.parametrize("t", [0.05, 0.2, 0.37, 0.61, 1.234])
def test_velocity_and_acceleration_are_derivatives_of_position(traj, t):
    vel = numeric_derivative(lambda s: traj.at(s).pos_mm, t)
    acc = numeric_derivative(lambda s: traj.at(s).vel_mm_s, t)
    np.testing.assert_allclose(traj.at(t).vel_mm_s, vel, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(traj.at(t).acc_mm_s2, acc, rtol=1e-4, atol=1e-3)


def test_circle_matches_the_paper_after_the_fade_in():
    c = tr.Circle(1.0, 10.0, 3.0, 0.5)
    t = 1.2345
    w = 2 * math.pi * 10
    r = c.at(t)
    assert r.pos_mm == pytest.approx((1 - math.cos(w * t), math.sin(w * t)))
    assert c.at(0.0).pos_mm == (0.0, 0.0)
    assert c.at(0.0).vel_mm_s == (0.0, 0.0)


def test_triangle_corners_are_blended_and_bounded():
    tri = tr.Triangle("x", 2.0, 2.0, 2.0, 0.02)
    t, pos, vel, acc = tri.table(1e-4)
    # Height 2 mm minus the blend's v*b/4 at each corner: v = 2 mm / 0.25 s = 8 mm/s.
    assert pos[:, 0].max() == pytest.approx(2.0 - 8 * 0.02 / 4, abs=1e-6)
    assert pos[:, 0].min() == pytest.approx(8 * 0.02 / 4, abs=1e-9)
    assert np.abs(vel[:, 0]).max() == pytest.approx(8.0)
    assert np.abs(acc[:, 0]).max() == pytest.approx(2 * 8 / 0.02)
    assert np.all(pos[:, 1] == 0.0)
    assert tri.at(0.0).vel_mm_s == (0.0, 0.0)


def test_point_to_point_stops_at_each_waypoint():
    p = tr.PointToPoint([(0, 0), (1, 0.5), (-0.5, 0.2)], 0.3, 0.1)
    assert p.at(0.35).pos_mm == pytest.approx((1.0, 0.5))
    assert p.at(0.35).vel_mm_s == pytest.approx((0.0, 0.0))
    assert p.at(0.8).pos_mm == pytest.approx((-0.5, 0.2))
    # Peak speed of a minimum-jerk move: 1.875 * distance / time.
    t, pos, vel, acc = p.table(1e-4)
    assert np.hypot(vel[:4000, 0], vel[:4000, 1]).max() == pytest.approx(1.875 * math.hypot(1, 0.5) / 0.3, rel=1e-3)


def test_reference_holds_after_the_end():
    c = tr.Circle(1.0, 1.0, 1.3, 0.1)
    end = c.at(5.0)
    assert end.vel_mm_s == (0.0, 0.0) and end.acc_mm_s2 == (0.0, 0.0)
    assert end.pos_mm == pytest.approx(c.at(1.3).pos_mm)


def test_csv_trajectory_with_and_without_derivatives(tmp_path):
    t = np.arange(0, 1.0001, 0.001)
    x = 0.5 * np.sin(2 * np.pi * t)
    y = 0.25 * t * t
    f = tmp_path / "path.csv"
    f.write_text("t_s,x_mm,y_mm\n" + "\n".join(f"{a},{b},{c}" for a, b, c in zip(t, x, y)))
    traj = tr.Tabulated(f)
    r = traj.at(0.4005)
    # linear interpolation: h^2/8 |x''|
    assert r.pos_mm[0] == pytest.approx(0.5 * math.sin(2 * math.pi * 0.4005), abs=1e-5)
    assert r.vel_mm_s[0] == pytest.approx(math.pi * math.cos(2 * math.pi * 0.4005), rel=1e-3)
    assert r.acc_mm_s2[1] == pytest.approx(0.5, rel=1e-3)


@pytest.mark.parametrize("content, message", [
    ("t_s,x_mm\n0,1\n", "missing column 'y_mm'"),
    ("t_s,x_mm,y_mm\n0,0,0\n0.001,abc,0\n", "line 3: x_mm: not a number"),
    ("t_s,x_mm,y_mm\n0,0,0\n0.001,nan,0\n", "not finite"),
    ("t_s,x_mm,y_mm\n0,0,0\n0.002,0,0\n0.001,0,0\n", "t_s must increase"),
    ("t_s,x_mm,y_mm\n0,0,0\n0.001,0,0,5\n", "expected 3 values"),
])
def test_bad_csv_names_file_and_line(tmp_path, content, message):
    f = tmp_path / "bad.csv"
    f.write_text(content)
    with pytest.raises(tr.CsvTrajectoryError, match=message) as exc:
        tr.Tabulated(f)
    assert "bad.csv" in str(exc.value)


def test_check_limits_names_axis_time_and_value():
    c = tr.Circle(1.0, 10.0, 2.0, 0.5)
    v = tr.check_limits(c, stroke_mm=9.5, velocity_mm_s=50.0, acceleration_mm_s2=1e5)
    assert v is not None and v.quantity == "velocity"
    assert abs(v.value) > 50.0
    assert abs(c.at(v.t_s).vel_mm_s["xy".index(v.axis)]) == pytest.approx(abs(v.value))
    assert f"axis {v.axis} at t = {v.t_s:.3f} s: velocity" in v.describe()
    assert tr.check_limits(c, 9.5, 100.0, 5000.0) is None
    assert tr.check_limits(tr.Circle(6.0, 0.1, 20.0, 0.5), 9.5, 100.0, 5000.0).quantity == "position"


def test_csv_bounds_are_checked_while_reading(tmp_path, monkeypatch):
    monkeypatch.setattr(tr, "MAX_CSV_ROWS", 100)
    f = tmp_path / "long.csv"
    f.write_text("# a comment\nt_s,x_mm,y_mm\n" + "".join(f"{i / 1000},0,0\n" for i in range(10_000)))
    with pytest.raises(tr.CsvTrajectoryError, match=r"long.csv: line 103: more than 100 samples"):
        tr.Tabulated(f)  # line 103: the 101st sample, not the end of the file
    f.write_text("t_s,x_mm,y_mm\n0,0,0\n1e9,0,0\n")
    with pytest.raises(tr.CsvTrajectoryError, match=r"line 3: t_s 1e\+09 s is beyond the limit of 3600 s"):
        tr.Tabulated(f)
    monkeypatch.setattr(tr, "MAX_CSV_BYTES", 1000)
    f.write_text("t_s,x_mm,y_mm\n" + "0,0,0\n" * 200)
    with pytest.raises(tr.CsvTrajectoryError, match=r"larger than the limit of 0.001 MB"):
        tr.Tabulated(f)


def test_a_tabulated_path_samples_as_its_at(tmp_path):
    """table() is vectorised for long paths: the same values as at() on the grid."""
    f = tmp_path / "p.csv"
    t = np.linspace(0, 0.5, 37)
    f.write_text("t_s,x_mm,y_mm\n" + "".join(f"{a},{np.sin(7 * a)},{a * a}\n" for a in t))
    traj = tr.Tabulated(f)
    tg, pos, vel, acc = traj.table(0.001)
    tg2, pos2, vel2, acc2 = tr.Trajectory.table(traj, 0.001)
    for a, b in ((tg, tg2), (pos, pos2), (vel, vel2), (acc, acc2)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
