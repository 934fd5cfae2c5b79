"""The loop nodes' scheduler slice: a short EEVDF time slice, so that a woken node answers at once.

On Linux's EEVDF scheduler (6.12 and later) a task woken with a shorter slice than the running one's preempts
it when it is eligible. A lockstep sim, controller or trainer otherwise waits out the slice (1.4 ms here) of
whatever busy process holds its core: traced, the recorder's write bursts made the lockstep p99's tail
(docs/findings.md, "The ROS loop: the recorder's bursts"). CPU shares are unchanged and no privilege is needed.
"""

from __future__ import annotations

import ctypes
import os
import sys
import threading
from pathlib import Path

from rclpy.node import Node

from packcool_ros.ros_common import ParameterSpec, declare

SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}     # the syscall's number (glibc has no wrapper)
SLICE_BOUNDS_NS = (100_000, 100_000_000)             # what the kernel clamps a requested slice to
SCHEDULER_SLICE = ParameterSpec(
    "scheduler_slice", 0.0001, "seconds the kernel lets another busy task on this core run before this node's "
    "threads may (EEVDF, Linux 6.12+; clamped to 0.1-100 ms): short, so that the loop answers a message at once "
    "(session 32, lockstep beside a recorder: p99 1.84-2.19 -> 1.18-1.56 ms); 0: the kernel's default", (0.0, 0.1))


class _SchedAttr(ctypes.Structure):
    """struct sched_attr, its first version (SCHED_ATTR_SIZE_VER0, 48 bytes)."""
    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32), ("sched_flags", ctypes.c_uint64),
                ("sched_nice", ctypes.c_int32), ("sched_priority", ctypes.c_uint32), ("sched_runtime", ctypes.c_uint64),
                ("sched_deadline", ctypes.c_uint64), ("sched_period", ctypes.c_uint64)]


def request_scheduler_slice(seconds: float) -> tuple[bool, str]:
    """Ask for a time slice of ``seconds`` (0: the kernel's default) on every thread of this process that runs
    a normal or batch policy (threads started later inherit it; nice values are kept). Returns whether the
    kernel is known to have taken it (it reports the slice, or says nothing either way) and, in a few words,
    what happened, for the node's log; never raises."""
    number = SCHED_SETATTR.get(os.uname().machine) if sys.platform.startswith("linux") else None
    if number is None:
        return False, f"not supported on {sys.platform} {os.uname().machine}"
    libc = ctypes.CDLL(None, use_errno=True)
    changed, skipped, problems = 0, 0, set()
    for entry in os.scandir("/proc/self/task"):
        tid = int(entry.name)
        try:
            policy = os.sched_getscheduler(tid)
            if policy not in (os.SCHED_OTHER, os.SCHED_BATCH):
                skipped += 1                              # real-time or idle: chosen by someone on purpose
                continue
            attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=policy,
                              sched_nice=os.getpriority(os.PRIO_PROCESS, tid), sched_runtime=int(seconds * 1e9))
        except OSError:                                   # the thread ended meanwhile
            continue
        if libc.syscall(number, tid, ctypes.byref(attr), 0) == 0:
            changed += 1
        else:
            problems.add(os.strerror(ctypes.get_errno()))
    text = f"{seconds * 1e3:g} ms scheduler slice requested on {changed} threads" + (
        f" ({skipped} of another policy left alone)" if skipped else "")
    if problems:
        return False, text + f"; refused on others: {'; '.join(sorted(problems))}"
    reported = _reported_slice()
    if reported is None:
        return True, text + " (the kernel does not report slices)"
    if seconds and reported != min(max(int(seconds * 1e9), SLICE_BOUNDS_NS[0]), SLICE_BOUNDS_NS[1]):
        return False, text + f", but the kernel reports {reported / 1e3:.0f} us: it does not take custom slices"
    return True, text + f", the kernel reports {reported / 1e3:.0f} us"


def _reported_slice() -> int | None:
    """The calling thread's slice in ns from /proc (kernels with scheduler debugging), if it says."""
    try:
        for line in Path(f"/proc/self/task/{threading.get_native_id()}/sched").read_text().splitlines():
            if line.startswith("se.slice"):
                return int(line.split(":")[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def scheduler_slice_specs() -> list[ParameterSpec]:
    """scheduler_slice as --help lists it."""
    return [SCHEDULER_SLICE]


# node_help() lists these wherever a node module calls declare_scheduler_slice.
HELP_PARAMETERS = scheduler_slice_specs


def declare_scheduler_slice(node: Node) -> None:
    """The loop nodes' (sim, controller, trainer) ``scheduler_slice``, applied to the node's threads at once; a
    warning where the kernel did not take it."""
    seconds = declare(node, SCHEDULER_SLICE.name, SCHEDULER_SLICE.default, SCHEDULER_SLICE.description,
                      SCHEDULER_SLICE.value_range)
    if seconds:
        taken, outcome = request_scheduler_slice(seconds)
        (node.get_logger().debug if taken else node.get_logger().warn)(f"scheduler_slice: {outcome}")
