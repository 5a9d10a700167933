"""beatup_demo end to end at a few picks: bags, report, plots, and a table true to the bags."""

import os
from pathlib import Path
import re
import shutil
import subprocess
import sys

import pytest

from beatup_control.tools.bagcheck import check_bag
from beatup_control.tools.bagdata import read_bag
from beatup_control.tools.report import bag_metrics, bag_summary, metrics_table, physical_values

PICKS = 12
MODES = ('closed_loop', 'feedforward_only')
#: A line of a ROS log as the console writes it: ``[INFO] [1797457915.682087439] [loom_sim]: ``.
NODE_LOG = re.compile(r'^\[(DEBUG|INFO|WARN|ERROR|FATAL)\] \[\d+\.\d+\] \[\w+\]: ', re.M)


def run_demo(out: Path, picks: int, *args: str) -> tuple[Path, str, str]:
    exe = shutil.which('beatup_demo', path=str(Path(sys.executable).parent))
    assert exe, 'beatup_demo is a console script of the package'
    run = subprocess.run([exe, '--picks', str(picks), '-o', str(out), *args],
                         capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert run.returncode == 0, run.stdout + run.stderr
    return out, run.stdout, run.stderr


@pytest.fixture(scope='module')
def demo(tmp_path_factory):
    return run_demo(tmp_path_factory.mktemp('demo') / 'run', PICKS)


def node_log(out: Path, stdout: str, name: str) -> str:
    """The text of the one log file ``<name>_<pid>_<ms>.log``, whose path the demo printed."""
    (path,) = [p for p in (out / 'logs').glob(f'{name}_*.log')
               if re.fullmatch(rf'{name}_\d+_\d+\.log', p.name)]
    assert f'node log: {path}' in stdout
    return path.read_text()


def test_node_logs_go_to_a_file_of_each_run_not_to_the_terminal(demo):
    out, stdout, stderr = demo
    assert not NODE_LOG.search(stdout) and not NODE_LOG.search(stderr), stderr
    for mode in MODES:
        text = node_log(out, stdout, mode)
        assert len(NODE_LOG.findall(text)) >= 8, text
        assert '[loom_sim]: lockstep: state 1000 Hz' in text
        assert '[beatup_controller]: feedback designed: design accepted True' in text
        assert "[beatup_demo_record]: Subscribed to topic '/joint_states'" in text


def test_verbose_shows_the_node_logs_on_the_terminal_too(tmp_path):
    out, stdout, stderr = run_demo(tmp_path / 'run', 2, '--verbose')
    shown = NODE_LOG.findall(stderr)
    assert len(re.findall(r'\[loom_sim\]: lockstep: state 1000 Hz', stderr)) == 2, stderr
    assert len(re.findall(r'\[beatup_controller\]: feedback designed', stderr)) == 2
    assert f'2/2  feedforward_only [{"#" * 20}]    2/2' in stderr  # and the progress
    for mode in MODES:
        assert '[beatup_controller]: feedback designed' in node_log(out, stdout, mode)
    assert len(shown) >= 16


def test_processes_log_each_node_to_its_own_file(tmp_path):
    out, stdout, stderr = run_demo(tmp_path / 'run', 2, '--processes')
    assert not NODE_LOG.search(stdout) and not NODE_LOG.search(stderr), stderr
    for mode in MODES:
        assert "Subscribed to topic '/joint_states'" in node_log(out, stdout, mode)
        loom = node_log(out, stdout, f'{mode}_loom_sim')
        assert '[loom_sim]: lockstep: state 1000 Hz' in loom
        controller = node_log(out, stdout, f'{mode}_beatup_controller')
        assert '[beatup_controller]: feedback designed: design accepted True' in controller
    # A node process's stderr is kept only if it wrote anything outside its ROS log.
    for path in (out / 'logs').glob('*.stderr'):
        assert path.stat().st_size > 0 and f'node log: {path}' in stdout


def test_demo_writes_both_bags_the_report_and_the_plots(demo):
    out, stdout, stderr = demo
    for mode in MODES:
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


def test_the_demo_bags_are_whole_recordings(demo):
    # every state, command, reference and impact recorded from the run's start: no false
    # "partial recording" on a real lockstep bag
    out, stdout, _ = demo
    assert 'Partial recording' not in (out / 'report.md').read_text()
    assert 'partial recording' not in stdout
    for mode in ('closed_loop', 'feedforward_only'):
        data = read_bag(out / mode)
        coverage = check_bag(data, bag_metrics(data).pick)
        assert not coverage.partial, coverage.lines()
        assert coverage.first_pick == 0 and coverage.run_start_whole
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


def test_the_count_line_warns_of_missed_messages_but_not_of_a_loom_waiting_to_start():
    from beatup_control.tools.demo import format_counts_line

    def run(states, commands, refs):
        return {'impacts': None, 'counts': {'/joint_states': states, '/joint_commands': commands,
                                            '/beater/reference': refs}}

    # 3400 states of a loom standing still before the controller's first command
    waited = run(23901, 20512, 20511)
    assert 'WARNING' in format_counts_line('closed_loop', waited)
    assert 'WARNING' not in format_counts_line('closed_loop', waited, waits=True)
    # commands and references apart: missed messages, waiting or not
    assert 'WARNING' in format_counts_line('closed_loop', run(23901, 20512, 19000), waits=True)
    assert 'WARNING' not in format_counts_line('closed_loop', run(20514, 20512, 20511))
