"""The loom node's parameter set, its YAML file and its table in docs/nodes.md (no rclpy)."""

import dataclasses
from fractions import Fraction
from pathlib import Path

import pytest
import yaml

from beatup_common.schema import ParameterError, markdown_table, param, replace, specs
from beatup_sim.model import BeaterParams, ShaftParams
from beatup_sim.ros.node_params import (
    LoomNodeParams,
    check_groups,
    offset_ns,
    parameter_table,
    period_ns,
    substeps,
)

ROOT = Path(__file__).resolve().parents[1]
GROUPS = (BeaterParams, ShaftParams, LoomNodeParams)


def groups(**node_changes):
    return {'beater': BeaterParams(), 'shaft': ShaftParams(),
            'node': LoomNodeParams(**node_changes)}


@pytest.mark.parametrize('sim_rate, state_rate, n', [
    (2000.0, 1000.0, 2), (1000.0, 1000.0, 1), (1000.0, 250.0, 4), (3000.0, 1000.0, 3),
    (1000.0, 300.0, None), (500.0, 1000.0, None), (2500.0, 1000.0, None)])
def test_sim_rate_must_be_an_integer_multiple_of_state_rate(sim_rate, state_rate, n):
    assert substeps(sim_rate, state_rate) == n
    if n is None:
        with pytest.raises(ParameterError, match='integer multiple of state_rate'):
            LoomNodeParams(sim_rate=sim_rate, state_rate=state_rate)
    else:
        assert LoomNodeParams(sim_rate=sim_rate, state_rate=state_rate).substeps == n


@pytest.mark.parametrize('field, value, match', [
    ('mode', 'fast', "one of 'realtime', 'lockstep'"),
    ('command_timeout', 0.0, r'\[0.001, 10\] s'),
    ('encoder_counts', -1, 'outside the allowed range'),
    ('encoder_counts', 1.5, 'expected int'),
    ('velocity_noise', float('nan'), 'not finite'),
])
def test_out_of_range_values_name_the_range(field, value, match):
    with pytest.raises(ParameterError, match=match):
        LoomNodeParams(**{field: value})


def test_cross_checks_against_the_torque_limit():
    check_groups(groups())
    with pytest.raises(ParameterError, match='safe_torque.*torque_limit'):
        check_groups(groups(safe_torque=41.0))
    with pytest.raises(ParameterError, match='max_command.*below torque_limit'):
        check_groups(groups(max_command=39.0))


@pytest.mark.parametrize('rate', [1000.0, 300.0, 7.0, 1234.5])
def test_stamp_offsets_are_exact_integers_without_drift(rate):
    period = period_ns(rate)
    for k in (0, 1, 3, 10**6, 10**11):
        assert abs(offset_ns(k, period) - k * Fraction(10**9) / Fraction(rate)) <= 0.5


def _loom_yaml():
    data = yaml.safe_load((ROOT / 'config' / 'loom.yaml').read_text())
    shared, own = data['/**']['ros__parameters'], data['loom_sim']['ros__parameters']
    assert not set(shared) & set(own)
    return shared | own


def test_yaml_holds_every_parameter_at_its_dataclass_default():
    params = _loom_yaml()
    expected = {s.name: s.default for g in GROUPS for s in specs(g)}
    assert params == expected
    for name, value in params.items():
        assert type(value) is type(expected[name]), name  # 30.0, not 30


def test_yaml_values_validate_as_a_whole():
    params = _loom_yaml()
    built = {}
    for key, cls in zip(('beater', 'shaft', 'node'), GROUPS):
        names = {f.name for f in dataclasses.fields(cls)}
        built[key] = replace(cls(), **{k: v for k, v in params.items() if k in names})
    check_groups(built)


def test_nodes_doc_holds_the_rendered_parameter_table():
    table = parameter_table()
    assert table == markdown_table(*GROUPS)
    assert table.count('\n') == 2 + sum(len(specs(g)) for g in GROUPS)
    readme = (ROOT / 'docs' / 'nodes.md').read_text()
    assert table in readme, 'docs/nodes.md parameter table is out of date: paste markdown_table()'


@dataclasses.dataclass(frozen=True)
class _Demo:
    gain: float = param(2.5, 'N*m/rad', 'A gain | with a pipe', low=0.0, live=True)
    name: str = param('', '', 'Free text')
    count: int = param(3, '', 'Open range', high=10)


def test_markdown_table_renders_specs():
    assert markdown_table(_Demo).splitlines() == [
        '| name | unit | default | range | live | description |',
        '|---|---|---|---|---|---|',
        '| `gain` | `N*m/rad` | `2.5` | [0, inf] | yes | A gain \\| with a pipe |',
        "| `name` | - | `''` | any | no | Free text |",
        '| `count` | - | `3` | [-inf, 10] | no | Open range |',
    ]
