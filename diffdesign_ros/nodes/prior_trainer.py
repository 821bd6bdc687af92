"""The prior_trainer node: learn from the design server's runs, live or replayed; publish versions.

Started by :mod:`.prior_trainer_node`.
Subscribes to the design server's run topics (``<design_server>/goal``, ``task``,
``candidates``, ``energies``, ``result``, with the QoS of
:data:`diffdesign_ros.bags.recorder.ROLE_QOS`, so that latched goals and results reach it
too), feeds every message to an :class:`~diffdesign_ros.diffusion.collect.ExampleCollector`
(ground-truth energies only unless ``backends`` says otherwise; duplicates counted once;
foreign, truncated or mismatched runs logged and not learned from) and fine-tunes the prior
every ``retrain_every`` new examples, or when service ``~/retrain``
(diffdesign_msgs/srv/RetrainPrior) is called. Each round is written to ``weights_dir`` as the
next version (:func:`~diffdesign_ros.diffusion.versions.write_version`, atomic) and published
on ``~/version`` (std_msgs/String, latched: JSON with ``name``, ``version``, ``path``,
``size``, ``sha256``). Training runs in a worker thread of its own, never in an executor
callback; the service's callback awaits the round.
"""

from __future__ import annotations

import dataclasses
import threading

from rclpy.node import Node

from diffdesign_ros.nodes.common import bounded, declare, designs_array, qos_profile

#: Subscriber queue depth of the batch topics (a replay at full speed bursts them).
SUBSCRIBER_DEPTH = 1000


