"""A graph on two hosts that find each other only through a Fast DDS Discovery Server.

The "hosts" are two network namespaces this test makes (``ip netns``), joined by a veth pair:
the discovery server, the evaluator and the design server in one (``10.201.N.1``), the
simulators in the other (``10.201.N.2``). Each namespace has only its own loopback, so no
node can find another over loopback or multicast: everything goes through the server at
``10.201.N.1:11811`` (``diffdesign up --discovery-server``: every node a discovery client, the
evaluator a super client). A goal runs across them while the server is killed and started
again; a simulator started afterwards joins the pool and serves the next goal alone.
Needs root and ``ip netns`` (skipped without them); the namespaces are removed at the end.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosutil import ROOT, dds_env, run_domain

from diffdesign_ros.benchmarks import netns
from diffdesign_ros.nodes.discovery import DiscoveryServer, client_env, parse_address
from diffdesign_ros.nodes.launcher import NodeGraph

CHILD = ROOT / 'test' / 'ros_child.py'


pytestmark = pytest.mark.skipif(not netns.available(), reason='needs root and ip netns')


@pytest.fixture(scope='module')
def hosts():
    """Two namespaces joined by a veth pair; ``{'graph': (ns, ip), 'sims': (ns, ip)}``."""
    with netns.two_hosts(10 + run_domain(3) % 240) as made:
        yield made


_in = netns.exec_prefix


def _wait_log(path: Path, text: str, timeout: float, graphs=()) -> None:
    deadline = time.monotonic() + timeout
    while text not in (path.read_text() if path.exists() else ''):
        dead = [n for g in graphs for n in g.dead()]
        assert time.monotonic() < deadline and not dead, f'{text!r} not in {path.name} ' \
            f'(dead: {dead})\n{_tails(path.parent)}'
        time.sleep(0.2)


def _tails(logs: Path) -> str:
    return '\n'.join(f'--- {p.name}\n{p.read_text()[-2500:]}' for p in sorted(logs.glob('*.log')))


def _goal(ns: str, env: dict, budget: int, seed: int, log: Path) -> subprocess.Popen:
    payload = {'goals': [{'task': 'contain', 'method': 'cem', 'budget': budget, 'seed': seed,
                          'options_json': '{"population": 16}'}], 'timeout': 600}
    request = log.with_suffix('.json')
    request.write_text(json.dumps(payload))
    with request.open() as stdin, log.open('w') as out:
        return subprocess.Popen([*_in(ns), sys.executable, str(CHILD), 'goals'], stdin=stdin,
                                stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)


def _result(proc: subprocess.Popen, log: Path) -> dict:
    assert proc.wait(timeout=600) == 0, log.read_text()[-6000:]
    line = [ln for ln in log.read_text().splitlines() if ln.startswith('__RESULT__')][-1]
    (res,) = json.loads(line.split(' ', 1)[1])['results']
    return res


def test_client_env_finds_the_graph_only_through_the_server():
    env = client_env({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_STATIC_PEERS': 'x',
                      'A': '1'}, '10.0.0.1', 'evaluator')
    assert env == {'A': '1', 'ROS_DISCOVERY_SERVER': '10.0.0.1:11811',
                   'ROS_SUPER_CLIENT': 'TRUE'}
    assert 'ROS_SUPER_CLIENT' not in client_env({}, 'h:7400', 'simulator')
    assert parse_address('h:7400') == ('h', 7400)
    for bad in ('', 'h:x', 'h:0', 'a;b:1'):
        with pytest.raises(ValueError, match='discovery server'):
            parse_address(bad)
    with pytest.raises(ValueError, match='discovery server'):
        NodeGraph(discovery_server='h:99999')
    assert NodeGraph(only=('simulator',), simulators=2).names == ['simulator', 'simulator_2']
    with pytest.raises(ValueError, match='only'):
        NodeGraph(only=('simulatr',))


def test_a_goal_survives_a_discovery_server_restart_and_a_new_simulator_joins(
        hosts, install_prefix, tmp_path):
    (ns_g, ip_g), (ns_s, _ip_s) = hosts['graph'], hosts['sims']
    env = dds_env(tmp_path, run_domain(3))
    logs = tmp_path / 'logs'
    server = DiscoveryServer(f'{ip_g}:11811', prefix=_in(ns_g), log=tmp_path / 'ds.log')
    address = server.address
    graph = NodeGraph(only=('evaluator', 'design_server'), discovery_server=address,
                      prefix=_in(ns_g), env=env, cwd=tmp_path, log_dir=logs, echo=False,
                      extra_ros_args={'design_server': ['-p', f'bag_dir:={tmp_path}/bags']})
    sims = NodeGraph(only=('simulator',), discovery_server=address, prefix=_in(ns_s),
                     env=env, cwd=tmp_path, log_dir=logs / 'sims', echo=False,
                     extra_ros_args={'simulator': ['-p', 'publish_states:=false']})
    late = NodeGraph(only=('simulator',), discovery_server=address, prefix=_in(ns_s),
                     env=env, cwd=tmp_path, log_dir=logs / 'late', echo=False,
                     extra_ros_args={'simulator': ['-r', '__ns:=/late', '-p',
                                                   'publish_states:=false']})
    client = client_env(env, address, 'client')
    evaluator_log = logs / 'evaluator.log'
    server.start()
    try:
        with graph, sims:
            _wait_log(evaluator_log, 'simulator /simulate joined the pool', 120, (graph, sims))
            run = _goal(ns_g, client, 96, 1, tmp_path / 'goal1.log')
            _wait_log(logs / 'design_server.log', ': cem on contain', 120, (graph, sims))
            time.sleep(1.0)
            assert run.poll() is None, 'the goal ended before the server was killed'
            server.kill()  # SIGKILL, mid-run
            time.sleep(3.0)
            server.start()
            res = _result(run, tmp_path / 'goal1.log')
            assert res['error_code'] == 0 and res['calls_used'] == 96, res
            # a simulator started after the restart is found through the server alone
            with late:
                _wait_log(evaluator_log, 'simulator /late/simulate joined the pool', 120,
                          (graph, late))
                sims.kill('simulator')  # the first one gone: the newcomer serves alone
                res = _result(_goal(ns_g, client, 32, 2, tmp_path / 'goal2.log'),
                              tmp_path / 'goal2.log')
                assert res['error_code'] == 0 and res['calls_used'] == 32, res
    finally:
        server.kill()
    assert 'simulated' in (logs / 'late' / 'simulator.log').read_text()
