"""Clocks and the periodic scheduler shared by the lockstep and the real-time runtimes.

All times are integer nanoseconds on CLOCK_MONOTONIC (real time) or on a virtual time line
(lockstep). A runtime is written once against two small interfaces:

  Clock            now_ns() -> int; advance_to(t_ns) -> int (the instant actually reached)
  PeriodicTicker   next() / wait(k) -> (k, deadline_ns, woke_ns); last_skipped; overruns

`VirtualClock.advance_to` jumps (and refuses to go backwards); `MonotonicClock.advance_to` sleeps until
shortly before t (clock_nanosleep TIMER_ABSTIME, or an absolute timerfd) and spins the rest.
`RealtimeTicker` = a PeriodicTicker on a MonotonicClock; `VirtualTicker` = one on a VirtualClock.

Deadlines are absolute, start_ns + k * period_ns, computed from k (never accumulated), so they do not
drift. Overruns: when the loop asks for a tick whose deadline has already passed, the ticker skips
to the first deadline not yet passed and counts the skipped ticks (`last_skipped`, `overruns`);
missed cycles are never replayed and no deadline is returned twice. The same rule holds on a
virtual clock, so an overrun modelled in lockstep behaves like a real one.

Extension points (identity today):
  * DeadlinePolicy: `policy(k, nominal_ns) -> actual_ns` maps the nominal sample instant of tick k to
    the instant the loop actually wakes at. Sampling jitter plugs in here (nominal + jitter_k); the
    actual instants must be strictly increasing in k (checked).
  * Computation-delay models: the runtime releases a cycle's output at
    `ticker.clock.advance_to(deadline_ns + delay_k)`: the same call sleeps in real time and jumps in
    lockstep.
  * Fault injection (stalls): advancing the clock inside a cycle (`clock.advance_to(now + stall)`)
    makes the next wait() skip and count exactly the ticks the stall covered, in both runtimes.

Real-time waiting (numbers: tools/bench_loop.py, DEFAULT_SPIN_NS below): a SCHED_FIFO thread pinned
to its own CPU that sleeps until `spin_ns` before the deadline and busy-waits the rest wakes a few
tens of ns after its deadline in the median (sleeping alone: ~30-65 us). Without FIFO, spinning
collapses under load (the spinner is preempted for whole scheduler ticks), so method="auto" spins only
under SCHED_FIFO/RR on a machine with >= 2 CPUs. The spin is capped at half a period, so the thread
sleeps at least half of every period: far from the RT throttling limit (sched_rt_runtime_us = 950000
per 1 s) that stops a FIFO thread which never sleeps. Stalls of the VM itself (ms, rarely 100+ ms)
are beyond any margin: they show up as overruns.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import operator
import os
import sys
import time
from array import array
from typing import Protocol, runtime_checkable

__all__ = [
    "Clock",
    "DeadlinePolicy",
    "LoopStats",
    "MonotonicClock",
    "PeriodicTicker",
    "RealtimeTicker",
    "VirtualClock",
    "VirtualTicker",
    "monotonic_ns",
    "available_methods",
    "DEFAULT_SPIN_NS",
]

CLOCK_MONOTONIC = time.CLOCK_MONOTONIC
_clock_gettime_ns = time.clock_gettime_ns

# Spin margin before each deadline under SCHED_FIFO, from tools/bench_loop.py on the 2-vCPU dev VMs
# (0.5 ms period, 20k cycles, FIFO 80 pinned, six runs per setting, other users' load present):
# a FIFO clock_nanosleep overshoots its deadline by ~20-65 us at p50 and 80-200 us at p95 (a halted
# vCPU wakes slowly). Lateness p99 over the six runs: margin 100 us 4-145 us (median 60), 150 us
# 3-360 us (median ~40), 250 us 5-64 us (median 25); p50 0.04 us for all three. CPU cost of the spin
# = margin / period: 20 / 30 / 50 % at 0.5 ms. 150 us is the knee; ms stalls of the VM itself are
# beyond any margin (~0.1-0.5 % of cycles > 250 us late in every setting).
DEFAULT_SPIN_NS = 150_000

METHODS = ("auto", "sleep", "timerfd", "spin")


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in integer ns (never steps; unlike the CLOCK_REALTIME stamps of CAN drivers)."""
    return _clock_gettime_ns(CLOCK_MONOTONIC)


