"""The sim-to-real pipeline of ``benchmarks/sim_to_real.py`` end to end on simrover's ArduPilot
flavour (what CI can run; the real autopilot's records are in ``benchmarks/data/sim2real/``):
the courses are laid out as the paper's, every mode drives one course with ``ugvlearn drive``
and records it, the env replays the same course from the same start, and the report's table,
checks and three figures come from the records alone. Then the constants ``ugvlearn.guided``
ships fit the committed SITL log within 0.1 % as well as their neighbours on the fit's grid."""

import dataclasses
import math

import numpy as np
import pytest
from rover_helpers import load_benchmark

from ugvlearn import guided, world
from ugvlearn.autopilot import sim_to_real as s2r
from ugvlearn.autopilot.drive.policy import load_run_env
from ugvlearn.demo import shipped_run

POLICY = shipped_run("ardupilot")
LEVELS = load_run_env(POLICY).v_max_choices
"""The shipped policy's speeds (its levels, or the ends of its v_max range); a fixed setting at
each is driven beside it."""
COURSE = "two obstacles"
"""The course CI drives, as ``tests/test_ardupilot_sitl.py`` drives it on SITL. (On the
one-obstacle course the policy's choice flips near the obstacle: one run on simrover and its
twin differ there by 8 % in time and correlate 0.89, while SITL's three runs and theirs agree:
benchmarks/RESULTS.md.)"""
ONE_RUN_CORRELATION = 0.85
"""What one run's speed profile must correlate with its twin's. The benchmark's criterion,
0.9, is a mean over runs; one run can miss it by a single choice. Near the first obstacle the
policy slows for one step only if the step falls within about 0.2 m of where the twin's does;
on a busy machine a telemetry sample 60 ms late moves every later step 0.2 m on, the choice
flips, and the pair correlates 0.88-0.89 (0.97-0.99 otherwise)."""


@pytest.mark.parametrize("name", list(s2r.COURSES))
def test_a_course_is_laid_out_ahead_of_the_rover_wherever_it_stands(name):
    yaw = math.radians(95)
    wm = s2r.course_map(name, (3.0, -2.0), yaw)
    c = s2r.COURSES[name]
    assert np.allclose(wm.goal - wm.start, c.length * np.array([math.cos(yaw), math.sin(yaw)]))
    w = world.World(wm)
    for a, b, d in c.obstacles:                     # each obstacle where the course says
        ahead = np.array([math.cos(yaw), math.sin(yaw)])
        centre = wm.start + a * ahead + b * np.array([-ahead[1], ahead[0]])
        assert w.clearance(centre) == 0.0
        assert w.clearance(centre + (d / 2 + 0.3) * ahead) > 0.1
        assert abs(b) < d / 2 + 0.25, "the straight line must not pass clear of it"
    assert w.clearance(wm.start) > 1.0 and w.clearance(wm.goal) > 1.0


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """One run of every mode on :data:`COURSE` on simrover, and the env's twins."""
    root = tmp_path_factory.mktemp("s2r")
    script = load_benchmark("sim_to_real")
    script.main(["drive", "--simrover", "--courses", COURSE, "--runs", "1",
                 "--policy", POLICY, "--out", str(root)])
    script.main(["env", "--policy", POLICY, "--out", str(root), "--world", "simrover"])
    return root, s2r.read_records(str(root))


def test_every_mode_is_recorded_in_both_worlds_and_reaches_the_goal(records):
    _, recs = records
    modes = {"policy", "baseline"} | {f"fixed {v:g}" for v in LEVELS}
    for w in ("simrover", "env"):
        got = {r.mode for r in s2r.group(recs, world=w, course=COURSE)}
        assert got == modes, w
    for r in recs:
        assert r.reached, (r.world, r.mode, r.meta)
        assert r.meta["min_clearance"] > 0.25, (r.world, r.mode)
        assert np.all(np.diff(r.column("time")) > 0)


