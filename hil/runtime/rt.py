"""Real-time setup of a loop process: CPU pinning, SCHED_FIFO, timer slack, locked memory.

Everything here is best-effort. Lack of permission (not root, no CAP_SYS_NICE, a container or cgroup
without RT runtime, a machine with one CPU, a non-Linux OS) never raises: `configure` applies what it
can and returns an `RtReport` listing what was applied and one line per thing that was not, with the
fallback in use. Only programming errors (a priority outside 1..99, a negative CPU) raise ValueError.

Linux semantics to keep in mind:
  * `sched_setaffinity(0, ...)` and `sched_setscheduler(0, ...)` act on the *calling thread*; threads
    created afterwards inherit the settings. Call `configure` from the loop's thread, before starting
    helper threads that should not be real-time (or reset them to SCHED_OTHER).
  * RT throttling: `/proc/sys/kernel/sched_rt_runtime_us` (default 950000 per 1000000 us) caps the CPU
    time of all SCHED_FIFO/RR tasks; a FIFO thread that never sleeps is stopped for the remaining
    50 ms of every second (or, with throttling disabled, locks the CPU). A FIFO loop must therefore
    sleep most of each period and spin only the last few tens of microseconds before its deadline:
    `hil.runtime.clock.RealtimeTicker` caps its spin at half a period and refuses pure spinning under FIFO.
  * Timer slack (`PR_SET_TIMERSLACK`, default 50 us) delays the wake-ups of ordinary (SCHED_OTHER)
    sleeps; RT threads get zero slack from the kernel anyway, so setting it to 1 ns matters for the
    SCHED_OTHER fallback.

CPU plan (`cpu_plan`, `pick_cpus`): plant and firmware loops each get their own CPU when the
affinity mask allows it. With spare CPUs the lowest one (CPU 0: most IRQs, timers and housekeeping
land there) is left to the hub, the recorder and the rest of the system. With exactly as many CPUs
as loops (2 here: plant on 0, firmware on 1) there is no spare slot: run the hub and the recorder
*unpinned at SCHED_OTHER*. They then run in the time the FIFO loops sleep (most of each period), and a
FIFO loop preempts them as soon as its timer fires, so they cannot delay a loop by more than the
kernel's non-preemptible sections. Never give them a FIFO priority at or above the loops'. With one
CPU nothing is pinned and the loops must not spin at all (the ticker's method="auto" then only sleeps).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import resource
import sys
from dataclasses import dataclass, field

__all__ = [
    "RtReport",
    "CpuPlan",
    "configure",
    "cpu_plan",
    "pick_cpus",
    "rt_throttle",
    "is_realtime_thread",
    "hold_cpu_latency",
    "release_cpu_latency",
]

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
MCL_CURRENT = 1
MCL_FUTURE = 2

# recommended priorities: below the kernel's own per-CPU RT threads (watchdog/migration run at 99)
DEFAULT_LOOP_PRIORITY = 80


@dataclass
class RtReport:
    """What `configure` applied, and one line per setting it could not apply (with the fallback)."""

    cpu: int | None = None  # CPU the thread is pinned to, None if not pinned
    policy: str = "SCHED_OTHER"  # scheduling policy in effect after configure
    fifo_priority: int | None = None  # applied SCHED_FIFO priority
    timer_slack_ns: int | None = None  # timer slack read back after configure (None if unknown)
    memory_locked: bool = False
    cpu_latency_us: int | None = None  # PM QoS request held on /dev/cpu_dma_latency
    rt_runtime_us: int | None = None  # /proc/sys/kernel/sched_rt_runtime_us (-1 = throttling off)
    rt_period_us: int | None = None
    applied: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def realtime(self) -> bool:
        return self.policy in ("SCHED_FIFO", "SCHED_RR")

    @property
    def ok(self) -> bool:
        """Everything that was asked for was applied."""
        return not self.warnings

    def describe(self) -> str:
        parts = [
            f"policy={self.policy}" + (f"/{self.fifo_priority}" if self.fifo_priority is not None else ""),
            f"cpu={self.cpu if self.cpu is not None else 'any'}",
            f"timer_slack={self.timer_slack_ns}ns" if self.timer_slack_ns is not None else "timer_slack=?",
            f"mlock={'yes' if self.memory_locked else 'no'}",
        ]
        if self.cpu_latency_us is not None:
            parts.append(f"cpu_dma_latency={self.cpu_latency_us}us")
        if self.rt_runtime_us is not None:
            parts.append(f"rt_runtime={self.rt_runtime_us}/{self.rt_period_us}us")
        lines = ["rt: " + " ".join(parts)]
        lines += [f"rt warning: {w}" for w in self.warnings]
        return "\n".join(lines)


_libc_cache: list[ctypes.CDLL | None] = []


def _libc() -> ctypes.CDLL | None:
    if not _libc_cache:
        lib = None
        if sys.platform.startswith("linux"):
            for name in (ctypes.util.find_library("c"), "libc.so.6", None):
                try:
                    lib = ctypes.CDLL(name, use_errno=True)
                    lib.prctl  # noqa: B018 - probe the symbol
                    break
                except (OSError, AttributeError):
                    lib = None
        _libc_cache.append(lib)
    return _libc_cache[0]


def rt_throttle() -> tuple[int | None, int | None]:
    """(sched_rt_runtime_us, sched_rt_period_us), None where unreadable."""
    out = []
    for name in ("sched_rt_runtime_us", "sched_rt_period_us"):
        try:
            with open(f"/proc/sys/kernel/{name}") as f:
                out.append(int(f.read().strip()))
        except (OSError, ValueError):
            out.append(None)
    return out[0], out[1]


def _policy_name(p: int) -> str:
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE"):
        if getattr(os, name, None) == p:
            return name
    return f"policy {p}"


def is_realtime_thread() -> bool:
    """True if the calling thread runs under SCHED_FIFO or SCHED_RR."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):
        return False


