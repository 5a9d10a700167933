"""The tree is the architecture: which folder may import what (docs/ARCHITECTURE.md).

Every import statement of every module under ``src/`` (at module level or inside a function)
is read with :mod:`ast` and checked against the layer rules. No module is imported, so the
test needs neither rclpy nor a DDS domain.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / 'src'
#: Python packages that only exist on a ROS 2 install (rclpy and the message packages).
ROS = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'sensor_msgs',
       'diagnostic_msgs', 'trajectory_msgs', 'rosgraph_msgs', 'lifecycle_msgs')


def module_name(path: Path) -> str:
    """Dotted module name of a file under ``src/``."""
    parts = path.relative_to(SRC).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def imports(path: Path) -> set[str]:
    """Every module a file imports, absolute, including ``from X import Y`` as ``X.Y``."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f'{path}: relative import'
            found.add(node.module)
            found.update(f'{node.module}.{alias.name}' for alias in node.names)
    return found


MODULES = {module_name(p): p for p in sorted(SRC.rglob('*.py'))}


def layer(module: str) -> str:
    """The layer of a beatup module: ``common``, ``common.ros``, ``core``, ``ros`` or ``tools``."""
    parts = module.split('.')
    if parts[0] == 'beatup_common':
        return 'common.ros' if parts[1:2] == ['ros'] or parts[1:2] == ['interfaces'] else 'common'
    return parts[1] if len(parts) > 1 and parts[1] in ('ros', 'tools') else 'core'


def within(name: str, prefixes: tuple[str, ...]) -> bool:
    """Whether a dotted name is one of the prefixes or inside one."""
    return any(name == p or name.startswith(p + '.') for p in prefixes)


def test_every_package_has_modules_in_each_layer_it_claims():
    layers = {(m.split('.')[0], layer(m)) for m in MODULES}
    assert layers >= {('beatup_common', 'common'), ('beatup_common', 'common.ros'),
                      ('beatup_sim', 'core'), ('beatup_sim', 'ros'), ('beatup_sim', 'tools'),
                      ('beatup_control', 'core'), ('beatup_control', 'ros'),
                      ('beatup_control', 'tools')}


@pytest.mark.parametrize('module', sorted(MODULES))
def test_imports_follow_the_layers(module: str):
    package, kind = module.split('.')[0], layer(module)
    found = imports(MODULES[module])
    beatup = {name for name in found if name.startswith('beatup_')}
    forbidden: list[str] = []
    if kind in ('common', 'core'):
        # Pure: no ROS, and nothing from a ros/ or tools/ folder or from the message contract.
        forbidden += [n for n in found if within(n, ROS)]
        forbidden += [n for n in beatup if layer(n) not in ('common', 'core')]
    if package == 'beatup_common':
        forbidden += [n for n in beatup if not n.startswith('beatup_common')]
    if package == 'beatup_sim':
        # The simulated loom knows nothing of its controller.
        forbidden += [n for n in beatup if n.startswith('beatup_control')]
    if module.startswith('beatup_control.ros'):
        # The controller node drives any loom: never the simulator's node, never the tools.
        forbidden += [n for n in beatup if within(n, ('beatup_sim.ros', 'beatup_sim.tools',
                                                      'beatup_control.tools'))]
    assert not forbidden, f'{module} ({kind}) imports {sorted(set(forbidden))}'


def test_the_checker_catches_a_forbidden_import(tmp_path):
    bad = tmp_path / 'bad.py'
    bad.write_text('import numpy\nfrom rclpy.node import Node\n'
                   'def f():\n    from beatup_control.ros import node\n')
    found = imports(bad)
    assert 'rclpy.node.Node' in found and 'beatup_control.ros.node' in found
    assert layer('beatup_control.ros.node') == 'ros' and layer('beatup_control.law') == 'core'
    assert layer('beatup_common.interfaces') == 'common.ros'
