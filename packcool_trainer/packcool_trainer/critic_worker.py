"""The critic's minibatch steps in a second process, beside the actor's: one core each.

In PPO and HJBPPO the actor and the critic are separate networks with separate losses and
optimisers, and the advantages are fixed when the horizon is collected: within an update the
critic's steps never read the actor's parameters and the actor's never read the critic's. The two
sequences can therefore run at the same time, with results identical to running them one after the
other (tests/test_critic_worker.py compares the parameters bit for bit). Python threads do not get
this (the GIL: an HJBPPO iteration took 400 ms with a thread against 270 ms without), so it is a
process: the critic's flat parameters and Adam state live in shared memory, stepped in place by the
worker and read by the collecting process between updates; the horizon's critic samples are copied
into shared tensors once per update; one message per update carries the learning rate (the epochs'
minibatch orders travel with the samples), one message back the critic's mean losses; where collection
overlaps the critic's update (``overlap_collection``) the collecting process reads its own copy of the critic
meanwhile (``Algorithm.collection_critic``). The worker loads its
compiled kernels on the first update's samples, with a scratch critic; until it says it is ready the collecting
process steps the critic itself (the same shared tensors, the same sums), so start-up costs no wait and a run
does not depend on when the worker came up. Where it is safe the worker is forked (``start_method``): it then
has torch, packcool and numba's compiler registries already (``load_compiler_registries``) and is up ~0.3 s
after it starts (ready for the second update here), where a spawned one first imports them (2-3 s, 14-24 updates).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import traceback
import weakref

import torch
import torch.multiprocessing

from packcool_controller.networks import Actor, Critic
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.rollout import RolloutSamples

SPIN_SECONDS = 0.25         # how long a wait for the other process polls before it blocks (see receive)


def start_method() -> str:
    """How the critic process starts: "fork" on Linux from a process that runs one Python thread and has not
    imported rclpy, else "spawn" (a fork would copy DDS's threads mid-flight: the trainer node spawns; so does a
    process with a progress bar's or TensorBoard's writer thread, which ``train`` starts only after the worker).

    A spawned worker imports torch and packcool again, 2-3 s here while the trainer steps the critic itself
    (HJBPPO runs of 40,960-102,400 steps: 3-5 % faster forked). Native threads (BLAS pools) do not count:
    OpenBLAS stops its pool across a fork; Python 3.12+ still warns (DeprecationWarning) of a fork beside them.
    """
    if sys.platform.startswith("linux") and "rclpy" not in sys.modules and threading.active_count() == 1:
        return "fork"
    return "spawn"


def load_compiler_registries() -> None:
    """Load numba's CPU target registries now (what any process's first compiled call loads: ~0.4 s here, most of
    the first collection's 0.6-0.75 s) so that a forked worker inherits them: its warm-up update then takes
    ~0.1 s against 0.6 s and it is ready at update 2 instead of 8-10; the trainer pays the same load, only
    earlier."""
    from numba.core.registry import cpu_target

    cpu_target.target_context.refresh()


def usable_cpus() -> int:
    """CPUs this process may run on (the affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class CriticWorker:
    """A process that runs ``critic_epochs`` of an ``algorithm_class`` on a shared critic; ``start`` then ``result``.

    ``shared_state`` is the critic optimiser's parameters, moments and step count in shared memory; the
    worker builds its own ``algorithm_class(params, config, actor, critic, ...)`` around them.
    """

    def __init__(self, algorithm_class: type, params: PlantParameters, config: TrainConfig, actor: Actor | None,
                 critic: Critic, shared_state: tuple[torch.Tensor, ...]) -> None:
        self.start_method = start_method()
        if self.start_method == "fork":
            load_compiler_registries()
        context = torch.multiprocessing.get_context(self.start_method)
        self._connection, child = context.Pipe()
        self._process = context.Process(
            target=_serve, name="packcool-critic", daemon=True,
            args=(child, algorithm_class, params, config, actor, critic, shared_state,
                  self._connection if self.start_method == "fork" else None))
        # SIGINT (a terminal's Ctrl-C reaches the whole process group) is the parent's to handle: ignored while the
        # child is started, so that it starts with SIGINT ignored (an ignored signal survives fork and exec, and
        # Python keeps it so) and one during a spawned child's imports of 1-3 s is no traceback. Not in a ROS node:
        # rclpy's own SIGINT handler is not Python's and could not be put back (nor from another thread:
        # signal.signal needs the main one).
        ros = sys.modules.get("rclpy")
        shield = threading.current_thread() is threading.main_thread() and not (ros is not None and ros.ok())
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if shield else None
        try:
            self._process.start()
        finally:
            if shield:
                signal.signal(signal.SIGINT, previous)
        child.close()
        self._shared: RolloutSamples | None = None
        self._orders: torch.Tensor | None = None
        self._waiting = False
        self._ready = self._warming = False
        self.updates = 0            # critic updates the worker ran
        self._finalizer = weakref.finalize(self, _stop, self._connection, self._process)

    def ready(self, samples: RolloutSamples | None = None, orders: torch.Tensor | None = None,
              timeout: float = 0.0) -> bool:
        """Whether the worker is up and has run one update on a scratch critic (its compiled kernels loaded); the
        first call with ``samples`` and ``orders`` sends them for that. Until then the caller steps the critic
        itself. Waits up to ``timeout`` s for the answer; a RuntimeError if the worker ended or failed."""
        if not self._ready:
            try:
                if not self._warming and samples is not None:
                    copies = RolloutSamples(*(field.clone() if field is not None else None for field in samples))
                    self._connection.send(("warm", (copies, orders.clone())))
                    self._warming = True
                if self._warming and self._connection.poll(timeout):
                    status, payload = self._connection.recv()
                    if status != "ready":
                        raise RuntimeError(f"the critic process failed: {payload.strip().splitlines()[-1]}\n{payload}")
                    self._ready = True
            except (EOFError, OSError):
                raise self._ended() from None
        return self._ready

    def start(self, samples: RolloutSamples, orders: torch.Tensor, learning_rate: float) -> None:
        """Begin the critic's epochs over ``samples`` (fields the critic does not use set to None) in ``orders``."""
        new = self._shared is None or self._orders.shape != orders.shape or any(
            (mine is None) != (theirs is None) or (mine is not None and mine.shape != theirs.shape)
            for mine, theirs in zip(self._shared, samples))
        if new:   # first update, or another horizon shape: new shared tensors, sent once
            self._shared = RolloutSamples(*(field.clone().share_memory_() if field is not None else None
                                            for field in samples))
            self._orders = orders.clone().share_memory_()
        else:
            for mine, theirs in zip(self._shared, samples):
                if mine is not None:
                    mine.copy_(theirs)
            self._orders.copy_(orders)
        try:
            self._connection.send(((self._shared, self._orders) if new else None, learning_rate))
        except OSError:                                  # a broken pipe: the process is gone
            raise self._ended() from None
        self._waiting = True

    def result(self) -> dict[str, float]:
        """The critic's mean losses of the update begun by ``start`` (waits for it)."""
        if not self._waiting:
            raise RuntimeError("no critic update in progress")
        try:
            status, payload = receive(self._connection)
        except (EOFError, OSError):
            raise self._ended() from None
        finally:
            self._waiting = False
        self.updates += 1
        if status != "ok":
            raise RuntimeError(f"the critic process failed: {payload.strip().splitlines()[-1]}\n{payload}")
        return payload

    def close(self) -> None:
        self._finalizer()

    def _ended(self) -> RuntimeError:
        self._process.join(5.0)
        return RuntimeError(f"the critic process ended (exit code {self._process.exitcode}); "
                            f"--no-critic-process runs the critic in this process")


def receive(connection, spin_seconds: float = SPIN_SECONDS):
    """``connection.recv()``, polling without sleeping for up to ``spin_seconds`` first.

    Between updates each process waits for the other for about one collection (~0.1 s). A process that
    blocks there lets its virtual CPU halt, and the next update then ran up to 1.5x slower on this
    2-core machine (measured: an HJBPPO iteration 365-375 ms blocking, 261-327 ms polling, in the same
    minutes). Longer waits (validation, checkpoints, the end of the run) block as usual.
    """
    deadline = time.perf_counter() + spin_seconds
    while not connection.poll(0) and time.perf_counter() < deadline:
        pass
    return connection.recv()


def _stop(connection, process) -> None:
    """End the worker: a None message, then terminate if it has not exited within 0.1 s (its own interpreter
    shutdown took 0.6 s, a fixed cost at the end of every run; it has nothing left to write)."""
    try:
        connection.send(None)
    except (OSError, ValueError):
        pass
    process.join(0.1)
    if process.is_alive():
        process.terminate()
        process.join(5.0)
    connection.close()


def _serve(connection, algorithm_class: type, params: PlantParameters, config: TrainConfig, actor: Actor | None,
           critic: Critic, shared_state: tuple[torch.Tensor, ...], parent_end=None) -> None:
    """The worker's loop: an algorithm of the same class and configuration whose critic steps the shared tensors.
    ``parent_end``: a forked child's copy of the parent's end of the pipe, closed at once, so that the parent's
    death (even by SIGKILL) is an end of file here and the worker exits rather than waiting on its own copy."""
    if parent_end is not None:
        parent_end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C is the parent's to handle (it stops this process)
    config.apply_threads()
    algorithm = algorithm_class(params, config, actor, critic, torch.Generator())
    algorithm.critic_net.attach(shared_state[0])
    algorithm.optimizers["critic"].attach(*shared_state)
    samples = orders = None
    spin_seconds = SPIN_SECONDS
    while True:
        try:
            waited = time.perf_counter()
            message = receive(connection, spin_seconds)
            waited = time.perf_counter() - waited
        except (EOFError, OSError):           # the parent is gone
            return
        # a collection longer than the spin (over ROS: ~1 s) is waited out blocking: polling through it took a core
        # from the plants and the trainer, and the halted CPU's slower start matters little against such a wait
        spin_seconds = SPIN_SECONDS if waited < SPIN_SECONDS else 0.0
        if message is None:
            return
        if message[0] == "warm":              # one update on a scratch critic: the kernels load, nothing shared moves
            try:
                algorithm_class(params, config, actor, critic, torch.Generator()).critic_epochs(*message[1])
                connection.send(("ready", None))
            except Exception:
                connection.send(("error", traceback.format_exc()))
            continue
        shared, learning_rate = message
        if shared is not None:
            samples, orders = shared
        try:
            algorithm.optimizers["critic"].lr = learning_rate
            connection.send(("ok", algorithm.critic_epochs(samples, orders)))
        except Exception:                                           # reported to the parent, which raises
            connection.send(("error", traceback.format_exc()))
