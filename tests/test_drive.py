"""drive: the car policy on the PyBullet racecar, the road geometry, the bicycle comparison."""

from __future__ import annotations

import importlib.util
import json
import math
import sys

import numpy as np
import pytest

from fpl_verify.cli import main
from fpl_verify.errors import BadInput
from fpl_verify.files import load_policy
from fpl_verify.simulate import simulate
from fpl_verify.vehicle import DriveSettings, Road, bicycle_run, car_model, goal_times

needs_pybullet = pytest.mark.skipif(importlib.util.find_spec("pybullet") is None,
                                    reason="pybullet is not installed (the sim extra)")

QUIET = dict(gps_sigma=0.0, heading_sigma=0.0, speed_sigma=0.0, steer_sigma=0.0)


@pytest.fixture(scope="module")
def car_policy(examples_dir):
    return load_policy(examples_dir / "car.learned.policy.json")


@pytest.fixture(scope="module")
def vehicle(car_policy):
    from fpl_verify.vehicle import Vehicle

    with Vehicle(car_model(car_policy), DriveSettings(duration=3.0, **QUIET)) as v:
        yield v


def test_car_model_read_off_the_dynamics(car_policy, examples_dir):
    m = car_model(car_policy)
    assert m.v0 == pytest.approx(10.0) and m.wheelbase == pytest.approx(3.0)
    assert m.u_hi == (1.0, 3.0)
    with pytest.raises(BadInput, match="states and 2 inputs|bicycle"):
        car_model(load_policy(examples_dir / "ducted_fan.learned.policy.json"))


def test_not_a_car_policy_is_bad_input(examples_dir, tmp_path, capsys):
    d = json.loads((examples_dir / "car.json").read_text())
    d["dynamics"]["y"] = "(v0 + v) * cos(a)"  # 4 states, 2 inputs, but not the bicycle model
    pol = json.loads((examples_dir / "car.learned.policy.json").read_text())
    pol["problem"] = d
    bad = tmp_path / "odd.policy.json"
    bad.write_text(json.dumps(pol))
    assert main(["drive", str(bad), "--runs", "1"]) == 3
    assert main(["drive", str(examples_dir / "ducted_fan.learned.policy.json")]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "not the bicycle car model" in err[0] and "2 inputs" in err[1]


def test_bad_settings_are_refused(examples_dir, capsys):
    pol = str(examples_dir / "car.learned.policy.json")
    for extra in (["--period", "0.001"], ["--period", "0.051"], ["--duration", "-1"],
                  ["--gps-noise", "nan"], ["--runs", "0"], ["--road", "curve", "--radius", "0"]):
        assert main(["drive", pol, *extra]) == 3, extra
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 6 and all(e.startswith("fpl-verify drive:") for e in err)


def test_missing_pybullet_is_one_line_exit_3(examples_dir, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pybullet", None)  # import pybullet raises ImportError
    assert main(["drive", str(examples_dir / "car.learned.policy.json"), "--runs", "1"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pybullet is not installed" in err[0]


@pytest.mark.parametrize("road", [Road("straight"), Road("curve", 50.0), Road("curve", 400.0)])
def test_road_frame_inverts_the_pose(road):
    for y, a, s in [(0.0, 0.0, 0.0), (1.5, 0.3, 20.0), (-2.0, -1.0, 60.0), (0.7, 2.5, 5.0)]:
        px, py, yaw = road.pose(y, a, s)
        yy, aa, ss = road.frame(px, py, yaw)
        assert (float(yy), float(aa), float(ss)) == pytest.approx((y, a, s), abs=1e-9)
    if road.kind == "curve":  # a point left of the arc's start is inside the curve: y > 0
        assert float(road.frame(0.0, 1.0, 0.0)[0]) == pytest.approx(1.0)
        assert float(road.frame(road.radius, road.radius, math.pi / 2)[1]) == pytest.approx(0.0)


def test_bicycle_run_on_the_straight_road_is_the_problems_closed_loop(car_policy):
    m = car_model(car_policy)
    x0 = [1.2, -0.8, 0.4, -0.3]
    b = bicycle_run(car_policy, m, Road("straight"), x0, 4.0, step=0.01)
    t = simulate(car_policy, x0, step=0.01, horizon=4.0)
    np.testing.assert_allclose(b.states, t.states, atol=1e-9)


def test_goal_times():
    t = np.arange(5.0)
    X = np.array([[1.0], [0.0], [1.0], [0.0], [0.0]])
    assert goal_times(t, X, np.array([-0.5]), np.array([0.5])) == (1.0, 3.0)
    assert goal_times(t, X[:3], np.array([-0.5]), np.array([0.5])) == (1.0, None)


@needs_pybullet
def test_geometry_and_speed(vehicle):
    """The URDF's wheelbase scaled to L; the car rolls at v0 with the measured radius."""
    g = vehicle.geometry
    assert g.wheelbase * g.scale == pytest.approx(3.0)
    assert vehicle.r_eff == pytest.approx(g.wheel_radius * g.scale, rel=0.02)
    b = 0.2
    assert vehicle.bicycle_b(*vehicle.ackermann(b)) == pytest.approx(b)
    left, right = vehicle.ackermann(b)
    assert left > math.atan(b) > right > 0  # the inner (left) wheel turns more


@needs_pybullet
def test_no_steering_keeps_the_offset(vehicle, car_policy):
    """Start at y0 with heading 0 and no input: the car goes straight at v0 and the measured
    lateral deviation stays y0."""
    zero = car_policy.with_theta(np.zeros_like(car_policy.theta))
    run = vehicle.run(zero, Road("straight"), [1.5, 0.0, 0.0, 0.0], np.random.default_rng(0))
    assert np.all(np.abs(run.states[:, 0] - 1.5) < 0.05), run.states[:, 0]
    assert np.all(np.abs(run.states[:, 1]) < 0.2)  # speed v0 + v with v ~ 0
    assert np.all(np.abs(run.states[:, 2]) < 0.01)
    travelled = run.path[-1, 0] - run.path[0, 0]
    assert travelled == pytest.approx(10.0 * 3.0, rel=0.02)
    assert not run.ok  # y = 1.5 is outside G


@needs_pybullet
def test_learned_policy_reduces_the_deviation(vehicle, car_policy):
    rng = np.random.default_rng(1)
    for x0 in ([1.5, 0.0, 0.0, 0.0], [-1.5, 1.0, 0.3, 0.2]):
        run = vehicle.run(car_policy, Road("straight"), x0, rng)
        assert abs(run.states[-1, 0]) < 0.3 * abs(x0[0]), run.states[-1]
        assert abs(run.states[-1, 1]) < 0.5  # and the speed is back near v0


@needs_pybullet
def test_cli_json(examples_dir, tmp_path, capsys):
    plot = tmp_path / "d.png"
    rc = main(["drive", str(examples_dir / "car.learned.policy.json"), "--road", "curve",
               "--runs", "1", "--duration", "2", "--json", "--plot", str(plot)])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1) and (rc == 0) == (out["kept_goal"] == 1)
    assert out["road"] == {"kind": "curve", "radius": 100.0} and out["runs"] == 1
    run = out["per_run"][0]
    assert set(run) >= {"x0", "ok", "kept_from", "max_abs_y", "bicycle"}
    assert out["vehicle"]["wheelbase"] == pytest.approx(3.0)
    assert plot.stat().st_size > 10_000
