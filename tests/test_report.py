"""beatup_report: bags read back into the arrays they were written from, and a report whose
numbers are those computed from the bag.

The bags are synthetic (tests/synthetic_bag.py: the beater model under a PD law, written by
the rosbags writer), so the truth is known without a ROS graph.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_bag import write_synthetic_bag

from beatup_control.metrics import GOALS, goals, pick_metrics, summarize
from beatup_control.offline import ROWS
from beatup_control.tools.bagdata import read_bag, read_bags
from beatup_control.tools.report import (
    PLOTS,
    STARTING_MARK_GOAL,
    format_value,
    main,
    normalised_jumps,
    physical_values,
    write_report,
)
from beatup_sim import paper

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
MARK = 'starting mark: max dev. from the set velocity'


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('bags')
    closed = write_synthetic_bag(root / 'closed_loop', picks=6, feedback=True)
    baseline = write_synthetic_bag(root / 'baseline', picks=6, feedback=False)
    return {'closed_loop': (root / 'closed_loop', closed),
            'baseline': (root / 'baseline', baseline)}


@pytest.fixture(scope='module')
def report(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp('report')
    return write_report([bags['closed_loop'][0], bags['baseline'][0]], out)


def truth_summary(truth, skip=10):
    pm = pick_metrics(truth.t, truth.theta, truth.omega, truth.nominal_position,
                      truth.nominal_velocity, truth.effort, truth.shaft_angle, truth.impacts,
                      torque_limit=40.0)
    return pm, summarize(pm, skip=skip, set_velocity=3.0,
                         from_rest=bool(truth.shaft_speed[0] == 0.0))


def test_bag_reads_back_into_the_arrays_it_was_written_from(bags):
    path, truth = bags['closed_loop']
    data = read_bag(path)
    js, cmd, ref = data.joint_states, data.commands, data.reference
    np.testing.assert_array_equal(js.t, truth.t)
    for got, want in [(js.theta, truth.theta), (js.omega, truth.omega),
                      (js.effort, truth.effort), (js.shaft_angle, truth.shaft_angle),
                      (js.shaft_speed, truth.shaft_speed), (cmd.torque, truth.torque),
                      (ref.position, truth.ref_position), (ref.velocity, truth.ref_velocity),
                      (ref.acceleration, truth.ref_acceleration),
                      (ref.feedforward, truth.feedforward),
                      (ref.nominal_position, truth.nominal_position),
                      (ref.nominal_velocity, truth.nominal_velocity)]:
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(cmd.t, truth.t)
    assert np.isnan(ref.nominal_feedforward).all()  # points[1] carries no effort
    assert data.impacts == truth.impacts and len(truth.impacts) > 6
    assert data.namespace == '' and data.label == 'closed_loop'
    assert data.diagnostic_float('torque_limit') == 40.0
    assert data.diagnostics[0].name == '/loom_sim' and data.diagnostics[0].level == 0
    assert data.topics['/joint_states'].count == len(truth.t)


def test_bags_read_in_worker_processes_equal_those_read_here(bags):
    paths = [bags['closed_loop'][0], bags['baseline'][0]]
    here = read_bags(paths, jobs=1)
    there = read_bags(paths, jobs=2)  # the second bag is read by a subprocess
    for a, b in zip(here, there):
        assert a.path == b.path and a.impacts == b.impacts and a.topics == b.topics
        np.testing.assert_array_equal(a.joint_states.theta, b.joint_states.theta)
        np.testing.assert_array_equal(a.reference.nominal_velocity,
                                      b.reference.nominal_velocity)
    with pytest.raises(RuntimeError, match='failed'):
        read_bags([paths[0], paths[0].parent / 'missing'], jobs=2)


def test_namespace_is_found_from_the_bag(tmp_path):
    truth = write_synthetic_bag(tmp_path / 'ns', picks=1, namespace='/loom3')
    data = read_bag(tmp_path / 'ns')
    assert data.namespace == '/loom3'
    assert len(data.joint_states.t) == len(truth.t) and data.impacts == truth.impacts
    assert '/loom3/beater/impact' in data.topics and '/diagnostics' in data.topics
    assert len(read_bag(tmp_path / 'ns', namespace='/other').joint_states.t) == 0


def test_report_writes_every_plot_as_a_valid_png(report):
    import matplotlib.image

    assert set(report.plots) == set(PLOTS)
    text = report.report.read_text()
    for name, path in report.plots.items():
        assert path.parent == report.out_dir and path.read_bytes()[:8] == PNG_SIGNATURE
        image = matplotlib.image.imread(path)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200, name
        assert image.std() > 0.01, f'{name} is blank'
        assert f']({path.name})' in text  # inline in report.md
    assert report.labels == ('closed_loop', 'baseline')
    assert report.zoom_pick is not None


def test_table_numbers_are_those_computed_from_the_bag_arrays(bags, report):
    text = report.report.read_text()
    summaries = {label: truth_summary(bags[label][1])[1] for label in report.labels}
    for label, unit, get, spec in ROWS:
        for bag in report.labels:
            want = get(summaries[bag])
            got = report.table.value(label, bag)
            if isinstance(want, float) and math.isnan(want):
                assert math.isnan(got), (label, bag)
            else:
                assert got == pytest.approx(want, rel=1e-12, abs=1e-15), (label, bag)
        cells = ' | '.join(format_value(get(summaries[b]), spec) for b in report.labels)
        assert f'| {label} | {unit} | {cells} |' in text, label
    for goal, met in report.table.goals:
        assert met == tuple(goals(summaries[b], 40.0)[goal] for b in report.labels)
    assert [g for g, _ in report.table.goals] == list(GOALS)
    # the closed loop of the synthetic bag does something the baseline does not
    assert report.table.value('picks', 'closed_loop') == 5
    assert report.table.value('secondary impacts (all picks)', 'closed_loop') > 0
    assert report.table.value('secondary impacts (all picks)', 'baseline') == 0
    assert report.table.to_text().splitlines()[0].split()[-2:] == ['closed_loop', 'baseline']


def test_per_pick_metrics_of_the_result_are_those_of_the_truth(bags, report):
    for bag, pm in zip(report.labels, report.per_pick):
        want, _ = truth_summary(bags[bag][1])
        for field in want._fields:
            np.testing.assert_allclose(getattr(pm, field), getattr(want, field), rtol=1e-12,
                                       equal_nan=True, err_msg=f'{bag} {field}')


def test_measured_jumps_sit_on_fig3_unless_clipped(bags):
    path, truth = bags['baseline']
    data = read_bag(path)
    values = physical_values(data)
    assert values.source['torque_limit'] == 'diagnostics'
    assert values.source['max_displacement'] == 'default'
    tau, y = normalised_jumps(data, values)
    assert len(tau) == len(truth.impacts)
    plastic = np.array([r.velocity_after == 0.0 for r in truth.impacts])
    assert plastic.any() and not plastic.all()
    np.testing.assert_allclose(y[~plastic], paper.velocity_law(tau[~plastic]), rtol=1e-12)
    assert np.all(y[plastic] > paper.velocity_law(tau[plastic]))


def test_cli_writes_the_report_with_options(bags, tmp_path, capsys):
    out = tmp_path / 'cli'
    assert main([str(bags['closed_loop'][0]), '-o', str(out), '--label', 'cl',
                 '--torque-limit', '75', '--picks', '2']) == 0
    printed = capsys.readouterr().out
    assert 'goal: torque within its limit' in printed and 'cl' in printed.splitlines()[0]
    text = (out / 'report.md').read_text()
    assert '| torque_limit | 75 (option) |' in text
    assert all((out / f'{name}.png').is_file() for name in PLOTS)


def test_cli_refuses_a_folder_that_is_not_a_bag(tmp_path):
    with pytest.raises(SystemExit):
        main([str(tmp_path), '-o', str(tmp_path / 'out')])


def test_labels_must_match_the_bags(bags, tmp_path):
    with pytest.raises(ValueError, match='labels'):
        write_report([bags['baseline'][0]], tmp_path, labels=['a', 'b'])


# -- partial recordings ----------------------------------------------------------------

PER_PICK = 200  # states a pick: 1 kHz at 300 ppm


def test_complete_bags_are_not_reported_partial(report):
    text = report.report.read_text()
    assert 'Partial recording' not in text and report.warnings == ()
    for c in report.coverage:
        assert not c.partial and c.complete.all() and c.run_start_whole
    assert all(ok is not None for _, met in report.table.goals for ok in met)


def hand_starting_mark(velocities, v_set=3.0):
    """Largest |v - v_set| / v_set over the picks with an impact (the set velocity 3 rad/s)."""
    v = np.asarray(velocities, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.max(np.abs(v - v_set)) / v_set)


@pytest.fixture(scope='module')
def partial(tmp_path_factory):
    """One run of the baseline (its impact velocity rings: a starting mark), three bags of it."""
    root = tmp_path_factory.mktemp('partial')
    kw = dict(picks=8, feedback=False)
    truth = write_synthetic_bag(root / 'full', **kw)
    write_synthetic_bag(root / 'mid_run', first_state=2 * PER_PICK + 100, **kw)
    write_synthetic_bag(root / 'commands_late', topic_start={'joint_commands': 3 * PER_PICK},
                        **kw)
    out = tmp_path_factory.mktemp('partial_report')
    result = write_report([root / 'full', root / 'mid_run', root / 'commands_late'], out)
    pm, _ = truth_summary(truth)
    return result, pm


def test_bag_cut_mid_run_says_so_and_leaves_out_its_first_pick(partial):
    result, truth_pm = partial
    text = result.report.read_text()
    assert '## Partial recording' in text and '**mid_run**' in text
    assert 'starts mid-run: the first state is in pick 2, at least 0.500 s after' in text
    cov = result.coverage[1]
    assert cov.first_pick == 2 and not cov.run_start_whole
    assert cov.incomplete_picks == (2,)  # half of pick 2 is not in the bag
    pm = result.per_pick[1]
    assert list(pm.pick) == [2, 3, 4, 5, 6]
    assert math.isnan(pm.peak_error[0]) and math.isnan(pm.torque_peak[0])
    np.testing.assert_allclose(pm.peak_error[1:], truth_pm.peak_error[3:], rtol=1e-12)
    # the starting mark of the complete part (picks 3-6), against the full run's picks 3-6
    mark = result.table.value(MARK, 'mid_run')
    assert mark == pytest.approx(100 * hand_starting_mark(truth_pm.impact_velocity[3:]),
                                 rel=1e-12)
    full = result.table.value(MARK, 'full')
    assert full == pytest.approx(100 * hand_starting_mark(truth_pm.impact_velocity), rel=1e-12)
    assert full > mark + 5  # picks 0-2 hold the run's worst deviation
    assert result.table.value('picks', 'mid_run') == 4
    met = dict(result.table.goals)[STARTING_MARK_GOAL]
    assert met[0] is False and met[1] is None  # full: measured and missed; mid_run: n/a
    assert f'| goal: {STARTING_MARK_GOAL} |  | no | n/a |' in text


def test_commands_three_picks_late_leave_those_picks_out(partial):
    result, truth_pm = partial
    text = result.report.read_text()
    assert ('`/joint_commands` starts late: 600 state(s) (0.600 s) without it from 0.000 s '
            '(pick 0); incomplete pick(s): 0-2') in text
    assert 'Left out of the metrics: 3 of 7 picks (0-2); the figures are those of picks 3-6' \
        in text
    cov = result.coverage[2]
    assert [f.topic for f in cov.findings] == ['/joint_commands']
    assert cov.findings[0].missing == 3 * PER_PICK and cov.first_pick == 0
    pm = result.per_pick[2]
    # the per-pick peaks and torque of the picks without commands are not reported
    assert np.isnan(pm.peak_error[:3]).all() and np.isnan(pm.torque_peak[:3]).all()
    assert np.isnan(pm.impact_velocity[:3]).all()
    np.testing.assert_allclose(pm.peak_error[3:], truth_pm.peak_error[3:], rtol=1e-12)
    np.testing.assert_allclose(pm.torque_peak[3:], truth_pm.torque_peak[3:], rtol=1e-12)
    # every figure is that of picks 3-6 of the full run
    from_rest = bool(result.table.value('started from rest (1: yes)', 'full'))
    want = summarize(truth_pm, set_velocity=3.0, from_rest=from_rest,
                     complete=truth_pm.pick >= 3)
    for label, _unit, get, _spec in ROWS:
        got = result.table.value(label, 'commands_late')
        if isinstance(get(want), float) and math.isnan(get(want)):
            assert math.isnan(got), label
        else:
            assert got == pytest.approx(get(want), rel=1e-12), label
    assert result.table.value('picks', 'commands_late') == 4
    assert result.table.value(MARK, 'commands_late') == \
        pytest.approx(100 * hand_starting_mark(truth_pm.impact_velocity[3:]), rel=1e-12)
    assert result.table.value('peak post-impact velocity error, max', 'commands_late') == \
        pytest.approx(np.max(truth_pm.peak_error[3:]), rel=1e-12)
    assert dict(result.table.goals)[STARTING_MARK_GOAL][2] is None
    assert len(result.warnings) == 2
    assert result.warnings[1].startswith('WARNING: commands_late: partial recording: '
                                         '`/joint_commands` starts late')


def test_cli_warns_on_stderr_of_a_partial_bag(partial, tmp_path, capsys):
    result, _ = partial
    bag = result.data[2].path
    assert main([str(bag), '-o', str(tmp_path / 'cli')]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith('WARNING: commands_late: partial recording: '
                                   '`/joint_commands` starts late')
    assert 'Picks 0-2 left out of the metrics' in captured.err
    assert 'WARNING' not in captured.out
    # a tolerance longer than the hole: reported whole (the hole is 0.6 s)
    assert main([str(bag), '-o', str(tmp_path / 'cli2'), '--tolerance', '0.7']) == 0
    assert capsys.readouterr().err == ''
    assert 'Partial recording' not in (tmp_path / 'cli2' / 'report.md').read_text()
