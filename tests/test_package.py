"""The package is a correct ROS 2 ament_python package: colcon builds it where ros2 run looks."""

from importlib.metadata import entry_points
import os
from pathlib import Path
import shutil
import subprocess
import sys

from catkin_pkg.package import parse_package
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _console_scripts():
    return [ep for ep in entry_points(group='console_scripts') if ep.dist.name == 'beatup']


EXECUTABLES = sorted(ep.name for ep in _console_scripts())


def test_package_xml_is_valid_format3_ament_python():
    pkg = parse_package(str(ROOT / 'package.xml'))
    pkg.validate()
    assert pkg.name == 'beatup' and pkg.package_format == 3
    assert pkg.get_build_type() == 'ament_python'
    deps = {d.name for d in pkg.exec_depends}
    assert {'rclpy', 'sensor_msgs', 'std_msgs', 'diagnostic_msgs', 'rosgraph_msgs',
            'python3-numpy'} <= deps
    assert 'python3-pytest' in {d.name for d in pkg.test_depends}


def test_every_console_script_resolves_to_a_main():
    assert 'beatup_paper' in EXECUTABLES
    for ep in _console_scripts():
        assert callable(ep.load()), ep.name


@pytest.fixture(scope='module')
def colcon_workspace(tmp_path_factory):
    colcon = shutil.which('colcon', path=str(BIN))
    assert colcon, 'colcon-common-extensions is a test dependency (requirements/dev.txt)'
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'beatup'
    ignore = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'runs',
                                    '__pycache__', '*.egg-info', '.pytest_cache')
    shutil.copytree(ROOT, src, ignore=ignore)
    env = dict(os.environ, PATH=f'{BIN}:{os.environ["PATH"]}')
    listed = subprocess.run([colcon, 'list'], cwd=ws, env=env, capture_output=True, text=True,
                            check=True)
    build = subprocess.run([colcon, 'build', '--base-paths', 'src'], cwd=ws, env=env,
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stdout + build.stderr
    return ws, listed.stdout


def test_colcon_sees_an_ament_python_package(colcon_workspace):
    _, listed = colcon_workspace
    assert listed.split() == ['beatup', 'src/beatup', '(ros.ament_python)']


def test_colcon_build_puts_executables_where_ros2_run_looks(colcon_workspace):
    ws, _ = colcon_workspace
    prefix = ws / 'install' / 'beatup'
    assert (prefix / 'share/ament_index/resource_index/packages/beatup').is_file()
    assert (prefix / 'share/beatup/package.xml').is_file()
    for name in EXECUTABLES:
        exe = prefix / 'lib' / 'beatup' / name
        assert exe.is_file() and os.access(exe, os.X_OK), name
    configs = [*(ROOT / 'config').glob('*.yaml'), *(ROOT / 'config').glob('*.xml')]
    assert any(cfg.name == 'fastdds_localhost.xml' for cfg in configs)
    for cfg in configs:
        assert (prefix / 'share/beatup/config' / cfg.name).is_file()
    # The installed script runs from the install space alone.
    site = next(prefix.glob('lib/python3*/site-packages'))
    run = subprocess.run([str(prefix / 'lib/beatup/beatup_paper')], capture_output=True,
                         text=True, env=dict(os.environ, PYTHONPATH=str(site)), cwd=ws)
    assert run.returncode == 0, run.stderr
    assert 'Table 1: Velocity for impact torque' in run.stdout


def test_config_files_are_ros_parameter_files():
    for cfg in (ROOT / 'config').glob('*.yaml'):
        data = yaml.safe_load(cfg.read_text())
        assert data, cfg.name
        for key, block in data.items():
            assert set(block) == {'ros__parameters'}, (cfg.name, key)
