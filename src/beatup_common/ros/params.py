"""ROS parameters declared from the validated dataclasses of :mod:`beatup_common.schema`.

A node hands its parameter dataclasses to :class:`ParameterBinding`. Each field becomes a ROS
parameter with a descriptor (type, range, unit in the description, ``read_only`` unless the
field is ``live``); values given at start-up (``--params-file config/*.yaml`` or
``parameter_overrides``) are validated by the dataclass, so a bad value fails with the field's
name and its allowed range. At run time a ``set_parameters`` call is validated in the on-set
callback without side effects (the dataclass, then the node's own cross-checks) and applied in
the post-set callback, so a refused change leaves everything as it was. Every refusal names
the parameters of the call and says why; a check that raises anything but
:class:`~beatup_common.schema.ParameterError` refuses the change (and logs the traceback) rather
than take the node down.

An integer given for a floating-point parameter (``picks_per_minute: 450`` in a YAML file,
``-p picks_per_minute:=450``, ``ros2 param set /loom_sim picks_per_minute 450``) is taken as
that number, converted to a float: the parameter stays of type DOUBLE (what ``get_parameters``
returns and the descriptor says), and the converted value meets the range check like any
other. rclpy itself refuses an INTEGER for a DOUBLE parameter (at declaration it raises
``InvalidParameterTypeException``, on a set it checks the type against the descriptor before
any on-set callback runs), so the conversion happens before rclpy looks: at declaration the
override is read and declared as its float, and on a set a pre-set callback
(:meth:`rclpy.node.Node.add_pre_set_parameters_callback`) hands rclpy a DOUBLE parameter in
place of the INTEGER one. Nothing else is converted: a bool stays a bool (refused for a
float), and an integer parameter takes integers only.
"""

from __future__ import annotations

import sys
import traceback
from typing import Any, Callable

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from beatup_common.schema import ParameterError, ParamSpec, replace, specs

__all__ = ['ParameterBinding', 'descriptor']

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
_BIG = sys.float_info.max
#: A check across groups: given the candidate groups, raise ParameterError to refuse.
Validator = Callable[[dict[str, Any]], None]


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """Return the ROS parameter descriptor of one field: type, range, unit, read-only."""
    unit = f' [{spec.unit}]' if spec.unit else ''
    live = '' if spec.live else ' (read-only while running)'
    d = ParameterDescriptor(
        name=spec.name, type=_TYPES[spec.kind],
        description=f'{spec.description}{unit}; allowed {spec.allowed()}{live}',
        read_only=not spec.live)
    if spec.kind is float and (spec.low is not None or spec.high is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=-_BIG if spec.low is None else float(spec.low),
            to_value=_BIG if spec.high is None else float(spec.high), step=0.0)]
    elif spec.kind is int and (spec.low is not None or spec.high is not None):
        d.integer_range = [IntegerRange(
            from_value=-(2**63) if spec.low is None else int(spec.low),
            to_value=2**63 - 1 if spec.high is None else int(spec.high), step=1)]
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    return d


