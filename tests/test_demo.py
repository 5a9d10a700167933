"""beatup_demo end to end at a few picks: bags, report, plots, and a table true to the bags."""

import os
from pathlib import Path
import re
import shutil
import subprocess
import sys

import pytest

from beatup_control.tools.bagdata import read_bag
from beatup_control.tools.report import bag_metrics, bag_summary, metrics_table, physical_values

PICKS = 12


@pytest.fixture(scope='module')
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp('demo') / 'run'
    exe = shutil.which('beatup_demo', path=str(Path(sys.executable).parent))
    assert exe, 'beatup_demo is a console script of the package'
    run = subprocess.run([exe, '--picks', str(PICKS), '-o', str(out)], capture_output=True,
                         text=True, timeout=300, env=os.environ.copy())
    assert run.returncode == 0, run.stdout + run.stderr
    return out, run.stdout, run.stderr


def test_demo_writes_both_bags_the_report_and_the_plots(demo):
    out, stdout, stderr = demo
    for mode in ('closed_loop', 'feedforward_only'):
        assert (out / mode / 'metadata.yaml').is_file()
        assert list((out / mode).glob('*.mcap'))
    report = (out / 'report.md').read_text()
    for png in ('tracking', 'impact_zoom', 'per_pick', 'torque', 'fig3'):
        path = out / f'{png}.png'
        assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
        assert f'{png}.png' in report
    assert 'Table 1: Velocity for impact torque' in stdout
    assert f'{PICKS}/{PICKS}' in stderr  # the progress bars reached the end


def test_bags_hold_every_impact_the_loom_counted(demo):
    out, stdout, _ = demo
    for mode in ('closed_loop', 'feedforward_only'):
        m = re.search(rf'{mode}: loom counted (\d+) impacts', stdout)
        assert m, stdout
        data = read_bag(out / mode)
        assert len(data.impacts) == int(m.group(1))
        assert int(m.group(1)) > 0
        assert data.joint_states.t.size >= PICKS * 200  # 300 ppm at 1 kHz: 200 states a pick


def test_printed_table_equals_the_table_computed_from_the_bags(demo):
    out, stdout, _ = demo
    labels = ['closed_loop', 'feedforward_only']
    datas = [read_bag(out / label) for label in labels]
    limits = [physical_values(d).torque_limit for d in datas]
    summaries = [bag_summary(d, bag_metrics(d, torque_limit=lim))
                 for d, lim in zip(datas, limits)]
    table = metrics_table(summaries, labels, limits).to_text()
    assert table in stdout
    # The closed loop's numbers from its bag: every pick beat up, repeatably, settled in the
    # pick and within the torque limit.
    closed = summaries[0]
    assert closed.from_rest  # the demo runs up from rest by default
    assert closed.saturated_share == 0.0
    assert closed.picks == PICKS and closed.picks_without_impact == 0
    assert closed.impact_velocity_cv <= 0.01
    assert closed.secondary_impacts == 0
    assert closed.settling_max <= 0.25
    assert closed.torque_peak <= limits[0]


def test_plant_and_set_reach_one_node_each():
    from beatup_control.tools.demo import _overrides, parser

    args = parser().parse_args(['--plant', 'beater_inertia=0.0165', '--plant',
                                'encoder_counts=4096', '--set', 'damping=0.05',
                                '--set', 'learning=false'])
    loom, ctl = _overrides(args, 'closed_loop')
    assert loom['beater_inertia'] == 0.0165 and loom['encoder_counts'] == 4096
    assert 'beater_inertia' not in ctl and 'damping' not in loom
    assert ctl['damping'] == 0.05 and ctl['learning'] is False
    for bad in (['--plant', 'weight_position=1'], ['--set', 'nonsense=1'],
                ['--plant', 'beater_inertia=-1']):
        with pytest.raises(ValueError):
            _overrides(parser().parse_args(bad), 'closed_loop')