def test_the_twins_agree_in_time_and_speed_profile(records):
    _, recs = records
    [row] = s2r.criteria(recs, vehicle="simrover")
    assert row["all reached"] and row["clear"]
    assert abs(row["env vs vehicle"]) <= 0.10, row
    assert row["speed correlation"] >= ONE_RUN_CORRELATION, row
    for mode in ("baseline", f"fixed {min(LEVELS):g}"):     # a fixed setting's twin too
        a, = s2r.group(recs, world="simrover", mode=mode)
        b, = s2r.group(recs, world="env", mode=mode)
        assert abs(b.travel_time / a.travel_time - 1) <= 0.10, mode


def test_the_policy_beats_the_baseline_and_its_slowest_level(records):
    _, recs = records
    [row] = s2r.criteria(recs, vehicle="simrover")
    assert row["slowest level"] == f"fixed {min(LEVELS):g}"
    assert row["vs baseline"] >= 0.20, row
    assert row["vs slowest level"] >= 0.05, row


def test_the_report_is_made_from_the_records_alone(records, tmp_path):
    root, recs = records
    table = s2r.report(str(root), str(tmp_path), vehicle="simrover")
    assert (tmp_path / "sim_to_real.md").read_text(encoding="utf-8").strip() == table
    for fig in ("fig9_paths.png", "fig10_profiles.png", "fig11_sim_to_real.png"):
        assert (tmp_path / fig).stat().st_size > 10_000, fig
    rows = [ln for ln in table.splitlines() if ln.startswith(f"| simrover | {COURSE}")]
    assert len(rows) == 4
    base, = s2r.group(recs, world="simrover", mode="baseline")
    assert f"{base.travel_time:.2f} +- 0.00" in next(r for r in rows if "| baseline |" in r)


def test_the_profile_follows_the_course_not_the_clock(records):
    _, recs = records
    r, = s2r.group(recs, world="simrover", mode="baseline")
    s, v = s2r.profile(r, "speed", ds=0.5)
    assert s[0] == 0.0 and s[-1] >= s2r.COURSES[COURSE].length - 1.0
    assert np.all(np.diff(s) == 0.5)
    assert 1.2 < np.median(v) < 1.6                         # the baseline's 1.5 m/s


# ---------------------------------------------------------------------- the vehicle's fit
def test_the_shipped_constants_fit_the_sitl_log_best_near_them_with_small_residuals():
    fit = load_benchmark("fit_vehicle")
    logs = fit.read_log(fit.LOG)
    params = guided.params_from(guided.read_parm(fit.PARAMS))
    assert set(logs) == set(fit.MANOEUVRES) and all(len(v) > 100 for v in logs.values())
    shipped = fit.Constants(guided.SitlRover().rate_tau, guided.SitlRover().delay)
    # as good as its neighbours on fit.GRID, within 0.1 % (on this log the grid is flat near
    # them; the whole grid, 42 points, is what `python benchmarks/fit_vehicle.py` searches)
    least = fit.cost(logs, params, shipped)
    for field, values in fit.GRID.items():
        i = values.index(getattr(shipped, field))
        for j in (i - 1, i + 1):
            if 0 <= j < len(values):
                neighbour = dataclasses.replace(shipped, **{field: values[j]})
                assert least < 1.001 * fit.cost(logs, params, neighbour), neighbour
    assert least < fit.cost(logs, params, fit.Constants())
    for name, log in logs.items():
        ev, er = fit.errors(name, log, fit.simulate(name, log, params, shipped))
        assert np.sqrt(np.mean(ev ** 2)) < 0.25, name               # m/s
        assert math.degrees(np.sqrt(np.mean(er ** 2))) < 4.0, name  # deg/s


# ---------------------------------------------------------------------- the env against itself
def test_spread_drives_each_course_from_nearby_starts_and_says_how_alike_the_runs_are(capsys):
    bench = load_benchmark("sim_to_real")
    bench.main(["spread", "--policy", POLICY, "--fixed", "3", "--starts", "2"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "between runs" in ln]
    assert [ln.split()[0] for ln in lines] == [c.split()[0] for c in s2r.COURSES]
    for ln in lines:
        corr = float(ln.split("between runs ")[1].split()[0])
        assert 0.9 < corr <= 1.0 and "reached 2/2" in ln, ln   # a fixed 3 m/s: alike