class ParameterBinding:
    """The parameters of a node, declared from dataclasses and kept valid.

    Parameters
    ----------
    node : rclpy.node.Node
        The node that owns the parameters.
    groups : dict
        Group name to dataclass instance holding the defaults. Field names must be unique
        across groups; they are the ROS parameter names.
    validator : callable, optional
        Cross-group check run on every candidate set (at start and on each change).
    on_change : callable, optional
        Called with ``(old_groups, new_groups)`` after a change has been accepted.

    """

    def __init__(self, node: Node, groups: dict[str, Any], *,
                 validator: Validator | None = None,
                 on_change: Callable[[dict[str, Any], dict[str, Any]], None] | None = None):
        self._node = node
        self._validator = validator
        self._on_change = on_change
        self._owner: dict[str, str] = {}
        self._floats: set[str] = set()  # the float parameters: an INTEGER is converted
        values: dict[str, dict[str, Any]] = {g: {} for g in groups}
        for group, default in groups.items():
            for spec in specs(default):
                if spec.name in self._owner:
                    raise ParameterError(spec.name, 'declared in two parameter groups')
                self._owner[spec.name] = group
                if spec.kind is float:
                    self._floats.add(spec.name)
                values[group][spec.name] = self._declare(spec, getattr(default, spec.name))
        self.groups = {g: replace(groups[g], **values[g]) for g in groups}
        if validator is not None:
            validator(self.groups)
        self._pending: dict[str, Any] | None = None
        self.pause: Callable[[], None] = _nothing
        """Called between the steps of a set (the node's ``OffPath.yield_to_path``): after
        the check, before rclpy publishes the parameter event; after it, before the change
        is taken."""
        node.add_pre_set_parameters_callback(self._pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def _declare(self, spec: ParamSpec, default: Any) -> Any:
        # rclpy has no public accessor for the overrides (YAML files, -p, parameter_overrides):
        # read its table to declare an integer override of a float parameter as the float.
        override = getattr(self._node, '_parameter_overrides', {}).get(spec.name)
        ignore_override = False
        if spec.kind is float and override is not None:
            converted = _as_double(override)
            if converted is not override:
                default, ignore_override = converted.value, True
        try:
            value = self._node.declare_parameter(
                spec.name, default, descriptor(spec), ignore_override=ignore_override).value
        except (ParameterException, TypeError, ValueError) as err:
            raise ParameterError(spec.name, f'{err}; allowed {spec.allowed()}') from None
        return spec.check(value)

    def __getitem__(self, group: str) -> Any:
        """Return the dataclass instance of one group."""
        return self.groups[group]

    def candidate(self, params: list[Parameter]) -> dict[str, Any]:
        """Return the groups as they would be after ``params``; raise ParameterError if bad."""
        changes: dict[str, dict[str, Any]] = {}
        for p in params:
            group = self._owner.get(p.name)
            if group is None:
                continue  # not ours (use_sim_time and other rclpy parameters)
            changes.setdefault(group, {})[p.name] = p.value
        new = dict(self.groups)
        for group, fields in changes.items():
            new[group] = replace(self.groups[group], **fields)
        # A set to the values in force (``ros2 param set`` of what ``get`` gave) changes
        # nothing and needs no check: the groups in force passed it.
        if self._validator is not None and any(
                not _same(new[g], self.groups[g]) for g in changes):
            self._validator(new)
        return new

    def _pre_set(self, params: list[Parameter]) -> list[Parameter]:
        """Hand rclpy an INTEGER set on one of our float parameters as a DOUBLE."""
        return [_as_double(p) if isinstance(p, Parameter) and p.name in self._floats else p
                for p in params]

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        self._pending = None
        if any(p.name == '' for p in params):
            # rclpy's check for undeclared names tests them for truth: it lets '' through,
            # and would declare it. (Any other name is either declared or refused by then;
            # a declaration after start-up calls this callback too, so only '' is refused.)
            return SetParametersResult(successful=False, reason=(
                "undeclared parameter(s) ['']: the node has none of that name"))
        try:
            self._pending = self.candidate(params)
        except ParameterError as err:
            return SetParametersResult(successful=False, reason=self._reason(params, err))
        except Exception as err:  # a check that fails refuses the change, never crashes
            self._node.get_logger().error(
                f'parameter check failed:\n{traceback.format_exc()}')
            return SetParametersResult(successful=False, reason=self._reason(
                params, f'could not be checked ({type(err).__name__}: {err})'))
        self.pause()
        return SetParametersResult(successful=True)

    def _reason(self, params: list[Parameter], err: ParameterError | str) -> str:
        """Return the reason of a refusal, naming the parameters set when ``err`` does not.

        A check across fields or groups names what it checks (``feedback`` for a refused
        design, ``profile`` for an infeasible profile, ``return_fraction`` for a sum of
        fractions): prefixed with the parameters of the call, the reason names them too.
        """
        names = [p.name for p in params if p.name in self._owner]
        if isinstance(err, ParameterError) and (err.name in names or not names):
            return str(err)
        return f'{", ".join(names)}: {err}'

    def _post_set(self, params: list[Parameter]) -> None:
        new, self._pending = self._pending, None
        if new is None:
            return
        self.pause()
        old, self.groups = self.groups, new
        changed = {g for g in new if not _same(old[g], new[g])}
        if changed and self._on_change is not None:
            self._on_change(old, new)


def _as_double(param: Parameter) -> Parameter:
    """Return ``param`` as a DOUBLE if it is an INTEGER (a bool is not), else ``param``."""
    if param.type_ is not Parameter.Type.INTEGER:
        return param
    return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))


def _nothing() -> None:
    pass


def _same(a: Any, b: Any) -> bool:
    # The dataclasses' own equality (their fields in order): dataclasses.astuple deep-copies
    # every field first, 0.3 ms for the six groups of a set, in the parameter service.
    return a is b or a == b
