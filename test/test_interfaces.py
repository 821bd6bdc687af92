"""diffdesign_msgs: the built interface package under rclpy, and rosbags' view of the same files.

The ROS parts run in child processes launched the way a ROS user launches a node: with
`install/setup.bash` sourced and the `ros-wheels-bootstrapper` guard variable removed, so the
child re-executes itself once with LD_LIBRARY_PATH set (quirk (b) in msg_defs/README.md). The
pytest process itself never imports rclpy: it may have started before the ROS wheels were
installed, and the loader reads LD_LIBRARY_PATH only at process start. This file is also the
child's script (`python test/test_interfaces.py MODE`, JSON on stdin, JSON on the last stdout
line).

The install tree is built by `make interfaces` (idempotent, a no-op when up to date) in a
session fixture; DIFFDESIGN_ROS_INSTALL selects another install folder (make's ROS_INSTALL).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from rosutil import INSTALL, PKG, ROOT, ros_child_env

from diffdesign_ros.bags.typestore import build_typestore, make_message

MSG_DEFS = ROOT / 'msg_defs'
RESULT_MARK = '__RESULT__ '
# DDS test isolation: a domain of its own, discovery on this host only, logs in the tmp dir.
DDS_DOMAIN_ID = 61

ERROR_CODES = {
    'srv/Simulate_Response': {
        'NONE': 0, 'UNKNOWN_TASK': 1, 'INVALID_DESIGN': 2, 'INVALID_REQUEST': 3,
        'SIMULATION_FAILED': 4,
    },
    'srv/Evaluate_Response': {
        'NONE': 0, 'UNKNOWN_TASK': 1, 'INVALID_DESIGN': 2, 'INVALID_REQUEST': 3,
        'SIMULATION_FAILED': 4,
    },
    'action/Optimize_Result': {
        'NONE': 0, 'UNKNOWN_TASK': 1, 'UNKNOWN_METHOD': 2, 'INVALID_BUDGET': 3,
        'INVALID_OPTIONS': 4, 'SIMULATION_FAILED': 5, 'CANCELED': 6, 'INTERNAL': 7,
        'INVALID_PRIOR': 8,
    },
    'srv/SampleDesigns_Response': {
        'NONE': 0, 'UNKNOWN_TASK': 1, 'INVALID_REQUEST': 2, 'INVALID_PRIOR': 3,
    },
}

# Field values shared by the rclpy child and rosbags. Odd-length strings, uint32 before float64
# and float32 arrays exercise CDR alignment; float32 values are exact in binary.
_TASK = {'name': 'contain', 'goal': [0.25, -1.5], 'backend': 'learned'}
_HEADER = {'stamp': {'sec': 1_700_000_000, 'nanosec': 123_456_789}, 'frame_id': 'world'}
_DESIGNS = {
    'header': _HEADER, 'run_id': 'run-7', 'iteration': 3, 'task': _TASK,
    'batch_size': 2, 'dim': 3, 'data': [0.1, 0.2, 0.3, -1.0, 2.5, 1e-9],
}
SAMPLES = {
    'msg/TaskSpec': _TASK,
    'msg/DesignBatch': _DESIGNS,
    'msg/EnergyBatch': {
        'header': _HEADER, 'run_id': 'run-7', 'iteration': 3, 'task': _TASK,
        'energies': [0.5, -2.25], 'simulator_calls': 2, 'compute_seconds': 0.0625,
        'best_energy': -2.25, 'mean_energy': -0.875,
    },
    'srv/Simulate_Request': {'task': _TASK, 'designs': _DESIGNS, 'return_frames': True},
    'srv/Simulate_Response': {
        'error_code': 4, 'error_msg': 'boom', 'n_particles': 2,
        'final_positions': [0.5, 0.25, -0.125, 1.0, 2.0, 3.0, 4.0, 5.0], 'n_frames': 1,
        'frames': [1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5], 'energies': [1.5, 2.5],
    },
    'srv/Evaluate_Request': {'task': _TASK, 'designs': _DESIGNS, 'want_gradient': True,
                             'return_frames': True},
    'srv/Evaluate_Response': {
        'error_code': 2, 'error_msg': 'bad design', 'energies': [0.5, 0.75],
        'gradients': [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 'simulator_calls': 2, 'n_particles': 1,
        'n_frames': 2, 'frames': [0.5, 0.25, 1.5, 2.5, -0.5, 0.75, 3.0, 4.0],
    },
    'srv/SampleDesigns_Request': {
        'task': _TASK, 'n': 16, 'percentile': 0.25, 'cfg_scale': 2.5, 'steps': 8, 'seed': 3,
        'weights': 'weights/prior_contain.pt',
    },
    'srv/SampleDesigns_Response': {
        'error_code': 3, 'error_msg': 'no prior', 'designs': _DESIGNS, 'seconds': 0.015625,
    },
    'action/Optimize_Goal': {
        'task': _TASK, 'method': 'cem', 'budget': 64, 'seed': 7,
        'options_json': '{"population": 16}',
    },
    'action/Optimize_Result': {
        'error_code': 6, 'error_msg': 'canceled', 'best_design': [0.1, 0.2, 0.3],
        'best_energy': -3.5, 'calls_used': 48, 'iterations': 3, 'bag_path': 'bags/run-7',
        'rollout_calls': 1,
    },
    'action/Optimize_Feedback': {
        'iteration': 2, 'calls_used': 32, 'best_energy': -3.0, 'mean_energy': -1.25,
    },
}


# --------------------------------------------------------------------------------------------
# The schema files, read directly (no ROS needed)


def _interface_files() -> list[Path]:
    return sorted(p for sub in ('msg', 'srv', 'action') for p in (MSG_DEFS / sub).glob(f'*.{sub}'))


_FIELD = re.compile(r'^\s*([A-Za-z][\w/]*(?:\[[^\]]*\])?)\s+([a-z]\w*)\s*(?:#.*)?$')


def test_package_manifest_is_an_interface_package():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(MSG_DEFS))
    assert pkg.name == PKG
    assert pkg.package_format == 3
    assert pkg.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in {g.name for g in pkg.member_of_groups}
    assert {'ament_cmake', 'rosidl_default_generators'} <= {
        d.name for d in pkg.buildtool_depends}
    assert 'rosidl_default_runtime' in {d.name for d in pkg.exec_depends}


def test_every_interface_is_generated_and_every_field_documented():
    cmake = (MSG_DEFS / 'CMakeLists.txt').read_text()
    files = _interface_files()
    assert {p.name for p in files} == {
        'TaskSpec.msg', 'DesignBatch.msg', 'EnergyBatch.msg', 'Simulate.srv', 'Evaluate.srv',
        'SampleDesigns.srv', 'RetrainPrior.srv', 'Optimize.action'}
    for path in files:
        rel = path.relative_to(MSG_DEFS).as_posix()
        assert f'"{rel}"' in cmake, f'{rel} missing from rosidl_generate_interfaces()'
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if _FIELD.match(line):
                assert i > 0 and lines[i - 1].lstrip().startswith('#'), (
                    f'{rel}:{i + 1}: field without a comment line above it: {line!r}')


# --------------------------------------------------------------------------------------------
# rosbags' type store built from the same files


def _as_plain(obj):
    """Turn a rosbags message into nested dicts/lists for comparison with SAMPLES."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _as_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if hasattr(obj, 'tolist'):
        return obj.tolist()
    return obj