@runtime_checkable
class Clock(Protocol):
    def now_ns(self) -> int: ...

    def advance_to(self, t_ns: int) -> int:
        """Return once the clock reads >= t_ns; return the reading then."""
        ...


class DeadlinePolicy(Protocol):
    """Maps tick k with nominal instant `nominal_ns` to the instant the loop actually wakes at.

    Must be strictly increasing in k. None (the default everywhere) is the identity.
    """

    def __call__(self, k: int, nominal_ns: int) -> int: ...


class VirtualClock:
    """Lockstep time line: advance_to jumps; going backwards is an error."""

    __slots__ = ("_now",)

    def __init__(self, start_ns: int = 0) -> None:
        self._now = operator.index(start_ns)

    def now_ns(self) -> int:
        return self._now

    def advance_to(self, t_ns: int) -> int:
        t = operator.index(t_ns)
        if t < self._now:
            raise ValueError(f"virtual clock cannot go backwards: now {self._now} ns, asked {t} ns")
        self._now = t
        return t

    def advance_by(self, dt_ns: int) -> int:
        return self.advance_to(self._now + operator.index(dt_ns))

    def __repr__(self) -> str:
        return f"VirtualClock(now_ns={self._now})"


# --- real-time sleeping ----------------------------------------------------------------------------


class _timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _timespec), ("it_value", _timespec)]


TIMER_ABSTIME = 1
TFD_TIMER_ABSTIME = 1
TFD_CLOEXEC = 0o2000000

_libc_cache: list[ctypes.CDLL | None] = []


def _libc() -> ctypes.CDLL | None:
    if not _libc_cache:
        lib = None
        if sys.platform.startswith("linux"):
            try:
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            except OSError:
                lib = None
        _libc_cache.append(lib)
    return _libc_cache[0]


def _has(name: str) -> bool:
    lib = _libc()
    return lib is not None and hasattr(lib, name)


def available_methods() -> list[str]:
    """Wait methods usable here (besides "auto")."""
    out = ["sleep"]
    if _has("timerfd_create") and _has("timerfd_settime"):
        out.append("timerfd")
    out.append("spin")
    return out


def _is_realtime_thread() -> bool:
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):
        return False


