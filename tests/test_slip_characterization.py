"""The sphere-on-wall slip study (thesis Secs. 3.4.4, 3.4.5, 3.9; Figs. 3.4-3.6, 3.11)."""

import dataclasses
import json

import numpy as np
import pytest

from grab_suite import cli
from grab_suite.analysis import slip_characterization as sc
from grab_suite.physics_defaults import DEFAULT

# A reduced sweep: coarse below and above, two forces around m*g/mu = 4.12 N.
FORCES = (0.0, 2.0, 3.5, 3.9, 4.05, 4.2, 4.4, 10.0, 100.0)
G = 9.80665  # standard gravity (ISO 80000-3), physics_defaults.DEFAULT.gravity


@pytest.fixture(scope="module")
def sweeps():
    return {tc: sc.sweep(tc, forces=FORCES, duration=1.0) for tc in sc.THESIS_TIME_CONSTANTS}


def test_analytic_threshold_is_mg_over_mu():
    assert sc.analytic_threshold(0.42, 1.0) == pytest.approx(0.42 * G)
    assert sc.analytic_threshold(0.42, 0.5) == pytest.approx(2 * 0.42 * G)
    # The thesis's 4.1-4.2 N (Sec. 3.4.5) brackets it for its 0.42 kg, mu = 1.
    lo, hi = sc.THESIS_THRESHOLD_RANGE_N
    assert lo < sc.analytic_threshold() < hi


@pytest.mark.parametrize("tc", sc.THESIS_TIME_CONSTANTS)
def test_detected_threshold_within_3_percent_of_mg_over_mu(sweeps, tc):
    result = sweeps[tc]
    analytic = sc.analytic_threshold(sc.THESIS_MASS_KG, 1.0)
    assert result.analytic_threshold_N == pytest.approx(analytic)
    assert abs(result.detected_threshold_N / analytic - 1) < 0.03
    lo, hi = result.bracket_N
    assert hi == result.detected_threshold_N
    assert hi - lo <= sc.DEFAULT_REFINE_TOL * hi  # refined well under 1%
    assert result.non_monotone_N == ()
    # The thesis's 4.1 N slips, 4.2 N holds (Sec. 3.4.5).
    assert lo > 4.05 and hi < 4.2


@pytest.mark.parametrize("tc", sc.THESIS_TIME_CONSTANTS)
def test_constant_slip_gives_no_crossings_and_calibrates_the_frequency(sweeps, tc):
    result = sweeps[tc]
    calibration = result.calibration
    assert calibration.gap_hz[0] == 0.0  # holding runs never lose contact
    assert 0.0 < calibration.threshold_hz < calibration.gap_hz[1]
    assert 0.0 < calibration.window_threshold_hz < calibration.window_gap_hz[1]
    above = [r for r in result.runs if r.force_N > result.detected_threshold_N]
    assert above and all(r.crossings == 0 for r in above)
    assert 0.0 in result.frequency_misses_N  # F = 0 never touches: no crossings


@pytest.mark.parametrize("tc", sc.THESIS_TIME_CONSTANTS)
def test_force_well_above_threshold_shows_constant_slip_only(tc):
    run = sc.simulate_wall_sphere(20.0, tc, duration=1.0)
    assert not run.accelerating and not run.non_constant_slip(1.0)
    assert run.crossings <= 2
    assert abs(run.acceleration_m_s2) < 1e-6
    # Constant creep of the order of mm/s (thesis Sec. 3.4.5), linear in time.
    assert 1e-4 < run.slip_rate_m_s < 2e-2
    line = np.polyval(np.polyfit(run.times[200:], run.height[200:], 1), run.times[200:])
    assert np.max(np.abs(run.height[200:] - line)) < 1e-6
    assert run.final_distance_m < 0  # stays in contact


def test_smaller_time_constant_creeps_less():
    # Thesis Sec. 3.4.5, Fig. 3.6.
    slow = sc.simulate_wall_sphere(10.0, 0.02, duration=1.0)
    fast = sc.simulate_wall_sphere(10.0, 0.005, duration=1.0)
    assert fast.slip_rate_m_s < 0.5 * slow.slip_rate_m_s
    assert fast.final_distance_m > slow.final_distance_m  # less penetration (Fig. 3.5)


@pytest.mark.parametrize("tc", sc.THESIS_TIME_CONSTANTS)
def test_force_well_below_threshold_slides_off(tc):
    run = sc.simulate_wall_sphere(2.0, tc, duration=1.0)
    assert run.accelerating and run.non_constant_slip()
    # Newton with the friction cone saturated: a = (m g - mu F) / m.
    expected = (sc.THESIS_MASS_KG * G - 2.0) / sc.THESIS_MASS_KG
    assert run.acceleration_m_s2 == pytest.approx(expected, rel=0.05)
    assert run.height[-1] < -1.0
    assert run.crossing_frequency_hz > 5.0  # the contact distance oscillates


def test_free_sphere_rolls_down_instead():
    # Why rotation is locked: a free sphere rolls at 5/7 g for any force here.
    run = sc.simulate_wall_sphere(20.0, 0.005, duration=0.5, rotate=True)
    assert run.accelerating
    assert run.acceleration_m_s2 == pytest.approx(5 / 7 * G, rel=0.05)


def test_invalid_inputs():
    with pytest.raises(ValueError, match="force_N"):
        sc.simulate_wall_sphere(-1.0, 0.005)
    with pytest.raises(ValueError, match="time_constant"):
        sc.simulate_wall_sphere(5.0, 0.0)
    with pytest.raises(ValueError, match="every force"):
        sc.sweep(0.005, forces=(10.0, 20.0), duration=0.3)