def _err(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}" if not isinstance(e, OSError) else f"[Errno {e.errno}] {e.strerror}"


def configure(
    cpu: int | None,
    fifo_priority: int | None,
    timer_slack_ns: int | None = 1,
    lock_memory: bool = False,
    cpu_latency_us: int | None = None,
) -> RtReport:
    """Best-effort real-time setup of the calling thread (memory locking: the whole process).

    cpu: pin to this CPU (None: leave the affinity mask alone). fifo_priority: SCHED_FIFO priority 1..99
    (None: leave the policy alone). timer_slack_ns: PR_SET_TIMERSLACK (None: leave it; 0 means "reset to
    the default" to the kernel, so pass 1 for the smallest slack). lock_memory: mlockall(CURRENT|FUTURE)
    so that page faults cannot stall the loop (needs RLIMIT_MEMLOCK or CAP_IPC_LOCK). cpu_latency_us:
    hold a PM QoS request on /dev/cpu_dma_latency for the life of the process (0: idle CPUs poll instead
    of halting; in a VM a halted vCPU takes tens of us longer to wake - see tools/bench_loop.py; costs
    power / host CPU on every idle CPU of the machine, not only this one; needs root).
    Never raises for lack of permission; see RtReport.warnings.
    """
    if cpu is not None and cpu < 0:
        raise ValueError(f"cpu must be >= 0, got {cpu}")
    if fifo_priority is not None and not 1 <= fifo_priority <= 99:
        raise ValueError(f"fifo_priority must be in 1..99, got {fifo_priority}")
    if cpu_latency_us is not None and cpu_latency_us < 0:
        raise ValueError(f"cpu_latency_us must be >= 0, got {cpu_latency_us}")
    if timer_slack_ns is not None and timer_slack_ns < 0:
        raise ValueError(f"timer_slack_ns must be >= 0, got {timer_slack_ns}")

    rep = RtReport()
    rep.rt_runtime_us, rep.rt_period_us = rt_throttle()
    libc = _libc()

    # 1. affinity first: a FIFO thread should start spinning on its own CPU, not on a shared one
    if cpu is not None:
        if not hasattr(os, "sched_setaffinity"):
            rep.warnings.append(f"CPU pinning not supported on {sys.platform}: running unpinned")
        else:
            try:
                allowed = os.sched_getaffinity(0)
                if cpu not in allowed:
                    rep.warnings.append(
                        f"CPU {cpu} not available (allowed: {sorted(allowed)}): running unpinned"
                    )
                else:
                    os.sched_setaffinity(0, {cpu})
                    rep.cpu = cpu
                    rep.applied.append(f"pinned to CPU {cpu}")
            except OSError as e:
                rep.warnings.append(f"CPU pinning to {cpu} failed ({_err(e)}): running unpinned")
    elif hasattr(os, "sched_getaffinity"):
        try:
            allowed = os.sched_getaffinity(0)
            if len(allowed) == 1:
                rep.cpu = next(iter(allowed))
        except OSError:
            pass

    # 2. timer slack (before FIFO: RT threads get zero slack anyway; this matters for the fallback)
    if timer_slack_ns is not None:
        if libc is None:
            rep.warnings.append(f"timer slack not settable on {sys.platform} (no prctl): kernel default slack")
        else:
            r = libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0)
            if r != 0:
                en = ctypes.get_errno()
                rep.warnings.append(f"PR_SET_TIMERSLACK failed ([Errno {en}] {os.strerror(en)}): kernel default slack")
            else:
                rep.applied.append(f"timer slack {timer_slack_ns} ns")

    # 3. SCHED_FIFO
    if fifo_priority is not None:
        if not hasattr(os, "sched_setscheduler"):
            rep.warnings.append(
                f"SCHED_FIFO not supported on {sys.platform}: falling back to the default scheduler, "
                "sleep-only waits (no spinning)"
            )
        else:
            prio = fifo_priority
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                rep.applied.append(f"SCHED_FIFO priority {prio}")
            except PermissionError as e:
                # an unprivileged user may still have an RLIMIT_RTPRIO allowance (e.g. the audio group)
                soft = _rtprio_limit()
                retried = False
                if soft and soft < prio:
                    try:
                        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(soft))
                        rep.warnings.append(
                            f"SCHED_FIFO priority {prio} not permitted (RLIMIT_RTPRIO={soft}): using priority {soft}"
                        )
                        retried = True
                    except OSError:
                        pass
                if not retried:
                    rep.warnings.append(
                        f"SCHED_FIFO not permitted (needs root or CAP_SYS_NICE, or RLIMIT_RTPRIO; in a container "
                        f"also RT runtime for its cgroup): {_err(e)}; falling back to SCHED_OTHER with "
                        "sleep-only waits (no spinning): expect tens of us typical lateness and ms outliers"
                    )
            except OSError as e:
                rep.warnings.append(
                    f"SCHED_FIFO failed ({_err(e)}); falling back to SCHED_OTHER with sleep-only waits (no spinning)"
                )

    # 4. memory locking (process-wide)
    if lock_memory:
        if libc is None:
            rep.warnings.append(f"mlockall not available on {sys.platform}: memory not locked")
        else:
            r = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
            if r != 0:
                en = ctypes.get_errno()
                rep.warnings.append(
                    f"mlockall failed ([Errno {en}] {os.strerror(en)}; needs CAP_IPC_LOCK or a large enough "
                    "RLIMIT_MEMLOCK): memory not locked, page faults may stall the loop"
                )
            else:
                rep.memory_locked = True
                rep.applied.append("memory locked (mlockall CURRENT|FUTURE)")

    # 5. PM QoS: keep idle CPUs in shallow states (process-wide, released when the process exits)
    if cpu_latency_us is not None:
        try:
            hold_cpu_latency(cpu_latency_us)
            rep.cpu_latency_us = cpu_latency_us
            rep.applied.append(f"cpu_dma_latency {cpu_latency_us} us")
        except OSError as e:
            rep.warnings.append(
                f"cannot hold /dev/cpu_dma_latency ({_err(e)}; needs root): idle CPUs may sleep deeply, "
                "wake-ups take longer"
            )

    # read back what is actually in effect
    try:
        pol = os.sched_getscheduler(0)
        rep.policy = _policy_name(pol)
        if pol in (os.SCHED_FIFO, os.SCHED_RR):
            rep.fifo_priority = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        pass
    if libc is not None:
        r = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
        rep.timer_slack_ns = r if r >= 0 else None

    if rep.realtime:
        if rep.rt_runtime_us == -1:
            rep.warnings.append(
                "RT throttling is disabled (sched_rt_runtime_us=-1): a runaway FIFO loop would lock its CPU"
            )
        if (os.cpu_count() or 1) < 2:
            rep.warnings.append("only one CPU: a FIFO loop must not spin (use sleep-only waits)")
    return rep