class MonotonicClock:
    """CLOCK_MONOTONIC with an absolute sleep-then-spin `advance_to`.

    method: "sleep"   clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) via ctypes (time.sleep of the
                      remaining time where that is unavailable), until t - spin_ns, then spin;
            "timerfd" an absolute one-shot timerfd, until t - spin_ns, then spin;
            "spin"    busy-wait only (benchmarks; refused under SCHED_FIFO/RR: it would never sleep
                      and run into RT throttling);
            "auto"    "sleep", spinning spin_ns only if the calling thread is SCHED_FIFO/RR and the
                      machine has >= 2 CPUs (else spin_ns = 0). Construct after `hil.runtime.rt.configure`.
    """

    def __init__(self, spin_ns: int = DEFAULT_SPIN_NS, method: str = "auto") -> None:
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        spin_ns = operator.index(spin_ns)
        if spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {spin_ns}")
        self.requested_method = method
        if method == "auto":
            method = "sleep"
            if not (_is_realtime_thread() and (os.cpu_count() or 1) >= 2):
                spin_ns = 0
        if method == "spin" and _is_realtime_thread():
            raise ValueError(
                'method="spin" never sleeps: under SCHED_FIFO/RR it hits RT throttling '
                "(sched_rt_runtime_us) and starves the CPU; use sleep or timerfd with a spin margin"
            )
        self.method = method
        self.spin_ns = spin_ns
        self._fd = -1
        self._sleep = self._make_sleeper(method)

    # each sleeper: return at (or after) absolute time t; never wakes early except by signals (callers loop)
    def _make_sleeper(self, method: str):
        lib = _libc()
        if method == "spin":
            return None
        if method == "timerfd":
            if not (_has("timerfd_create") and _has("timerfd_settime")):
                raise ValueError("timerfd is not available on this system")
            lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
            lib.timerfd_create.restype = ctypes.c_int
            fd = lib.timerfd_create(CLOCK_MONOTONIC, TFD_CLOEXEC)
            if fd < 0:
                en = ctypes.get_errno()
                raise OSError(en, f"timerfd_create: {os.strerror(en)}")
            self._fd = fd
            its = _itimerspec()
            ref = ctypes.byref(its)
            settime = lib.timerfd_settime
            settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_itimerspec), ctypes.c_void_p]
            settime.restype = ctypes.c_int
            read = os.read
            value = its.it_value

            def sleep_timerfd(t: int) -> None:
                value.tv_sec, value.tv_nsec = divmod(t, 1_000_000_000)
                if settime(fd, TFD_TIMER_ABSTIME, ref, None) != 0:
                    en = ctypes.get_errno()
                    raise OSError(en, f"timerfd_settime: {os.strerror(en)}")
                read(fd, 8)

            return sleep_timerfd
        if _has("clock_nanosleep"):
            ts = _timespec()
            ref = ctypes.byref(ts)
            nanosleep = lib.clock_nanosleep
            nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_timespec), ctypes.c_void_p]
            nanosleep.restype = ctypes.c_int
            eintr = errno.EINTR

            def sleep_abs(t: int) -> None:
                ts.tv_sec, ts.tv_nsec = divmod(t, 1_000_000_000)
                while nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ref, None) == eintr:
                    pass

            return sleep_abs
        self.method = "sleep(time.sleep)"
        sleep = time.sleep

        def sleep_rel(t: int) -> None:
            dt = t - _clock_gettime_ns(CLOCK_MONOTONIC)
            if dt > 0:
                sleep(dt * 1e-9)

        return sleep_rel

    def now_ns(self) -> int:
        return _clock_gettime_ns(CLOCK_MONOTONIC)

    def advance_to(self, t_ns: int) -> int:
        """Sleep until t_ns - spin_ns, busy-wait to t_ns; return the wake-up reading (>= t_ns)."""
        gettime = _clock_gettime_ns
        now = gettime(CLOCK_MONOTONIC)
        if now >= t_ns:
            return now
        sleep = self._sleep
        if sleep is not None:
            wake = t_ns - self.spin_ns
            while now < wake:  # loop: a signal may end a sleep early
                sleep(wake)
                now = gettime(CLOCK_MONOTONIC)
        while now < t_ns:  # bounded: at most spin_ns (+ one early wake-up) before a fixed deadline
            now = gettime(CLOCK_MONOTONIC)
        return now

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __repr__(self) -> str:
        return f"MonotonicClock(method={self.method!r}, spin_ns={self.spin_ns})"


# --- the scheduler ---------------------------------------------------------------------------------


