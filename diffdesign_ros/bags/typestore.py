"""The rosbags type store of ``diffdesign_msgs``, built from the ``msg_defs/`` files.

The ``.msg/.srv/.action`` files of the interface package are the single schema source: rclpy
uses the package colcon builds from them, bag writing and reading registers the same files
here. Services and actions get ROS 2's derived types (``<Srv>_Request/_Response/_Event``,
``<Action>_Goal/_Result/_Feedback``, ...) so that every RIHS01 hash equals rclpy's (tested in
``test/test_interfaces.py``).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

PKG = 'diffdesign_msgs'


def msg_defs_dir() -> Path:
    """Find the interface definitions: ``$DIFFDESIGN_MSG_DEFS``, the source tree, or an install.

    Looks, in order, at the ``DIFFDESIGN_MSG_DEFS`` environment variable, ``msg_defs/`` next
    to this package (source checkout / editable install) and ``share/diffdesign_msgs`` of
    every prefix on ``AMENT_PREFIX_PATH`` (colcon install). Raises FileNotFoundError naming
    the places it looked.
    """
    tried = []
    env = os.environ.get('DIFFDESIGN_MSG_DEFS')
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[2] / 'msg_defs')
    for prefix in filter(None, os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)):
        candidates.append(Path(prefix) / 'share' / PKG)
    for path in candidates:
        tried.append(str(path))
        if (path / 'msg' / 'DesignBatch.msg').is_file():
            return path
    raise FileNotFoundError(
        f'{PKG} interface files not found (looked in: {", ".join(tried)}); set '
        'DIFFDESIGN_MSG_DEFS to the msg_defs/ folder or source the install tree')


def sections(text: str) -> list[str]:
    """Split the text of a ``.srv``/``.action`` file at its ``---`` lines."""
    parts, cur = [], []
    for line in text.splitlines():
        if line.strip() == '---':
            parts.append('\n'.join(cur) + '\n')
            cur = []
        else:
            cur.append(line)
    parts.append('\n'.join(cur) + '\n')
    return parts


def _placeholder(name: str) -> str:
    """Parse everything as ``<pkg>/msg/<Name>``: rosbags' .msg parser only knows msg/ names."""
    return f'{PKG}/msg/{name.rsplit("/", 1)[-1]}'


def _rename(desc, names: dict[str, str]):
    kind, rest = desc
    if isinstance(rest, str):
        return (kind, names.get(rest, rest))
    if isinstance(rest, tuple) and len(rest) == 2 and isinstance(rest[0], tuple):
        return (kind, (_rename(rest[0], names), rest[1]))
    return desc


def _char_as_uint8(desc):
    kind, rest = desc
    if isinstance(rest, tuple) and rest and rest[0] == 'char':
        return (kind, ('uint8', *rest[1:]))
    if isinstance(rest, tuple) and len(rest) == 2 and isinstance(rest[0], tuple):
        return (kind, (_char_as_uint8(rest[0]), rest[1]))
    return desc