_qos_fds: list[int] = []


def hold_cpu_latency(us: int) -> None:
    """Request CPU wake-up latency <= us (PM QoS, /dev/cpu_dma_latency) until the process exits.

    The request lives as long as the file stays open; a later call replaces the previous request.
    """
    import struct

    fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY | os.O_CLOEXEC)
    try:
        os.write(fd, struct.pack("i", int(us)))
    except OSError:
        os.close(fd)
        raise
    while _qos_fds:
        os.close(_qos_fds.pop())
    _qos_fds.append(fd)


def release_cpu_latency() -> None:
    while _qos_fds:
        os.close(_qos_fds.pop())


def _rtprio_limit() -> int:
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (AttributeError, OSError, ValueError):
        return 0
    if soft == resource.RLIM_INFINITY:
        return 99
    return int(soft)


@dataclass
class CpuPlan:
    """CPU assignment: `rt[i]` for loop process i (plant first, then firmware; None = do not pin),
    `housekeeping` for hub/recorder/other non-RT work (empty: no spare CPU, run them unpinned)."""

    rt: list[int | None]
    housekeeping: list[int]
    notes: list[str] = field(default_factory=list)

    def describe(self) -> str:
        rt = ", ".join("any" if c is None else str(c) for c in self.rt)
        hk = ", ".join(map(str, self.housekeeping)) or "unpinned (no spare CPU)"
        return "\n".join([f"cpus: loops on [{rt}], hub/recorder on {hk}"] + [f"cpus: {n}" for n in self.notes])