class PriorTrainerNode(Node):
    """Collect examples from the run topics; fine-tune and publish prior versions."""

    def __init__(self) -> None:
        """Declare the parameters, load the newest prior, subscribe, start the worker."""
        super().__init__('prior_trainer')
        from diffdesign_msgs.action import Optimize  # noqa: PLC0415
        from diffdesign_msgs.msg import DesignBatch, EnergyBatch, TaskSpec  # noqa: PLC0415
        from diffdesign_msgs.srv import RetrainPrior  # noqa: PLC0415
        from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: PLC0415
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: PLC0415
        from std_msgs.msg import String  # noqa: PLC0415

        from diffdesign_ros.bags.dataset import DatasetFilter  # noqa: PLC0415
        from diffdesign_ros.bags.recorder import ROLE_QOS  # noqa: PLC0415
        from diffdesign_ros.diffusion.finetune import FinetuneConfig, PriorTrainer  # noqa: PLC0415

        p = {
            'weights_dir': declare(self, 'weights_dir', 'priors',
                                   'folder of the prior versions (relative: to the cwd)'),
            'task': declare(self, 'task', 'contain', 'the prior to train: prior_<task>_v*.pt'),
            'initial_weights': declare(self, 'initial_weights', '',
                                       "prior to start from while weights_dir has no version "
                                       "('' = the task's shipped prior)"),
            'retrain_every': declare(self, 'retrain_every', 256,
                                     'new examples that start a round (0: on ~/retrain only)',
                                     int_range=(0, 10**9)),
            'backends': declare(self, 'backends', ['ground_truth'],
                                'backends whose energies are learned from'),
            'default_backend': declare(self, 'default_backend', 'ground_truth',
                                       "backend of runs that name none (the evaluator's "
                                       'default_backend)'),
            'allow_incomplete': declare(self, 'allow_incomplete', False,
                                        'also learn from runs that never got a result'),
            'max_percentile': declare(self, 'max_percentile', 1.0,
                                      'train on cost percentiles <= this (1: all)',
                                      float_range=(0.0, 1.0)),
            'result_wait': declare(self, 'result_wait', 30.0,
                                   's a result waits for the iterations it counts',
                                   float_range=(0.1, 86400.0)),
            'steps': declare(self, 'finetune_steps', 500, 'optimiser steps of a round',
                             int_range=(1, 10**7)),
            'batch': declare(self, 'finetune_batch', 128, 'examples per step',
                             int_range=(1, 65536)),
            'lr': declare(self, 'finetune_lr', 3e-4, 'initial learning rate of a round',
                          float_range=(1e-8, 1.0)),
            'ema': declare(self, 'finetune_ema', 0.99, 'EMA decay of the weights',
                           float_range=(0.0, 0.999999)),
            'threads': declare(self, 'torch_threads', 1, 'torch threads of training',
                               int_range=(1, 256)),
            'design_server': declare(self, 'design_server', '/design_server',
                                     "namespace of the design server's run topics"),
            'bags': declare(self, 'bags', [''],
                            'bags or folders of bags to learn from at start (the design '
                            "server's bag_dir: what a restarted trainer heard before)"),
        }
        import torch  # noqa: PLC0415

        torch.set_num_threads(int(p['threads']))
        self.trainer = PriorTrainer(
            p['weights_dir'], p['task'], initial_weights=p['initial_weights'],
            retrain_every=p['retrain_every'],
            finetune=FinetuneConfig(steps=p['steps'], batch=p['batch'], lr=p['lr'],
                                    lr_final=p['lr'] / 10, ema=p['ema']),
            flt=DatasetFilter(max_percentile=p['max_percentile']),
            backends=tuple(p['backends']), default_backend=p['default_backend'],
            allow_incomplete=p['allow_incomplete'], result_wait_s=p['result_wait'])
        self._msg_types = {'String': String, 'Response': RetrainPrior.Response}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.version_pub = self.create_publisher(String, '~/version', latched)
        group = ReentrantCallbackGroup()
        ns = p['design_server'].rstrip('/')
        types = {'goal': Optimize.Goal, 'task': TaskSpec, 'candidates': DesignBatch,
                 'energies': EnergyBatch, 'result': Optimize.Result}
        self.subs = []
        for role, cls in types.items():
            spec = ROLE_QOS[role]
            spec = dataclasses.replace(spec, depth=max(spec.depth, SUBSCRIBER_DEPTH))
            self.subs.append(self.create_subscription(
                cls, f'{ns}/{role}', getattr(self, f'_on_{role}'), qos_profile(spec),
                callback_group=group))
        self.create_service(RetrainPrior, '~/retrain', self._on_retrain, callback_group=group)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._requests: list = []   # (future, executor) of ~/retrain calls waiting for a round
        self._lock = threading.Lock()
        self._training = False
        self._start_bags = [b for b in p['bags'] if b]
        self._worker = threading.Thread(target=self._work, name='prior-train', daemon=True)
        self._worker.start()
        if self.trainer.version is not None:
            self._publish(self.trainer.version)
        v = self.trainer.version
        self.get_logger().info(
            f'prior_trainer ready: {p["task"]} from {self.trainer.base_path} '
            f'(version {v.version if v else 0}); versions in {self.trainer.weights_dir}; '
            f'listening on {ns}/*')

    # ----------------------------------------------------------------- messages
    def _task(self, msg):
        from diffdesign_ros.diffusion.collect import TaskKey  # noqa: PLC0415

        return TaskKey.of(msg.name, msg.goal, msg.backend)

    def _feed(self, what: str, run_id: str, call) -> None:
        """Run ``call`` (a collector method); log what it rejected or completed."""
        from diffdesign_ros.diffusion.collect import RunRejected  # noqa: PLC0415

        try:
            added = call()
        except RunRejected as exc:
            log = self.get_logger().info if exc.kind == 'backend' else self.get_logger().warn
            log(bounded(f'not learning from it: {exc}'))
            return
        except ValueError as exc:  # a batch whose sizes do not add up
            self.get_logger().warn(bounded(f'{what} ignored: {exc}'))
            return
        if added:
            n = added if isinstance(added, int) else sum(len(i.energies)
                                                         for i in added.iterations)
            run_id = run_id or getattr(added, 'run_id', '')
            self.get_logger().info(f'run {run_id}: {n} examples collected '
                                   f'({self.trainer.collector.new_examples} new)')
        if self.trainer.due():
            self._wake.set()

    def _on_goal(self, msg) -> None:
        self._feed('goal', '', lambda: self.trainer.collector.on_goal(
            self._task(msg.task), msg.method, msg.budget, msg.seed, msg.options_json))

    def _on_task(self, msg) -> None:
        pass  # the task spec travels in every batch too

    def _on_candidates(self, msg) -> None:
        def call():
            designs = designs_array(msg)
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            return self.trainer.collector.on_candidates(msg.run_id, msg.iteration,
                                                        self._task(msg.task), designs, stamp)
        self._feed('candidate batch', msg.run_id, call)

    def _on_energies(self, msg) -> None:
        import numpy as np  # noqa: PLC0415

        self._feed('energy batch', msg.run_id, lambda: self.trainer.collector.on_energies(
            msg.run_id, msg.iteration, self._task(msg.task),
            np.asarray(msg.energies, np.float64), msg.simulator_calls, msg.compute_seconds,
            msg.gradient_calls))

    def _on_result(self, msg) -> None:
        self._feed('result', '', lambda: self.trainer.collector.on_result(
            msg.error_code, msg.iterations, msg.best_energy, list(msg.best_design),
            msg.bag_path, msg.calls_used, msg.error_msg))

    # ----------------------------------------------------------------- retraining
    async def _on_retrain(self, req, resp):
        """Queue a round for the worker and await it (the executor stays free)."""
        from rclpy.task import Future  # noqa: PLC0415

        future = Future(executor=self.executor)
        with self._lock:
            self._requests.append((future, self.executor))
        self._wake.set()
        ok, message, version = await future
        resp.success, resp.message = ok, bounded(message)
        resp.version = version.version if version else 0
        resp.path = str(version.path) if version else ''
        return resp

    def _read_start_bags(self) -> None:
        """Collect the runs of the ``bags`` parameter (each bad bag: one warning)."""
        from diffdesign_ros.bags.recorder import BagError  # noqa: PLC0415
        from diffdesign_ros.diffusion.collect import RunRejected, bag_dirs  # noqa: PLC0415

        if not self._start_bags:
            return
        added = 0
        for bag in bag_dirs(self._start_bags):
            if self._stop.is_set():
                return
            try:
                added += self.trainer.collector.add_bag(bag)
            except (BagError, RunRejected) as exc:
                self.get_logger().warn(bounded(f'not learning from it: {exc}'))
        self.get_logger().info(f'{added} examples collected from the bags of '
                               f'{", ".join(self._start_bags)}')

    def _work(self) -> None:
        """Run the worker thread: expire stale runs, train the rounds due or asked for."""
        self._read_start_bags()
        while not self._stop.is_set():
            self._wake.wait(timeout=1.0)
            self._wake.clear()
            if self._stop.is_set():
                break
            for exc in self.trainer.collector.expire():
                self.get_logger().warn(bounded(f'not learning from it: {exc}'))
            with self._lock:
                waiting, self._requests = self._requests, []
            if not waiting and not self.trainer.due():
                continue
            self._training = True
            try:
                version = self.trainer.retrain()
            except Exception as exc:  # noqa: BLE001 - a failed round keeps the last version
                outcome = (False, f'no new version: {type(exc).__name__}: {exc}', None)
                self.get_logger().warn(bounded(outcome[1]))
            else:
                self._publish(version)
                last = self.trainer.prior.meta['finetune'][-1]
                outcome = (True, f'version {version.version}: {last["examples"]} examples of '
                           f'{last["runs"]} runs, final loss {last["final_loss"]:.4f}', version)
                self.get_logger().info(f'{outcome[1]}; wrote {version.path}')
            finally:
                self._training = False
            for future, executor in waiting:
                future.set_result(outcome)
                if executor is not None:
                    executor.wake()

    def _publish(self, version) -> None:
        self.version_pub.publish(self._msg_types['String'](data=version.to_json()))

    # ----------------------------------------------------------------- lifecycle
    def request_stop(self) -> None:
        """Take no new rounds (a round in flight finishes: see :meth:`busy`)."""
        self._stop.set()
        self._wake.set()

    def busy(self) -> bool:
        """Whether a round is being trained (its version is written before it ends)."""
        return self._training

    def shutdown(self) -> None:
        """Join the worker (a round in flight is finished and committed, or never begun)."""
        self._stop.set()
        self._wake.set()
        self._worker.join(timeout=60.0)
