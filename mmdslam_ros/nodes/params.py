"""ROS parameters declared from a config dataclass, and their validation (STYLE §2).

Every field of a component's frozen config dataclass becomes a ROS parameter with the
field's default, its type, and the field's one-line comment as the description. An
on-set-parameters callback rejects a change of the wrong type, a negative value for a
field whose default is non-negative, a value outside an explicit range, or one the
dataclass itself refuses (its `__post_init__`), each with a reason naming the field.
"""
from __future__ import annotations

from typing import Callable, Type, TypeVar

from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult

from mmdslam_ros.config import config_fields, config_from_dict, config_to_dict
from mmdslam_ros.nodes.param_files import field_comments

C = TypeVar('C')

_ROS_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
              float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def _base_type(value) -> type:
    for t in (bool, int, float, str):
        if isinstance(value, t):
            return t
    raise TypeError(f'unsupported parameter type {type(value).__name__}')


def declare_config(node, cls: Type[C], overrides: dict | None = None) -> C:
    """Declare every field of `cls` as a parameter of `node`; return the values read back.

    Args:
        node: an rclpy Node.
        cls: a frozen dataclass of scalar fields (bool / int / float / str).
        overrides: defaults to use instead of the dataclass's (e.g. from a YAML file).
    """
    own = config_to_dict(cls())
    defaults = {**own, **(overrides or {})}
    comments = field_comments(cls)
    for name, default in defaults.items():
        kind = _base_type(own[name])
        descriptor = ParameterDescriptor(name=name, type=_ROS_TYPES[kind],
                                         description=comments.get(name, ''))
        node.declare_parameter(name, kind(default), descriptor)
    return read_config(node, cls)


def check_config(cfg, ranges: dict | None = None) -> None:
    """Raise ValueError naming the first field of `cfg` that `check_value` refuses."""
    for name, value in config_to_dict(cfg).items():
        reason = check_value(type(cfg), name, value, ranges)
        if reason:
            raise ValueError(f'parameter {reason}')


def read_config(node, cls: Type[C]) -> C:
    """Build `cls` from the node's current parameter values."""
    values = {f.name: node.get_parameter(f.name).value for f in config_fields(cls)}
    return config_from_dict(cls, values)


def check_value(cls: type, name: str, value, ranges: dict | None = None) -> str | None:
    """Return why `value` is not acceptable for field `name` of `cls`, or None if it is."""
    default = config_to_dict(cls())[name]
    kind = _base_type(default)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        return f'{name} must be {kind.__name__}, got {type(value).__name__} {value!r}'
    lo_hi = (ranges or {}).get(name)
    if lo_hi is not None:
        lo, hi = lo_hi
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            return f'{name}={value!r} is outside [{lo}, {hi}]'
    elif kind in (int, float) and default >= 0 and value < 0:
        return f'{name}={value!r} must be >= 0'
    if kind is float and value != value:
        return f'{name} must not be NaN'
    return None


def validate_change(cls: type, current, changes: dict, ranges: dict | None = None):
    """Return (new config or None, reason) for applying `changes` to `current`."""
    for name, value in changes.items():
        reason = check_value(cls, name, value, ranges)
        if reason:
            return None, reason
    values = config_to_dict(current)
    values.update(changes)
    try:
        return config_from_dict(cls, values), ''
    except (TypeError, ValueError) as exc:
        return None, str(exc)


def add_validation(node, classes: list[type], ranges: dict | None = None,
                   on_change: Callable[[dict], None] | None = None) -> None:
    """Check the node's current values, then install a callback checking changes.

    The values given at start-up (parameter overrides, a parameter file) are checked
    first with `check_config`; later changes go through the on-set-parameters callback.

    Args:
        node: the rclpy Node whose parameters were declared with `declare_config`.
        classes: the config dataclasses the node's parameters came from.
        ranges: field name -> (low, high) inclusive bounds (None for open).
        on_change: called with the accepted {name: value} changes.

    Raises:
        ValueError: a start-up value is refused (the first field, in `classes` order).
    """
    for cls in classes:
        check_config(read_config(node, cls), ranges)
    owners = {f.name: cls for cls in classes for f in config_fields(cls)}

    def callback(params) -> SetParametersResult:
        grouped: dict = {}
        for p in params:
            cls = owners.get(p.name)
            if cls is None:
                continue    # parameters not from a config (use_sim_time, ...)
            grouped.setdefault(cls, {})[p.name] = p.value
        for cls, changes in grouped.items():
            current = read_config(node, cls)
            new, reason = validate_change(cls, current, changes, ranges)
            if new is None:
                return SetParametersResult(successful=False, reason=reason)
        if on_change is not None:
            on_change({p.name: p.value for p in params if p.name in owners})
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(callback)


if __name__ == '__main__':
    # Kept so `python -m mmdslam_ros.nodes.params` still regenerates config/*.yaml.
    from mmdslam_ros.nodes.param_files import main
    main()