class PeriodicTicker:
    """Absolute periodic deadlines start_ns + k * period_ns on any Clock, with skip-on-overrun.

    next() waits for the tick after the last one returned; wait(k) for tick k (> last returned). Either
    returns (k, deadline_ns, woke_ns): deadline_ns is the (policy-mapped) instant of tick k, woke_ns the
    clock reading on return (== deadline_ns on a virtual clock). If deadline(k) has already passed when
    asked, the ticker returns the first tick whose deadline has not passed, and `last_skipped` says how
    many ticks it skipped (0 normally); `overruns` is the running total.
    """

    __slots__ = ("clock", "period_ns", "start_ns", "policy", "k", "last_skipped", "overruns", "_last_deadline")

    def __init__(self, clock: Clock, period_ns: int, start_ns: int, policy: DeadlinePolicy | None = None) -> None:
        period_ns = operator.index(period_ns)
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.clock = clock
        self.period_ns = period_ns
        self.start_ns = operator.index(start_ns)
        self.policy = policy
        self.k = -1  # last tick returned
        self.last_skipped = 0
        self.overruns = 0
        self._last_deadline: int | None = None

    def nominal(self, k: int) -> int:
        return self.start_ns + k * self.period_ns

    def deadline(self, k: int) -> int:
        """Instant of tick k (nominal, mapped by the policy)."""
        d = self.start_ns + k * self.period_ns
        return d if self.policy is None else self.policy(k, d)

    def _first_not_passed(self, k: int, now: int) -> int:
        """Smallest k' >= k with deadline(k') >= now (deadline(k) < now known)."""
        start, period = self.start_ns, self.period_ns
        k2 = max(k, -(-(now - start) // period))  # nominal ceil
        pol = self.policy
        if pol is not None:
            while k2 > k and pol(k2 - 1, start + (k2 - 1) * period) >= now:
                k2 -= 1
            while pol(k2, start + k2 * period) < now:
                k2 += 1
        return k2

    def _check_increasing(self, k: int, d: int) -> None:
        if self._last_deadline is not None and d <= self._last_deadline:
            raise RuntimeError(
                f"deadline policy not strictly increasing: tick {k} at {d} ns <= previous {self._last_deadline} ns"
            )

    def wait(self, k: int) -> tuple[int, int, int]:
        if k <= self.k:
            raise ValueError(f"tick {k} not after the last returned tick {self.k}")
        d = self.start_ns + k * self.period_ns
        pol = self.policy
        if pol is not None:
            d = pol(k, d)
            self._check_increasing(k, d)
        now = self.clock.now_ns()
        skipped = 0
        if now > d:
            k2 = self._first_not_passed(k, now)
            skipped = k2 - k
            k = k2
            d = self.start_ns + k * self.period_ns
            if pol is not None:
                d = pol(k, d)
                self._check_increasing(k, d)
        self._last_deadline = d
        self.k = k
        self.last_skipped = skipped
        self.overruns += skipped
        return k, d, self.clock.advance_to(d)

    def next(self) -> tuple[int, int, int]:
        return self.wait(self.k + 1)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(period_ns={self.period_ns}, start_ns={self.start_ns}, "
            f"k={self.k}, overruns={self.overruns}, clock={self.clock!r})"
        )


class RealtimeTicker(PeriodicTicker):
    """PeriodicTicker on CLOCK_MONOTONIC: sleeps until deadline - spin_ns, spins to the deadline.

    spin_ns is capped at period_ns // 2 so the thread always sleeps at least half of each period
    (RT throttling); method: see MonotonicClock. Use as a context manager (or close()) to release
    the timerfd.
    """

    __slots__ = ()

    def __init__(
        self,
        period_ns: int,
        start_ns: int,
        spin_ns: int = DEFAULT_SPIN_NS,
        method: str = "auto",
        policy: DeadlinePolicy | None = None,
    ) -> None:
        period_ns = operator.index(period_ns)
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        clock = MonotonicClock(min(operator.index(spin_ns), period_ns // 2), method)
        super().__init__(clock, period_ns, start_ns, policy)

    @property
    def method(self) -> str:
        return self.clock.method

    @property
    def spin_ns(self) -> int:
        return self.clock.spin_ns

    def close(self) -> None:
        self.clock.close()

    def __enter__(self) -> RealtimeTicker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VirtualTicker(PeriodicTicker):
    """PeriodicTicker on a VirtualClock (lockstep): waiting is bookkeeping, woke_ns == deadline_ns."""

    __slots__ = ()

    def __init__(
        self,
        period_ns: int,
        start_ns: int = 0,
        clock: VirtualClock | None = None,
        policy: DeadlinePolicy | None = None,
    ) -> None:
        super().__init__(clock if clock is not None else VirtualClock(start_ns), period_ns, start_ns, policy)

    def next(self) -> tuple[int, int, int]:
        """wait(k + 1), with its common case written out (`hil simulate` takes one tick per lower-loop period):
        no policy and the deadline not passed; anything else takes the general path."""
        k = self.k + 1
        d = self.start_ns + k * self.period_ns
        clock = self.clock
        if self.policy is not None or clock._now > d:
            return self.wait(k)
        self._last_deadline = d
        self.k = k
        self.last_skipped = 0
        clock._now = d
        return k, d, d


# --- statistics ------------------------------------------------------------------------------------


class LoopStats:
    """Per-loop timing record: wake-up lateness and computation time per cycle (ns), overrun events.

    record() costs two array stores; with `capacity` the arrays are preallocated so the hot path never
    reallocates (a growing array copies itself: a stall once it is megabytes long). Percentiles are
    computed at the end (summary) with numpy.
    """

    __slots__ = ("name", "n", "_cap", "_lat", "_comp", "overruns", "overrun_cycle", "overrun_skipped")

    def __init__(self, name: str, capacity: int = 0) -> None:
        self.name = name
        self.n = 0
        self._cap = max(0, int(capacity))
        self._lat = array("q", bytes(8 * self._cap))
        self._comp = array("q", bytes(8 * self._cap))
        self.overruns = 0
        self.overrun_cycle: list[int] = []  # cycle index (record count) at which skipped ticks were seen
        self.overrun_skipped: list[int] = []

    def record(self, lateness_ns: int, compute_ns: int, skipped: int = 0) -> None:
        i = self.n
        if i < self._cap:
            self._lat[i] = lateness_ns
            self._comp[i] = compute_ns
        else:
            self._lat.append(lateness_ns)
            self._comp.append(compute_ns)
            self._cap += 1
        self.n = i + 1
        if skipped:
            self.add_overruns(skipped, i)

    def add_overruns(self, skipped: int, cycle: int | None = None) -> None:
        self.overruns += skipped
        self.overrun_cycle.append(self.n if cycle is None else cycle)
        self.overrun_skipped.append(skipped)

    def __len__(self) -> int:
        return self.n

    def lateness_ns(self) -> list[int]:
        return self._lat[: self.n].tolist()

    def compute_ns(self) -> list[int]:
        return self._comp[: self.n].tolist()

    def raw(self) -> dict:
        """Plain-int export for trace recording / histograms."""
        return {
            "name": self.name,
            "lateness_ns": self.lateness_ns(),
            "compute_ns": self.compute_ns(),
            "overruns": self.overruns,
            "overrun_cycle": list(self.overrun_cycle),
            "overrun_skipped": list(self.overrun_skipped),
        }

    def summary(self, late_threshold_us: float = 250.0) -> dict:
        """p50/p99/max (us, numpy 'linear' percentiles) of lateness and computation time, counts."""
        import numpy as np

        out: dict = {"name": self.name, "cycles": self.n, "overruns": self.overruns, "overrun_events": len(self.overrun_cycle)}
        for key, arr in (("lateness", self._lat), ("compute", self._comp)):
            a = np.frombuffer(arr, dtype=np.int64, count=self.n) if self.n else np.zeros(0, np.int64)
            if a.size:
                p50, p99 = np.percentile(a, [50.0, 99.0])
                out[f"{key}_p50_us"] = float(p50) * 1e-3
                out[f"{key}_p99_us"] = float(p99) * 1e-3
                out[f"{key}_max_us"] = float(a.max()) * 1e-3
                out[f"{key}_mean_us"] = float(a.mean()) * 1e-3
            else:
                for s in ("p50", "p99", "max", "mean"):
                    out[f"{key}_{s}_us"] = None
        lat = np.frombuffer(self._lat, dtype=np.int64, count=self.n) if self.n else np.zeros(0, np.int64)
        out["late_threshold_us"] = late_threshold_us
        out["late_cycles"] = int(np.count_nonzero(lat > late_threshold_us * 1e3))
        return out

    def __repr__(self) -> str:
        return f"LoopStats({self.name!r}, cycles={self.n}, overruns={self.overruns})"