def _approx_equal(got, want) -> bool:
    if isinstance(want, dict):
        return all(_approx_equal(got[k], v) for k, v in want.items())
    if isinstance(want, list):
        return len(got) == len(want) and all(
            _approx_equal(g, w) for g, w in zip(got, want, strict=True))
    return got == want


_PRIMITIVE_SIZE = {
    'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2, 'uint16': 2,
    'int32': 4, 'uint32': 4, 'float32': 4, 'int64': 8, 'uint64': 8, 'float64': 8,
}


def cdr_padding(store, typename: str, raw: bytes) -> set[int]:
    """Offsets in `raw` (CDR, little endian, 4-byte encapsulation header) that are padding.

    Walks the field definitions the way CDR lays them out: each primitive aligned to its size
    (relative to the end of the header), strings and sequences as a uint32 length first, a
    sequence's primitive elements aligned only when it is not empty; trailing bytes after the
    last field are padding too.
    """
    from rosbags.typesys.base import Nodetype

    data = memoryview(raw)[4:]
    pads: set[int] = set()
    pos = 0

    def align(size: int) -> None:
        nonlocal pos
        new = -(-pos // size) * size
        pads.update(range(pos + 4, new + 4))
        pos = new

    def u32() -> int:
        nonlocal pos
        align(4)
        value = int.from_bytes(data[pos:pos + 4], 'little')
        pos += 4
        return value

    def primitive(typ: str, count: int = 1) -> None:
        nonlocal pos
        if typ == 'string':
            for _ in range(count):
                length = u32()  # counts the terminating NUL
                pos += length
        elif count:
            align(_PRIMITIVE_SIZE[typ])
            pos += count * _PRIMITIVE_SIZE[typ]

    def elements(desc, count: int) -> None:
        kind, rest = desc
        if kind == Nodetype.NAME:
            for _ in range(count):
                struct(rest)
        else:
            primitive(rest[0], count)

    def struct(name: str) -> None:
        for _, (kind, rest) in store.fielddefs[name][1]:
            if kind == Nodetype.NAME:
                struct(rest)
            elif kind == Nodetype.BASE:
                primitive(rest[0])
            elif kind == Nodetype.ARRAY:
                elements(rest[0], rest[1])
            else:
                elements(rest[0], u32())

    struct(typename)
    assert 0 <= len(data) - pos < 4, f'{typename}: CDR walk ended at {pos} of {len(data)}'
    pads.update(range(pos + 4, len(raw)))
    return pads


@pytest.fixture(scope='session')
def typestore():
    """Build the rosbags type store of msg_defs/ (diffdesign_ros.bags.typestore)."""
    return build_typestore(MSG_DEFS)


# --------------------------------------------------------------------------------------------
# Building the install tree and launching ROS children


def ros_child_command(mode: str) -> list[str]:
    """`source install/setup.bash && exec python test/test_interfaces.py MODE`."""
    script = f'source "{INSTALL / "setup.bash"}" && exec "{sys.executable}" "{__file__}" {mode}'
    return ['bash', '-c', script]


def _parse_result(proc_stdout: str, stderr: str) -> dict:
    for line in reversed(proc_stdout.splitlines()):
        if line.startswith(RESULT_MARK):
            return json.loads(line[len(RESULT_MARK):])
    raise AssertionError(f'child printed no result:\n{proc_stdout[-4000:]}\n{stderr[-4000:]}')


def _rosbags_cdr(store, key: str) -> bytes:
    typename = f'{PKG}/{key}'
    return bytes(store.serialize_cdr(make_message(store, typename, SAMPLES[key]), typename))


def run_ros_child(mode: str, payload: dict, env: dict[str, str], timeout: float = 120) -> dict:
    proc = subprocess.run(ros_child_command(mode), input=json.dumps(payload), env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f'{mode} child failed:\n{proc.stdout[-4000:]}{proc.stderr[-8000:]}')
    return _parse_result(proc.stdout, proc.stderr)


@pytest.fixture(scope='session')
def rclpy_probe(install_prefix, typestore, tmp_path_factory) -> dict:
    """One child: every sample through rclpy, constants, and the typesupports' type hashes."""
    tmp = tmp_path_factory.mktemp('rclpy_probe')
    payload = {
        'samples': SAMPLES,
        'constants': {k: sorted(v) for k, v in ERROR_CODES.items()},
        'hash_types': sorted(n for n in typestore.fielddefs if n.startswith(f'{PKG}/')),
        'rosbags_cdr': {key: _rosbags_cdr(typestore, key).hex() for key in SAMPLES},
    }
    return run_ros_child('probe', payload, ros_child_env(tmp))


# --------------------------------------------------------------------------------------------
# The tests


def test_rclpy_imports_the_built_package(rclpy_probe, install_prefix):
    assert rclpy_probe['bootstrapped'] == '1'  # the child re-executed itself once (quirk b)
    assert str(install_prefix / 'lib') in rclpy_probe['ld_library_path'].split(os.pathsep)
    for module in ('msg', 'srv', 'action'):
        assert rclpy_probe['modules'][module].startswith(str(install_prefix)), rclpy_probe


@pytest.mark.parametrize('key', sorted(SAMPLES))
def test_rclpy_serialization_round_trip(rclpy_probe, key):
    result = rclpy_probe['roundtrip'][key]
    assert result['differs_from_default'], f'{key}: sample left the message at its defaults'
    assert result['round_trip_equal'], key


def test_error_code_constants(rclpy_probe):
    assert rclpy_probe['constants'] == ERROR_CODES


def test_every_run_status_has_its_optimize_result_code():
    """The codes a goal's result carries for each way a run ends (bags record the same)."""
    from diffdesign_ros.bags.fields import STATUS_CODES
    from diffdesign_ros.optim import run

    codes = ERROR_CODES['action/Optimize_Result']
    assert STATUS_CODES == {run.SUCCEEDED: codes['NONE'],
                            run.SIMULATION_FAILED: codes['SIMULATION_FAILED'],
                            run.CANCELED: codes['CANCELED'], run.METHOD_FAILED: codes['INTERNAL']}


@pytest.mark.parametrize('key', sorted(SAMPLES))
def test_rosbags_cdr_equals_rclpy(rclpy_probe, typestore, key):
    """Same CDR both ways; DesignBatch and EnergyBatch are what the bags record.

    rclpy's `serialize_message` (Fast CDR) skips alignment padding without writing it, so those
    bytes hold whatever the buffer held (they change from call to call); rosbags writes zeros.
    Every other byte must be equal, and each side must read the other's bytes back.
    """
    typename = f'{PKG}/{key}'
    probe = rclpy_probe['roundtrip'][key]
    theirs = bytes.fromhex(probe['cdr'])
    ours = _rosbags_cdr(typestore, key)
    pads = cdr_padding(typestore, typename, ours)
    assert len(ours) == len(theirs)
    assert [i for i in range(len(ours)) if i not in pads and ours[i] != theirs[i]] == []
    assert all(ours[i] == 0 for i in pads)
    assert probe['reads_rosbags_bytes'], f'rclpy read rosbags bytes of {key} differently'
    back = typestore.deserialize_cdr(theirs, typename)
    assert _approx_equal(_as_plain(back), SAMPLES[key])


def test_rosbags_type_hashes_equal_rclpy(rclpy_probe, typestore, install_prefix):
    """RIHS01: rosbags == the generated typesupport (what rcl reports) == the build's JSON."""
    ts_hashes = rclpy_probe['type_hashes']
    built = {}
    for path in (install_prefix / 'share' / PKG).glob('*/*.json'):
        for entry in json.loads(path.read_text())['type_hashes']:
            built[entry['type_name']] = entry['hash_string']
    names = sorted(n for n in typestore.fielddefs if n.startswith(f'{PKG}/'))
    assert len(names) == 3 + 4 * 4 + (3 + 2 * 4 + 2), names  # msgs, srvs, action family
    for name in names:
        ours = typestore.hash_rihs01(name)
        assert ours == ts_hashes[name], name
        assert ours == built[name], name


@pytest.mark.parametrize('transports', ['DEFAULT', 'UDPv4'])
def test_dds_publish_receive_on_localhost(install_prefix, typestore, tmp_path, transports):
    """A designer process publishes a DesignBatch, an evaluator process answers EnergyBatch.

    Fast DDS's default transports on one host are shared memory + UDP; UDPv4 alone forces
    the samples through the loopback interface.
    """
    run_id = f'test-{uuid.uuid4().hex[:12]}'
    base = f'/diffdesign_test_{run_id.replace("-", "_")}'
    sample = {**_DESIGNS, 'run_id': run_id}
    payload = {'run_id': run_id, 'designs_topic': f'{base}/designs',
               'energies_topic': f'{base}/energies', 'sample': sample, 'timeout': 45.0}
    env = ros_child_env(tmp_path, ROS_DOMAIN_ID=str(DDS_DOMAIN_ID),
                        ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                        FASTDDS_BUILTIN_TRANSPORTS=transports)
    (tmp_path / 'payload.json').write_text(json.dumps(payload))
    logs = {name: (tmp_path / f'evaluator.{name}') for name in ('out', 'err')}
    with open(tmp_path / 'payload.json') as stdin, open(logs['out'], 'w') as stdout, \
            open(logs['err'], 'w') as stderr:
        evaluator = subprocess.Popen(ros_child_command('evaluator'), stdin=stdin, stdout=stdout,
                                     stderr=stderr, env=env, cwd=ROOT)
        try:
            designer = run_ros_child('designer', payload, env, timeout=90)
            evaluator.wait(timeout=60)
        finally:
            if evaluator.poll() is None:
                evaluator.kill()
                evaluator.wait()
    out, err = logs['out'].read_text(), logs['err'].read_text()
    assert evaluator.returncode == 0, f'evaluator failed:\n{out[-4000:]}{err[-8000:]}'
    evaluated = _parse_result(out, err)

    for child in (designer, evaluated):
        assert child['domain_id'] == DDS_DOMAIN_ID
        assert child['discovery_range'] == 'LOCALHOST'
        assert child['bootstrapped'] == '1'
    # the evaluator got exactly what was sent
    assert _approx_equal(evaluated['received'], sample)
    # the designer got energies = row sums back
    dim = sample['dim']
    rows = [sample['data'][i:i + dim] for i in range(0, len(sample['data']), dim)]
    reply = designer['reply']
    assert reply['run_id'] == run_id and reply['iteration'] == sample['iteration']
    assert reply['energies'] == [sum(r) for r in rows]
    assert reply['simulator_calls'] == sample['batch_size']
    # type hashes each side reports for the other's publisher, over DDS discovery
    assert evaluated['publisher_hashes'] == [typestore.hash_rihs01(f'{PKG}/msg/DesignBatch')]
    assert designer['publisher_hashes'] == [typestore.hash_rihs01(f'{PKG}/msg/EnergyBatch')]
    print(f'DDS round trip ({transports}) {designer["seconds"]:.2f} s (discovery included)')


# --------------------------------------------------------------------------------------------
# Child side: runs under rclpy with install/setup.bash sourced


def _fill(msg, values: dict):
    for field, value in values.items():
        if isinstance(value, dict):
            _fill(getattr(msg, field), value)
        else:
            setattr(msg, field, value)
    return msg


def _rclpy_class(key: str):
    """'srv/Simulate_Request' -> diffdesign_msgs.srv._simulate.Simulate_Request."""
    import importlib

    kind, name = key.split('/')
    module = importlib.import_module(f'{PKG}.{kind}')
    base = getattr(module, name.split('_')[0])
    return getattr(sys.modules[base.__module__], name)


def _plain(msg):
    if hasattr(msg, 'get_fields_and_field_types'):
        return {f: _plain(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if hasattr(msg, 'tolist'):
        return msg.tolist()
    return msg


def _typesupport_hash(cls) -> str:
    """Read the RIHS01 hash from the generated C typesupport behind `<Class>._TYPE_SUPPORT`.

    It is the hash rcl puts into graph information (TopicEndpointInfo.topic_type_hash) and the
    type description service. The capsule points to a rosidl_{message,service,action}_type_
    support_t (rosidl_runtime_c, Kilted); get_type_hash_func is its 4th / 9th / 6th member.
    """
    import ctypes

    class TypeHash(ctypes.Structure):
        _fields_ = [('version', ctypes.c_uint8), ('value', ctypes.c_uint8 * 32)]

    meta = type(cls)
    if meta._TYPE_SUPPORT is None:
        meta.__import_type_support__()
    if hasattr(cls, 'Request') and hasattr(cls, 'Response'):
        slot = 8
    elif hasattr(cls, 'Impl'):
        slot = 5
    else:
        slot = 3
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype = ctypes.c_void_p
    get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    handle = get_pointer(meta._TYPE_SUPPORT, None)
    func_addr = ctypes.cast(handle, ctypes.POINTER(ctypes.c_void_p))[slot]
    func = ctypes.CFUNCTYPE(ctypes.POINTER(TypeHash), ctypes.c_void_p)(func_addr)
    digest = func(handle).contents
    return f'RIHS{digest.version:02d}_{bytes(digest.value).hex()}'


def _child_common() -> dict:
    return {
        'bootstrapped': os.environ.get('_ROS_WHEELS_BOOTSTRAP_COMPLETE'),
        'ld_library_path': os.environ.get('LD_LIBRARY_PATH', ''),
        'discovery_range': os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'),
    }


def child_probe(payload: dict) -> dict:
    import diffdesign_msgs.action
    import diffdesign_msgs.msg
    import diffdesign_msgs.srv
    from rclpy.serialization import deserialize_message, serialize_message

    out = _child_common()
    out['modules'] = {m.__name__.rsplit('.', 1)[-1]: m.__file__ for m in (
        diffdesign_msgs.msg, diffdesign_msgs.srv, diffdesign_msgs.action)}
    out['roundtrip'] = {}
    for key, values in payload['samples'].items():
        cls = _rclpy_class(key)
        msg = _fill(cls(), values)
        raw = serialize_message(msg)
        back = deserialize_message(raw, cls)
        from_rosbags = deserialize_message(bytes.fromhex(payload['rosbags_cdr'][key]), cls)
        out['roundtrip'][key] = {
            'cdr': bytes(raw).hex(), 'round_trip_equal': back == msg,
            'differs_from_default': msg != cls(), 'reads_rosbags_bytes': from_rosbags == msg,
            'repeat_identical': bytes(serialize_message(msg)) == bytes(raw)}
    out['constants'] = {key: {name: getattr(_rclpy_class(key), name) for name in names}
                        for key, names in payload['constants'].items()}
    out['type_hashes'] = {name: _typesupport_hash(_rclpy_class(name.split('/', 1)[1]))
                          for name in payload['hash_types']}
    return out


def _spin_until(executor, done, deadline: float, every=None, period: float = 0.2) -> None:
    next_call = 0.0
    while not done() and time.monotonic() < deadline:
        if every is not None and time.monotonic() >= next_call:
            every()
            next_call = time.monotonic() + period
        executor.spin_once(timeout_sec=0.05)


def child_designer(payload: dict) -> dict:
    """Publish the DesignBatch until the evaluator's EnergyBatch for this run comes back."""
    import rclpy
    from diffdesign_msgs.msg import DesignBatch, EnergyBatch
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    try:
        node = rclpy.create_node('interfaces_test_designer')
        replies = []
        node.create_subscription(
            EnergyBatch, payload['energies_topic'],
            lambda m: replies.append(m) if m.run_id == payload['run_id'] else None, 10)
        pub = node.create_publisher(DesignBatch, payload['designs_topic'], 10)
        msg = _fill(DesignBatch(), payload['sample'])
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        start = time.monotonic()
        _spin_until(executor, lambda: bool(replies), start + payload['timeout'],
                    every=lambda: pub.publish(msg))
        assert replies, 'no EnergyBatch came back'
        infos = node.get_publishers_info_by_topic(payload['energies_topic'])
        reply = replies[0]
        return {**_child_common(), 'seconds': time.monotonic() - start,
                'domain_id': node.context.get_domain_id(),
                'publisher_hashes': [str(i.topic_type_hash) for i in infos],
                'reply': {'run_id': reply.run_id, 'iteration': reply.iteration,
                          'energies': list(reply.energies),
                          'simulator_calls': reply.simulator_calls}}
    finally:
        rclpy.try_shutdown()


def child_evaluator(payload: dict) -> dict:
    """Answer each DesignBatch of this run with row-sum energies; stop when the designer leaves."""
    import rclpy
    from diffdesign_msgs.msg import DesignBatch, EnergyBatch
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    try:
        node = rclpy.create_node('interfaces_test_evaluator')
        pub = node.create_publisher(EnergyBatch, payload['energies_topic'], 10)
        seen = {}

        def on_designs(m):
            if m.run_id != payload['run_id']:
                return
            if not seen:
                seen['received'] = _plain(m)
                infos = node.get_publishers_info_by_topic(payload['designs_topic'])
                seen['publisher_hashes'] = [str(i.topic_type_hash) for i in infos]
            data, dim = list(m.data), m.dim
            pub.publish(EnergyBatch(
                header=m.header, run_id=m.run_id, iteration=m.iteration, task=m.task,
                energies=[sum(data[i:i + dim]) for i in range(0, len(data), dim)],
                simulator_calls=m.batch_size, compute_seconds=0.0))

        node.create_subscription(DesignBatch, payload['designs_topic'], on_designs, 10)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        deadline = time.monotonic() + payload['timeout'] + 15.0
        _spin_until(executor, lambda: bool(seen), deadline)
        assert seen, 'no DesignBatch arrived'
        _spin_until(executor, lambda: node.count_publishers(payload['designs_topic']) == 0,
                    deadline)
        return {**_child_common(), 'domain_id': node.context.get_domain_id(), **seen}
    finally:
        rclpy.try_shutdown()


if __name__ == '__main__':
    modes = {'probe': child_probe, 'designer': child_designer, 'evaluator': child_evaluator}
    result = modes[sys.argv[1]](json.loads(sys.stdin.read()))
    print(RESULT_MARK + json.dumps(result), flush=True)
