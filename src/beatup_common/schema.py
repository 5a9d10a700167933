"""One place for each parameter: validated, frozen dataclasses with units and ranges.

Every parameter set of the project (the beater model, the loom node, the controller) is a
frozen dataclass whose fields are built with :func:`param`. The field metadata carries the
unit, the allowed range or choices, a description and whether the value may change while the
loom runs. :func:`validate` checks every field against it and raises :class:`ParameterError`
naming the field and the allowed range; the ROS side (:mod:`beatup_common.ros.params`) declares
ROS parameters from the same metadata, so names and ranges are never repeated by hand.

This module imports nothing from ROS.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

__all__ = ['ParameterError', 'ParamSpec', 'param', 'spec_of', 'specs', 'validate', 'replace',
           'markdown_table']

T = TypeVar('T')


class ParameterError(ValueError):
    """A parameter value outside its allowed range, of the wrong type, or inconsistent."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f'{name}: {message}')
        self.name = name


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """What a parameter means and which values it accepts."""

    name: str
    default: Any
    unit: str
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    live: bool = False

    @property
    def kind(self) -> type:
        """Return the Python type of the value (bool, int, float or str)."""
        return type(self.default)

    def allowed(self) -> str:
        """Return the allowed values as text, for error messages and descriptors."""
        if self.choices is not None:
            return 'one of ' + ', '.join(repr(c) for c in self.choices)
        if self.low is not None or self.high is not None:
            low = '-inf' if self.low is None else f'{self.low:g}'
            high = 'inf' if self.high is None else f'{self.high:g}'
            return f'[{low}, {high}] {self.unit}'.rstrip()
        return f'any {self.kind.__name__}'

    def check(self, value: Any) -> Any:
        """Return ``value`` converted to the parameter's type, or raise ParameterError."""
        kind = self.kind
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ParameterError(
                self.name, f'expected {kind.__name__}, got {type(value).__name__} {value!r}')
        if kind is float and not math.isfinite(value):
            raise ParameterError(self.name, f'{value!r} is not finite; allowed {self.allowed()}')
        if self.choices is not None and value not in self.choices:
            raise ParameterError(self.name, f'{value!r} is not {self.allowed()}')
        if kind in (int, float):
            if (self.low is not None and value < self.low) or (
                    self.high is not None and value > self.high):
                raise ParameterError(
                    self.name, f'{value!r} is outside the allowed range {self.allowed()}')
        return value


def param(default: Any, unit: str, description: str, *, low: float | None = None,
          high: float | None = None, choices: tuple[str, ...] | None = None,
          live: bool = False) -> Any:
    """Declare a dataclass field with its unit, range and description.

    Parameters
    ----------
    default : bool, int, float or str
        Default value; its type is the parameter's type.
    unit : str
        SI unit (``''`` for dimensionless).
    description : str
        One sentence on what the parameter means.
    low, high : float, optional
        Inclusive bounds for numbers.
    choices : tuple of str, optional
        The allowed values of a string parameter.
    live : bool
        True when the value may change while the loom runs (``ros2 param set``).

    """
    meta = {'unit': unit, 'description': description, 'low': low, 'high': high,
            'choices': choices, 'live': live}
    return dataclasses.field(default=default, metadata={'beatup': meta})


def spec_of(field: dataclasses.Field) -> ParamSpec:
    """Return the :class:`ParamSpec` of one dataclass field built with :func:`param`."""
    return ParamSpec(name=field.name, default=field.default, **field.metadata['beatup'])


def specs(cls_or_obj: Any) -> list[ParamSpec]:
    """Return the specs of every parameter field of a dataclass, in declaration order."""
    return [spec_of(f) for f in dataclasses.fields(cls_or_obj) if 'beatup' in f.metadata]


def validate(obj: Any) -> None:
    """Check every field of a parameter dataclass; call from ``__post_init__``.

    Fields are converted in place (an int given for a float field becomes a float), then the
    dataclass's own ``_check()`` runs for constraints that tie fields together.
    """
    for spec in specs(obj):
        value = spec.check(getattr(obj, spec.name))
        object.__setattr__(obj, spec.name, value)
    check = getattr(obj, '_check', None)
    if check is not None:
        check()


def replace(obj: T, **changes: Any) -> T:
    """Return a validated copy of ``obj`` with ``changes``; unknown names raise."""
    names = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ParameterError(unknown[0], f'unknown parameter; known: {", ".join(sorted(names))}')
    return dataclasses.replace(obj, **changes)


def _cell(value: Any, bound: bool = False) -> str:
    if isinstance(value, float):
        text = f'{value:g}' if bound else repr(value)
    elif isinstance(value, str):
        text = value if value else "''"
    else:
        text = str(value)
    return text.replace('|', '\\|')


def markdown_table(*groups: Any) -> str:
    """Return a markdown table of the parameters of dataclasses ``groups``, in order.

    Columns: name, unit, default, range (or choices), live (may change while running) and
    description, taken from the field specs, so documentation rendered from it cannot
    drift from the code.
    """
    lines = ['| name | unit | default | range | live | description |',
             '|---|---|---|---|---|---|']
    for group in groups:
        for s in specs(group):
            if s.choices is not None:
                allowed = ', '.join(f'`{c}`' for c in s.choices)
            elif s.low is not None or s.high is not None:
                low = '-inf' if s.low is None else _cell(s.low, True)
                high = 'inf' if s.high is None else _cell(s.high, True)
                allowed = f'[{low}, {high}]'
            else:
                allowed = 'any'
            unit = f'`{s.unit}`' if s.unit else '-'
            lines.append(f'| `{s.name}` | {unit} | `{_cell(s.default)}` | {allowed} | '
                         f'{"yes" if s.live else "no"} | {_cell(s.description)} |')
    return '\n'.join(lines) + '\n'