def _allowed_cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


def cpu_plan(n_processes: int, allowed: list[int] | None = None) -> CpuPlan:
    """Distinct CPUs for the n real-time loop processes where the affinity mask allows it.

    n+1 or more CPUs: the lowest allowed CPU is kept for housekeeping (IRQs, hub, recorder) and the loops
    get the next n. Exactly n: one loop per CPU, no housekeeping slot. 2..n-1: loops share CPUs
    round-robin. One CPU: nothing pinned, and the loops must not spin.
    """
    if n_processes < 1:
        raise ValueError(f"n_processes must be >= 1, got {n_processes}")
    cpus = sorted(allowed) if allowed is not None else _allowed_cpus()
    n = n_processes
    if len(cpus) <= 1:
        return CpuPlan(
            [None] * n,
            [],
            ["one CPU: not pinning; loops must sleep without spinning and stay within one CPU's capacity"],
        )
    if len(cpus) > n:
        return CpuPlan(cpus[1 : n + 1], [cpus[0]] + cpus[n + 1 :])
    if len(cpus) == n:
        return CpuPlan(
            list(cpus),
            [],
            [
                "no spare CPU: run the hub and the recorder unpinned at SCHED_OTHER; they use the time the "
                "FIFO loops sleep, so keep the loops' spin margin short"
            ],
        )
    return CpuPlan(
        [cpus[i % len(cpus)] for i in range(n)],
        [],
        [f"{n} loops on {len(cpus)} CPUs: loops share CPUs; spinning on a shared CPU delays its partner"],
    )


def pick_cpus(n_processes: int) -> list[int | None]:
    """CPU for each loop process (plant first, then firmware); None = do not pin. See `cpu_plan`."""
    return cpu_plan(n_processes).rt