def build_typestore(defs: Path | None = None):
    """Register the interface files in a rosbags type store (Kilted base), with derived types.

    Services become ``<Srv>_Request/_Response/_Event`` plus the ``<Srv>`` type whose RIHS01
    hash ROS uses; actions become ``_Goal/_Result/_Feedback``, the ``_SendGoal``/``_GetResult``
    services, the ``_FeedbackMessage`` and the ``<Action>`` type, as
    rosidl_generator_type_description does.

    The Kilted base types are re-registered with ``.msg`` ``char`` as ``uint8``: rosidl reads
    the (deprecated) ``char`` of a .msg file as uint8, rosbags keeps it as char, which changes
    the RIHS01 hash of service_msgs/ServiceEventInfo (``char[16] client_gid``) and so of every
    service, service event and action type. CDR bytes are the same either way.
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: PLC0415

    defs = msg_defs_dir() if defs is None else Path(defs)
    kilted = get_typestore(Stores.ROS2_KILTED)
    store = get_typestore(Stores.EMPTY)
    store.register({
        name: (consts, [(f, _char_as_uint8(d)) for f, d in fields])
        for name, (consts, fields) in kilted.fielddefs.items()})
    typs: dict = {}
    names: dict[str, str] = {}
    ph = _placeholder

    def add(full: str, text: str) -> None:
        names[ph(full)] = full
        typs.update(get_types_from_msg(text, ph(full)))

    def add_service(full: str, request: str, response: str) -> None:
        add(f'{full}_Request', request)
        add(f'{full}_Response', response)
        add(f'{full}_Event', (
            'service_msgs/ServiceEventInfo info\n'
            f'{ph(full + "_Request")}[<=1] request\n{ph(full + "_Response")}[<=1] response\n'))
        add(full, (
            f'{ph(full + "_Request")} request_message\n'
            f'{ph(full + "_Response")} response_message\n'
            f'{ph(full + "_Event")} event_message\n'))

    for path in sorted((defs / 'msg').glob('*.msg')):
        add(f'{PKG}/msg/{path.stem}', path.read_text())
    for path in sorted((defs / 'srv').glob('*.srv')):
        add_service(f'{PKG}/srv/{path.stem}', *sections(path.read_text()))
    for path in sorted((defs / 'action').glob('*.action')):
        full = f'{PKG}/action/{path.stem}'
        goal, result, feedback = sections(path.read_text())
        add(f'{full}_Goal', goal)
        add(f'{full}_Result', result)
        add(f'{full}_Feedback', feedback)
        add_service(
            f'{full}_SendGoal',
            f'unique_identifier_msgs/UUID goal_id\n{ph(full + "_Goal")} goal\n',
            'bool accepted\nbuiltin_interfaces/Time stamp\n')
        add_service(
            f'{full}_GetResult', 'unique_identifier_msgs/UUID goal_id\n',
            f'int8 status\n{ph(full + "_Result")} result\n')
        add(f'{full}_FeedbackMessage',
            f'unique_identifier_msgs/UUID goal_id\n{ph(full + "_Feedback")} feedback\n')
        add(full, ''.join(f'{ph(full + suffix)} {field}\n' for suffix, field in (
            ('_Goal', 'goal'), ('_Result', 'result'), ('_Feedback', 'feedback'),
            ('_SendGoal', 'send_goal_service'), ('_GetResult', 'get_result_service'),
            ('_FeedbackMessage', 'feedback_message'))))

    store.register({
        names.get(name, name): (consts, [(f, _rename(d, names)) for f, d in fields])
        for name, (consts, fields) in typs.items()})
    return store


@functools.cache
def default_typestore():
    """Return the type store of :func:`msg_defs_dir`, built once per process."""
    return build_typestore()


def make_message(store, typename: str, values: dict | None = None):
    """Instantiate a rosbags message from nested field values (missing fields: zero/empty).

    ``values`` maps field names to plain Python values, arrays or nested dicts; arrays of base
    types become numpy arrays of the field's dtype, sequences of messages take lists of dicts.
    Raises KeyError for an unknown field name.
    """
    from rosbags.typesys.base import Nodetype  # noqa: PLC0415

    values = dict(values or {})
    kwargs = {}
    for field, (kind, rest) in store.fielddefs[typename][1]:
        value = values.pop(field, None)
        if kind == Nodetype.NAME:
            kwargs[field] = (value if value is not None and not isinstance(value, dict)
                             else make_message(store, rest, value or {}))
        elif kind == Nodetype.BASE:
            typ = rest[0]
            default = '' if typ == 'string' else (False if typ == 'bool' else 0)
            kwargs[field] = default if value is None else value
        else:  # sequence / array: of base types (numpy) or of messages (a list)
            (sub_kind, sub), _count = rest
            if sub_kind == Nodetype.NAME:
                kwargs[field] = [v if not isinstance(v, dict) else make_message(store, sub, v)
                                 for v in (value or [])]
            elif sub_kind == Nodetype.BASE:
                kwargs[field] = np.asarray([] if value is None else value,
                                           dtype=np.dtype(sub[0]))
            else:
                raise TypeError(f'{typename}.{field}: nested arrays are not supported')
    if values:
        raise KeyError(f'{typename} has no field(s) {", ".join(sorted(values))}')
    return store.types[typename](**kwargs)
