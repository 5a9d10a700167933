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
    format_value,
    main,
    normalised_jumps,
    physical_values,
    write_report,
)
from beatup_sim import paper

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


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
