"""Shared pieces of the ROS shells: QoS profiles, parameters, diagnostics, the node runner and --help.

Only the nodes import this module; the numerical core never imports rclpy.
"""

from __future__ import annotations

import array
import ast
import ctypes
import dataclasses
import inspect
import math
import os
import re
import signal
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable, Sequence

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription

from packcool_ros.processes import PARENT_PID_ENV

# QoS, declared per topic, each with its reason. Every profile is its own object: changing one topic's
# QoS changes nothing else, and nothing compares profiles by identity.


def _reliable(depth: int | None, latched: bool = False) -> QoSProfile:
    """Reliable; KEEP_LAST depth, or KEEP_ALL for depth None; transient-local when latched."""
    history = HistoryPolicy.KEEP_ALL if depth is None else HistoryPolicy.KEEP_LAST
    return QoSProfile(history=history, depth=depth or 1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# state: lockstep control must not lose a state, nor the recorder when it falls behind on a loaded
# machine: reliable, 2000 messages (2 s at 1 kHz) of history. At depth 50 a starved recorder lost 30%
# of a run's states under full CPU load.
STATE_QOS = _reliable(2000)
# cooling_command, as its senders offer it: reliable for the same reasons as the state.
COMMAND_QOS = _reliable(2000)
# cooling_command, as the sim subscribes to it: 2000 messages, a bounded history. Under a flood from
# another process on the run's own command topic, keep all let the reader's history fill: FastDDS
# then refuses new samples, and the controller's command waited for a reliable repair (a run with
# two intruders at 6k/s each took 0.5 s a step, 9-84 fail-safe steps). Bounded, a sample is never
# refused; with drain() and the raw, cheap refusal of packcool_ros.wire the sim keeps the backlog far
# below the bound (a flood drops its own oldest commands first), and the plant's state re-send
# (retransmit_interval) covers a command pushed out. Measured limits: docs/system.md, Security.
COMMAND_SUBSCRIPTION_QOS = _reliable(2000)
# episode: summaries are rare and matter to late joiners (the recorder, the launcher, a CLI).
EPISODE_QOS = _reliable(100, latched=True)
# checkpoint: a controller started after the trainer's latest announcement still hot-loads it.
CHECKPOINT_QOS = _reliable(100, latched=True)
# training_stats: one per update, all of them wanted in the bag.
TRAINING_STATS_QOS = _reliable(2000)
# /clock: only the newest value matters (the rosbag2 / ros2 convention).
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
# /diagnostics: once a second per node; a few seconds of history is plenty.
DIAGNOSTICS_QOS = _reliable(10)
# state and cooling_command, as a live viewer (packcool-live) subscribes to them: best effort, so a viewer
# never exerts flow control on the plant; 1000 messages (2.5 s at 400 Hz) ride out a busy CPU.
VIEWER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
# What the recorder subscribes with, per topic: keep all on the step-rate topics (flow control, never a
# bounded history, decides what waits), the publishers' own profiles elsewhere.
RECORDING_QOS = {"state": _reliable(None), "cooling_command": _reliable(None), "training_stats": _reliable(None),
                 "episode": _reliable(100, latched=True), "checkpoint": _reliable(100, latched=True),
                 "/diagnostics": _reliable(10), "/clock": CLOCK_QOS}

# Parameters come from the YAML files and the command line at start-up; the nodes do not support
# changing them at run time, so the parameter and type-description services stay off. Each service
# is one more entity in every executor wait, and the lockstep loop waits twice per step.
NODE_OPTIONS = {"start_parameter_services": False,
                "parameter_overrides": [Parameter("start_type_description_service", value=False)]}


class NodeConfigError(ValueError):
    """A node parameter is invalid: the node prints one `error:` line and exits with code 2."""


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter as --help lists it."""

    name: str
    default: object
    description: str
    value_range: tuple[float, float] | None = None


def dataclass_specs(cls: type, prefix: str = "") -> list[ParameterSpec]:
    """One ParameterSpec per field of an options dataclass whose fields carry metadata 'help' and 'range'
    (PlantParameters, ControllerOptions): their ROS parameters are generated, not written out."""
    return [ParameterSpec(f"{prefix}{item.name}", item.default, item.metadata["help"], item.metadata["range"])
            for item in dataclasses.fields(cls)]


def declare_dataclass(node: Node, cls: type, prefix: str = "") -> dict[str, object]:
    """Declare the parameters of ``dataclass_specs(cls, prefix)``; returns their values by field name."""
    return {spec.name.removeprefix(prefix): declare(node, spec.name, spec.default, spec.description, spec.value_range)
            for spec in dataclass_specs(cls, prefix)}


def descriptor(description: str, value_range: tuple[float, float] | None, default: object) -> ParameterDescriptor:
    """A ParameterDescriptor with an enforced integer range; a float parameter is dynamically typed, so that a
    whole number (``kp:=1``, ``heat_capacity: 2`` in a YAML file) is taken as the float it means, and its range
    is checked by ``declare``."""
    result = ParameterDescriptor(description=description)
    if isinstance(default, float):
        result.dynamic_typing = True
    elif value_range is not None and isinstance(default, int) and not isinstance(default, bool):
        result.integer_range = [IntegerRange(from_value=int(value_range[0]), to_value=int(value_range[1]), step=1)]
    return result


def declare(node: Node, name: str, default: object, description: str,
            value_range: tuple[float, float] | None = None) -> object:
    """Declare one parameter (ranges enforced) and return its value; errors -> NodeConfigError."""
    try:
        value = node.declare_parameter(name, default, descriptor(description, value_range, default)).value
    except Exception as error:  # rclpy raises several exception types for bad overrides
        raise NodeConfigError(f"parameter {name}: {error}".splitlines()[0]) from None
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise NodeConfigError(f"parameter {name}: {value!r} is not a number")
        value = float(value)
        if value_range is not None and not value_range[0] <= value <= value_range[1]:
            raise NodeConfigError(f"parameter {name}: {value!r} is outside [{value_range[0]:g}, {value_range[1]:g}]")
    given = _command_line_overrides().get(name)
    if given is not None and not _same_value(value, given[1]):
        # rcl drops a -p value whose type differs from the same parameter's in a --params-file
        raise NodeConfigError(f"parameter {name}: {given[0]!r} is not a valid {type(default).__name__} value")
    return value


_COMMAND_LINE: list[str] = []


SCIENTIFIC = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _command_line_overrides() -> dict[str, tuple[str, object]]:
    """-p NAME:=VALUE items of the node's --ros-args: name -> (text, value as rcl parses it, YAML)."""
    overrides, in_ros_args = {}, False
    items = iter(_COMMAND_LINE)
    for item in items:
        if item == "--ros-args":
            in_ros_args = True
        elif item == "--":
            in_ros_args = False
        elif in_ros_args and item in ("-p", "--param"):
            name, _, text = next(items, "").partition(":=")
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError:
                value = text
            if isinstance(value, str) and SCIENTIFIC.fullmatch(text):
                value = float(text)        # YAML 1.1 reads 1e-4 as a string; rcl (and YAML 1.2) as a number
            overrides[name] = (text, value)
    return overrides


def _same_value(value: object, given: object) -> bool:
    """Whether the declared value is the one given on the command line (ints and floats compare as numbers)."""
    if isinstance(value, bool) or isinstance(given, bool):
        return value is given
    if isinstance(value, (int, float)) and isinstance(given, (int, float)):
        return float(value) == float(given)
    if isinstance(value, (list, tuple)) and isinstance(given, list):
        return len(value) == len(given) and all(_same_value(a, b) for a, b in zip(value, given))
    return value == given or isinstance(value, str)


def take(subscription: Subscription) -> tuple[object, dict] | None:
    """The next message queued on ``subscription`` and its info (``received_timestamp`` [ns] among it), or None."""
    with subscription.handle:
        return subscription.handle.take_message(subscription.msg_type, subscription.raw)


def drain(subscription: Subscription, handle: Callable[[object], None], limit: int = 1000) -> None:
    """Handle what else is queued on ``subscription`` now, up to ``limit`` messages.

    The executor takes one message per subscription per wait, and each wait costs more than
    refusing a bad command: under a flood, the controller's command would queue behind thousands.
    Called from the subscription's own callback, this takes the backlog at the cost of the take.
    """
    for _ in range(limit):
        taken = take(subscription)
        if taken is None:
            return
        handle(taken[0])


# The lockstep hot path: how long a node waits for the answer to what it just published outside the executor
# (AnswerWait), and how long it may stay there before the executor gets a turn (timers, services, other topics).
ANSWER_WAIT = 0.02
ANSWER_BUDGET = 0.02


class AnswerWait:
    """A wait on subscriptions outside the executor, for the lockstep hot path: a node that has just
    published a state (or a command) waits here for its answer and handles it at once.

    rclpy's executor builds a new wait set of every entity of the node (timers, services, QoS event
    handlers) for each wait, in Python: 0.14 ms of a 0.39 ms state -> command -> state round trip
    between two processes (4,050 round trips/s on a persistent wait set of the one subscription, 2,590
    through the executor, this 2-core machine). This is rclpy's own ``wait_for_message`` pattern, its
    wait set kept. ``run(handle)`` takes answers for at most ANSWER_BUDGET seconds, each within
    ANSWER_WAIT of the last, so the executor's timers (watchdog, diagnostics) are late by at most that.
    """

    def __init__(self, node: Node, *subscriptions: Subscription) -> None:
        self.subscriptions = subscriptions
        with node.context.handle:
            self.wait_set = rclpy_implementation.WaitSet(len(subscriptions), 0, 0, 0, 0, 0, node.context.handle)

    def wait(self, timeout: float) -> list[Subscription]:
        """Until a message is queued on one of the subscriptions (at once if one is), or ``timeout`` seconds; those
        with a message."""
        with ExitStack() as handles:
            self.wait_set.clear_entities()
            for subscription in self.subscriptions:
                handles.enter_context(subscription.handle)
                self.wait_set.add_subscription(subscription.handle)
            self.wait_set.wait(int(timeout * 1e9))
            ready = self.wait_set.get_ready_entities("subscription")
            return [subscription for subscription in self.subscriptions if subscription.handle.pointer in ready]

    def next(self, timeout: float) -> object | None:
        """The next message of the first subscription within ``timeout`` seconds, or None."""
        self.wait(timeout)
        taken = take(self.subscriptions[0])
        return None if taken is None else taken[0]

    def run(self, handle: Callable[[object], bool]) -> None:
        """Pass each message of the first subscription to ``handle`` until it returns False, none comes within
        ANSWER_WAIT, or ANSWER_BUDGET has passed."""
        deadline = time.monotonic() + ANSWER_BUDGET
        while (remaining := deadline - time.monotonic()) > 0:
            message = self.next(min(ANSWER_WAIT, remaining))
            if message is None or not handle(message):
                return


class SharedAnswerWait(AnswerWait):
    """One AnswerWait for several nodes of one process (a sim process running several plants): each node waits
    here on every node's subscription, so that the answers to all of them are handled as they come; a node's own
    AnswerWait would hold the others' until ANSWER_WAIT passed."""

    def __init__(self, node: Node, handlers: Sequence[tuple[Subscription, Callable[[object], None]]]) -> None:
        super().__init__(node, *(subscription for subscription, _ in handlers))
        self.handlers = {subscription.handle.pointer: handle for subscription, handle in handlers}

    def run(self, handle: Callable[[object], bool] | None = None) -> None:
        """Pass each message of every subscription to its own handler (``handle`` is not used), each wait within
        ANSWER_WAIT of the last, for at most ANSWER_BUDGET seconds."""
        deadline = time.monotonic() + ANSWER_BUDGET
        while (remaining := deadline - time.monotonic()) > 0:
            ready = self.wait(min(ANSWER_WAIT, remaining))
            if not ready:
                return
            for subscription in ready:
                drain(subscription, self.handlers[subscription.handle.pointer])


RELATIVE_NAMESPACE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")   # e.g. sim0, fleet/sim1


def relative_namespaces(name: str, spaces: list[str]) -> list[str]:
    """A parameter's list of namespaces relative to the node's ("" for its own), checked: one or more, each a
    relative name, none twice; else a NodeConfigError."""
    if not spaces:                  # an empty YAML list arrives as None
        raise NodeConfigError(f"parameter {name}: give one or more namespaces (\"\" for the node's own)")
    if not all(space == "" or RELATIVE_NAMESPACE.fullmatch(space) for space in spaces):
        raise NodeConfigError(f"parameter {name}: {spaces!r}: give relative names (sim0, fleet/sim1) or \"\"")
    if len(set(spaces)) != len(spaces):
        raise NodeConfigError(f"parameter {name}: {spaces!r} names one twice")
    return spaces


def node_names(text: str, namespace: str) -> list[str]:
    """Comma-separated node names, each made fully qualified in ``namespace`` (``recorder`` -> ``/pack/recorder``)."""
    prefix = namespace.rstrip("/")
    return [name if name.startswith("/") else f"{prefix}/{name}" for name in (n.strip() for n in text.split(",")) if name]


def heard_by(node: Node, publisher: Publisher, nodes: Sequence[str]) -> bool:
    """Whether each of ``nodes`` (fully qualified names) subscribes to ``publisher``'s topic and our writer has
    matched every compatible subscription the graph shows there. A matched count alone is fooled by another
    process's readers: two intruders subscribed to the state topic once let the sim start before the
    recorder's reader had matched, and the bag missed an episode's first 116 states."""
    infos = node.get_subscriptions_info_by_topic(publisher.topic_name)
    present = {f"{info.node_namespace.rstrip('/')}/{info.node_name}" for info in infos}
    offered = publisher.qos_profile
    compatible = [info for info in infos
                  if not (info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          and offered.durability == DurabilityPolicy.VOLATILE)
                  and not (info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           and offered.reliability == ReliabilityPolicy.BEST_EFFORT)]
    return set(nodes) <= present and publisher.get_subscription_count() >= max(len(nodes), len(compatible))


def float_array(values: np.ndarray) -> array.array:
    """numpy float64 -> array('d') in one copy (what rosidl float64[] fields hold)."""
    result = array.array("d")
    result.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return result


def all_finite(*arrays: np.ndarray) -> bool:
    """Whether no element of ``arrays`` is NaN or inf: a finite sum has no such term (the cheap test, a state per
    step); a sum that overflowed from finite terms falls back to the element-wise test."""
    with np.errstate(over="ignore", invalid="ignore"):        # inf - inf, an overflow: the answer, not a warning
        total = sum(float(a.sum()) for a in arrays)
    return math.isfinite(total) or all(bool(np.all(np.isfinite(a))) for a in arrays)


def diagnostic_array(node: Node, name: str, level: int, message: str, values: dict[str, object]) -> DiagnosticArray:
    """One DiagnosticStatus named ``name`` with key/value pairs, stamped now."""
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id=node.get_fully_qualified_name(),
                              values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
    result = DiagnosticArray(status=[status])
    result.header.stamp = node.get_clock().now().to_msg()
    return result


DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTIC_ERROR = 0, 1, 2




def wants_help(argv: list[str]) -> bool:
    """-h or --help among the node's own arguments (before --ros-args)."""
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    return "-h" in own or "--help" in own


def node_help(module: ModuleType) -> str:
    """Usage (the module docstring) and the parameters the module declares, read from its source."""
    rows: list[tuple[int, ParameterSpec]] = []
    listed_modules: set[str] = set()     # a helper module's HELP_PARAMETERS once, however many of its names are called
    for call in ast.walk(ast.parse(inspect.getsource(module))):
        if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
            continue
        if call.func.id == "declare" and len(call.args) >= 4:
            if not (isinstance(call.args[1], ast.Constant) and isinstance(call.args[1].value, str)):
                continue                 # a name computed at run time: its module lists it in HELP_PARAMETERS
            values = [_value(argument, module) for argument in call.args[1:5]]
            rows.append((call.lineno, ParameterSpec(*values[:3], values[3] if len(values) > 3 else None)))
        else:
            helper_module = getattr(getattr(module, call.func.id, None), "__module__", "")
            specs = getattr(sys.modules.get(helper_module, None), "HELP_PARAMETERS", None)
            if callable(specs) and helper_module not in listed_modules:
                listed_modules.add(helper_module)
                rows.extend((call.lineno, spec) for spec in specs())
    lines = [(module.__doc__ or "").strip(), "",
             "Parameters (--ros-args -p NAME:=VALUE or --params-file FILE; defaults shown):"]
    for _, spec in sorted(rows, key=lambda row: row[0]):
        value_range = f" [{spec.value_range[0]}, {spec.value_range[1]}]" if spec.value_range else ""
        lines.append(f"  {spec.name} = {spec.default!r}: {spec.description}{value_range}")
    return "\n".join(lines)


class _Source(str):
    """An argument that is computed at start-up: --help shows its source text."""

    def __repr__(self) -> str:
        return str(self)


def _value(node: ast.expr, module: ModuleType) -> object:
    """A declare() argument's value: a literal, or an expression of the module's globals, else its source."""
    try:
        return eval(compile(ast.Expression(node), "<declare>", "eval"), dict(vars(module)))
    except Exception:  # an expression of the node's own state (self.params.dt): shown as written
        return _Source(ast.unparse(node))


PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Started by a packcool launcher: receive SIGTERM (a clean shutdown) when it dies, even by SIGKILL."""
    parent = os.environ.get(PARENT_PID_ENV)
    if not parent:
        return
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(parent):          # it died before the signal was armed
        raise SystemExit(1)


def prepare_node(module: ModuleType, argv: list[str]) -> int | None:
    """--help, the parent-death signal, rclpy.init; an exit code where the node must not start."""
    if wants_help(argv):
        print(node_help(module))
        return 0
    die_with_parent()
    _COMMAND_LINE[:] = argv
    problem = _own_argument_problem(argv) or _parameter_file_problem(argv)
    if problem:                      # rcl would log its own error line first, then raise
        print(f"error: {problem}", file=sys.stderr, flush=True)
        return 2
    for signum in (signal.SIGINT, signal.SIGTERM):   # before rclpy.init: rclpy's handlers chain to these
        signal.signal(signum, _stop_requested)
    sys.unraisablehook = quiet_stop_unraisable
    try:
        rclpy.init(args=argv)
    except Exception as error:       # RCLError: a malformed --params-file or remapping
        print(f"error: {str(error).splitlines()[0]}", file=sys.stderr, flush=True)
        return 2
    return None


_STOP_SIGNALS: list[int] = []
_CLOSING: list[bool] = []


def _stop_requested(signum: int, _frame) -> None:
    """SIGINT or SIGTERM: note it; SIGINT then stops the spin as Python's own handler does (KeyboardInterrupt),
    SIGTERM by rclpy's shutdown of the context, as before. Never raised once the node is closing: the
    recorder's finalising of the bag must not be cut (rclpy's shutdown and this handler race).

    The interrupt can land inside rclpy's conversion of a message, which then raises a RuntimeError
    ("Unable to convert call argument") in place of the KeyboardInterrupt: run_node knows from the note
    that this was a stop, not a fault (it killed a realtime sim in 1 of 5 SIGINTs, and one under a flood).
    """
    _STOP_SIGNALS.append(signum)
    if signum == signal.SIGINT and not _CLOSING:
        raise KeyboardInterrupt


def quiet_stop_unraisable(unraisable) -> None:
    """sys.unraisablehook of a node: after a stop signal, an error in an rclpy object's finaliser is the stop's (the
    interrupt landed inside rclpy's construction of the object, e.g. an executor Task without its ``_exception``,
    whose ``__del__`` then fails: seen once in a test's controller log, exit 0); it is dropped. Anything else, or
    before a stop, goes to Python's own hook."""
    owner = getattr(unraisable.object, "__module__", "") or ""
    if stopped_by_signal() and owner.split(".")[0] == "rclpy":
        return
    sys.__unraisablehook__(unraisable)


def begin_closing() -> None:
    """From here on a stop signal is only noted: the node is shutting down already."""
    _CLOSING.append(True)


def stopped_by_signal() -> bool:
    """SIGINT or SIGTERM has arrived (or rclpy's context is down): an exception now is the stop's, not a fault."""
    return bool(_STOP_SIGNALS) or not rclpy.ok()


def _own_argument_problem(argv: list[str]) -> str | None:
    """The nodes take no arguments of their own but -h/--help (parameters go after --ros-args)."""
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    return f"unknown argument {own[0]!r}: parameters go after --ros-args (-p NAME:=VALUE); see --help" if own else None


def check_command_line_parameters(node: Node) -> None:
    """A -p NAME:=VALUE the node does not declare (a typo) is refused, not silently ignored."""
    unknown = sorted(name for name in _command_line_overrides() if not node.has_parameter(name))
    if unknown:
        raise NodeConfigError(f"unknown parameter(s) {', '.join(unknown)} for {node.get_name()}; see --help")


def _parameter_file_problem(argv: list[str]) -> str | None:
    """Why one of the --params-file files cannot be read as a ROS parameter file, if it cannot."""
    for option, path in zip(argv, argv[1:]):
        if option != "--params-file":
            continue
        try:
            document = yaml.safe_load(Path(path).read_text())
        except OSError as error:
            return f"parameter file {path}: {error.strerror}"
        except yaml.YAMLError as error:
            mark = getattr(error, "problem_mark", None)
            return f"parameter file {path}: not valid YAML" + (f" (line {mark.line + 1})" if mark else "")
        if not isinstance(document, dict) or not all(isinstance(block, dict) and "ros__parameters" in block
                                                     for block in document.values()):
            return f"parameter file {path}: expected NODE_NAME: ros__parameters: NAME: VALUE"
    return None


def warn_root_namespace(node: Node) -> None:
    """A node started without a namespace sits on /state, /cooling_command: say so once."""
    if node.get_namespace() == "/":
        node.get_logger().warn("no namespace given: topics are /state, /cooling_command, /episode; run_system.py "
                               "uses /pack (add --ros-args -r __ns:=/pack)")


def run_node(factory: Callable[[], Node | list[Node]], args: Iterable[str] | None = None) -> int:
    """--help or: init, build the node (or the nodes of one process), spin until SIGINT/SIGTERM, shut down
    cleanly. Exit 2 on a configuration error."""
    argv = list(args) if args is not None else sys.argv
    code = prepare_node(sys.modules[factory.__module__], argv)
    if code is not None:
        return code
    nodes: list[Node] = []
    try:
        built = factory()
        nodes = built if isinstance(built, list) else [built]
        executor = SingleThreadedExecutor()
        for node in nodes:
            check_command_line_parameters(node)
            warn_root_namespace(node)
            executor.add_node(node)
        executor.spin()
    except NodeConfigError as error:
        print(f"error: {error}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if not stopped_by_signal():
            raise       # a fault; after a stop signal it is the interrupted conversion (see _stop_requested)
    finally:
        begin_closing()
        for node in nodes:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code or 0