def test_default_forces_cover_the_thesis_range():
    forces = sc.default_forces()
    assert forces[0] == 0.0 and forces[-1] == 100.0
    assert {4.1, 4.2} <= set(forces.tolist())
    near = forces[np.abs(forces / sc.analytic_threshold() - 1) < 0.05]
    assert len(near) >= 8 and not np.any(np.isclose(near, sc.analytic_threshold()))


def _noslip(params=DEFAULT):
    """``params`` with dm_control's NoSlip (composer/arena.xml: 5 iterations, tolerance 0)."""
    return dataclasses.replace(params, noslip_iterations=5, noslip_tolerance=0.0)


def _off(params=DEFAULT):
    return dataclasses.replace(params, noslip_iterations=0)


def test_noslip_removes_the_creep_where_it_acts_and_keeps_the_threshold():
    sliding_only = dataclasses.replace(DEFAULT, condim=3)
    creep = sc.simulate_wall_sphere(20.0, 0.005, duration=0.5, params=_off(sliding_only))
    held = sc.simulate_wall_sphere(20.0, 0.005, duration=0.5, params=_noslip(sliding_only))
    assert creep.slip_rate_m_s > 1e-3  # soft contact: mm/s creep (thesis Sec. 3.4.5)
    assert abs(held.slip_rate_m_s) < 1e-9 and abs(held.height[-1]) < 1e-9  # NoSlip: none
    # Below the threshold NoSlip cannot hold the sphere: it still slides off.
    falling = sc.simulate_wall_sphere(2.0, 0.005, duration=0.5, params=_noslip(sliding_only))
    expected = (sc.THESIS_MASS_KG * G - 2.0) / sc.THESIS_MASS_KG
    assert falling.acceleration_m_s2 == pytest.approx(expected, rel=0.05)
    # So the threshold stays at m*g/mu.
    result = sc.sweep(0.005, forces=FORCES, duration=0.5, params=_noslip(sliding_only))
    assert abs(result.error_percent) < 3
    assert result.constant_slip_rate_range_m_s[1] < 1e-9


def test_noslip_leaves_the_condim_6_wall_sphere_as_it_is():
    # MuJoCo's NoSlip does not act on the locked sphere's condim-6 contact:
    # creep, penetration and crossings are those of the soft contact.
    for force in (4.1, 20.0):
        off = sc.simulate_wall_sphere(force, 0.005, duration=0.5, params=_off())
        on = sc.simulate_wall_sphere(force, 0.005, duration=0.5, params=_noslip())
        assert on.slip_rate_m_s == pytest.approx(off.slip_rate_m_s, rel=1e-6)
        assert on.final_distance_m == pytest.approx(off.final_distance_m, rel=1e-6)
        assert on.crossings == off.crossings


def test_characterize_writes_json_and_figures(tmp_path):
    report = sc.characterize(
        tmp_path, forces=FORCES, duration=0.6, display_forces=(4.1, 10.0), progress=False
    )
    with open(tmp_path / "slip_characterization.json") as f:
        data = json.load(f)
    assert data == json.loads(json.dumps(report))
    for key in ("0.02", "0.005"):
        entry = data[key]
        for field in (
            "analytic_threshold_N",
            "detected_threshold_N",
            "frequency_threshold_hz",
            "constant_slip_rate_m_s",
            "sweep",
        ):
            assert field in entry
        assert len(entry["sweep"]) == len(FORCES)
        assert abs(entry["error_percent"]) < 3
    assert data["physics"]["solimp"] == list(DEFAULT.solimp)
    assert data["physics"]["noslip_iterations"] == DEFAULT.noslip_iterations
    assert len(data["figures"]) == 4
    for name in data["figures"]:
        assert (tmp_path / name).stat().st_size > 1000
    # With and without dm_control's NoSlip, at the physics defaults' condim
    # 6 and at condim 3 (sliding friction only).
    rows = data["noslip_comparison"]["rows"]
    table = {(r["time_constant_s"], r["condim"], r["noslip_iterations"]): r for r in rows}
    assert set(table) == {(t, c, n) for t in (0.02, 0.005) for c in (6, 3) for n in (0, 5)}
    for tc in (0.02, 0.005):
        main = data[f"{tc:g}"]
        off, on = table[tc, 6, 0], table[tc, 6, 5]
        assert on["detected_threshold_N"] == main["detected_threshold_N"]  # the main sweep
        assert on["detected_threshold_N"] == pytest.approx(off["detected_threshold_N"])
        assert on["constant_slip_rate_m_s"] == pytest.approx(off["constant_slip_rate_m_s"])
        assert table[tc, 3, 0]["constant_slip_rate_m_s"] > 1e-3  # creep
        assert abs(table[tc, 3, 5]["constant_slip_rate_m_s"]) < 1e-9  # none
        for row in (table[tc, c, n] for c in (6, 3) for n in (0, 5)):
            assert abs(row["error_percent"]) < 3
            assert row["frequency_gap_hz"][0] == 0.0  # holding runs never cross
            assert row["slipping_frequency_hz"][1] > 5.0  # slipping runs oscillate
    report_md = (tmp_path / "report.md").read_text()
    assert "NoSlip" in report_md and report_md.count("\n| 0.005 |") == 5


def test_cli_quick(tmp_path, capsys):
    assert cli.main(["slip-characterize", "--out", str(tmp_path), "--quick"]) == 0
    out = capsys.readouterr().out
    assert "T = 0.005 s: detected" in out and "report:" in out
    data = json.loads((tmp_path / "slip_characterization.json").read_text())
    assert abs(data["0.005"]["error_percent"]) < 3 and abs(data["0.02"]["error_percent"]) < 3
