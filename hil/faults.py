"""Fault reactions and fault injection of a bus run (config section `faults:`).

    faults:
      seed: 1                      # every random draw below comes from this seed
      watchdogs:                   # what the firmware configures in the drives (SDO) and watches itself
        heartbeat_ms: 100          # period of the master's and the drives' heartbeats (0x1017)
        heartbeat_timeout_ms: 1000 # consumer time, both ways (drive 0x1016 / firmware); 0 = off
        sync_watchdog_periods: 250 # drive: fault after this many periods without SYNC (0x2002); 0 = off
        rpdo_timeout_ms: 0         # drive: fault after this long without RPDO1 (0x1400:5); 0 = off
      inject:                      # faults to inject, each an event of the run
        - {kind: drop, id: 0x181, probability: 0.01}          # frames lost on the way to a node
        - {kind: drop, id: [0x181, 0x182], at_s: [0.5, 0.7]}  # the first frame at/after each instant
        - {kind: duplicate, id: 0x201, probability: 0.1, to: plant}
        - {kind: corrupt, id: 0x182, probability: 0.1}        # one data bit flipped
        - {kind: delay, id: 0x181, probability: 0.05, by_s: 0.0015}   # read that much later
        - {kind: kill, node: firmware, at_s: 1.0}             # the node dies (no frame from it again)
        - {kind: sync_loss, at_s: 0.5, for_s: 0.01}           # the firmware sends no SYNC / RPDO
        - {kind: stall, node: firmware, at_s: 0.5, for_s: 0.01}     # or node: plant (a layout with emulated drives)
        - {kind: bus_off, node: plant, at_s: 0.5}             # the node neither sends nor receives

Frame faults act on the receive path of one node (`to`: firmware (default) or plant): the frame is on
the bus (the trace shows it), that node loses / doubles / reads it corrupted / reads it `by_s` later (a
delayed frame is released before the first frame the node receives at or after its due time; in the
firmware a delayed TPDO misses its tick, like a lost one, and is discarded as stale when it comes). Time is the run's time:
the bus time in lockstep (exact and deterministic: draws are made per received frame of a matching id,
in bus order), the run clock in real time (best effort). A killed or stalled firmware in lockstep stops
its CANopen traffic (SYNC, RPDOs, heartbeat) while the run's clock (the TIME frames) goes on to the
duration, so the drives' watchdogs run on exact bus time; in real time the process really stops
(killed: SIGKILL; stalled: it sleeps). A stalled plant (the drives' process) in lockstep reads only the
TIME frames (the arm's physics goes on, with the torque it had) and ignores every other frame, answers
nothing and runs no watchdog or heartbeat until the stall ends; the firmware, which waits for the TPDOs
of its SYNC, then stops the run (`run.lockstep_timeout_s`, naming the missing TPDOs). In real time the
plant process sleeps, like a SIGSTOPped one.

The watchdog defaults are lenient on purpose (a killed firmware is caught in real time within 250 SYNC
periods or 1 s without its heartbeat): a real-time run on a shared, loaded VM has stalls of a few hundred
ms that tighter values would turn into faults. On a quiet machine, or in lockstep (bus time: no stalls),
tighten them; examples/faults/firmware_dies.yaml uses the RPDO timeout of 1 ms (lockstep: exact), which a
real-time run trips within its first milliseconds; examples/faults/firmware_dies_realtime.yaml uses a SYNC
watchdog of 5 periods (measured in real time, loaded VM: torque zero 5.2-5.9 ms after the last SYNC,
`python -m tools.bench.bench_quickstop`; README "Drives ... fault reactions").

Every injected fault is an event of the run (`fault_event`: the trace's /run/event, level "fault"): its
time (ns, the run's time), the node it acts on, the CAN id (0 for node faults and SYNC loss), the kind,
which fault of `faults.inject` it is and the index of the seeded draw that fired it (the n-th frame of a
matching id drawn by that fault's generator, 0-based; for a schedule, the instant's position in `at_s`).
The nodes stream them live to the recorder (hil.recording.live), so a killed node's faults are in the trace.

Pure: no bus, no clock; the nodes ask `FrameFaults.on_receive(t_ns, msg)` for what to deliver.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can

from .errors import ConfigError

FRAME_KINDS = ("drop", "delay", "duplicate", "corrupt")
NODE_KINDS = ("kill", "stall", "bus_off")
KINDS = (*FRAME_KINDS, *NODE_KINDS, "sync_loss")
NODES = ("firmware", "plant")


@dataclass(frozen=True)
class Watchdogs:
    heartbeat_ms: int = 100
    heartbeat_timeout_ms: int = 1000
    sync_watchdog_periods: int = 250
    rpdo_timeout_ms: int = 0


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    ids: tuple[int, ...] = ()  # frame faults
    probability: float = 0.0
    delay_ns: int = 0  # delay
    at_ns: tuple[int, ...] = ()  # frame faults: schedule; node faults / sync_loss: (start,)
    for_ns: int = 0  # stall / sync_loss length
    node: str = "firmware"  # frame faults: the receiving node; node faults: the node


@dataclass(frozen=True)
class FaultsSection:
    seed: int
    watchdogs: Watchdogs
    inject: tuple[FaultSpec, ...]

    def frame_faults(self, node: str) -> tuple[FaultSpec, ...]:
        return tuple(f for f in self.inject if f.kind in FRAME_KINDS and f.node == node)

    def node_fault(self, node: str, kind: str) -> FaultSpec | None:
        return next((f for f in self.inject if f.kind == kind and f.node == node), None)

    def sync_losses(self) -> tuple[FaultSpec, ...]:
        return tuple(f for f in self.inject if f.kind == "sync_loss" or (f.kind == "stall" and f.node == "firmware"))

    @property
    def any(self) -> bool:
        return bool(self.inject)


def _ns(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
        raise ConfigError(f"{where}: expected a number of seconds >= 0, got {v!r}")
    return round(v * 1e9)


def _int(v: Any, where: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{where}: expected an integer in {lo}..{hi}, got {v!r}")
    return v


def parse(doc: Any, where: str) -> FaultsSection:
    """The `faults:` mapping (already checked for its keys by the schema) -> FaultsSection; ConfigError naming the key."""
    w = doc.get("watchdogs") or {}
    wd = Watchdogs(
        heartbeat_ms=_int(w.get("heartbeat_ms", 100), f"{where}.watchdogs.heartbeat_ms", 1, 0xFFFF),
        heartbeat_timeout_ms=_int(w.get("heartbeat_timeout_ms", 1000), f"{where}.watchdogs.heartbeat_timeout_ms", 0, 0xFFFF),
        sync_watchdog_periods=_int(w.get("sync_watchdog_periods", 250), f"{where}.watchdogs.sync_watchdog_periods", 0, 0xFF),
        rpdo_timeout_ms=_int(w.get("rpdo_timeout_ms", 0), f"{where}.watchdogs.rpdo_timeout_ms", 0, 0xFFFF),
    )
    if wd.heartbeat_timeout_ms and wd.heartbeat_timeout_ms <= wd.heartbeat_ms:
        raise ConfigError(f"{where}.watchdogs.heartbeat_timeout_ms: {wd.heartbeat_timeout_ms} ms is not above "
                          f"heartbeat_ms = {wd.heartbeat_ms} ms: every heartbeat would come too late")
    inject = doc.get("inject") or []
    if not isinstance(inject, list):
        raise ConfigError(f"{where}.inject: expected a list of faults, got {type(inject).__name__}")
    specs = []
    for i, f in enumerate(inject):
        specs.append(_spec(f, f"{where}.inject[{i}]"))
    for node in NODES:
        for kind in NODE_KINDS:
            if sum(1 for s in specs if s.kind == kind and s.node == node) > 1:
                raise ConfigError(f"{where}.inject: {kind} of the {node} given twice")
    return FaultsSection(_int(doc.get("seed", 1), f"{where}.seed", 0, 2**63 - 1), wd, tuple(specs))


def _spec(f: Any, where: str) -> FaultSpec:
    if not isinstance(f, dict):
        raise ConfigError(f"{where}: expected a mapping such as {{kind: drop, id: 0x181, probability: 0.01}}")
    kind = f.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{where}.kind: {kind!r} is not one of {', '.join(KINDS)}")
    allowed = {"kind"}
    if kind in FRAME_KINDS:
        allowed |= {"id", "probability", "at_s", "to"} | ({"by_s"} if kind == "delay" else set())
    elif kind == "sync_loss":
        allowed |= {"at_s", "for_s"}
    else:
        allowed |= {"node", "at_s"} | ({"for_s"} if kind == "stall" else set())
    unknown = sorted(set(f) - allowed)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: not a key of a {kind} fault (keys: {', '.join(sorted(allowed))})")
    if kind in FRAME_KINDS:
        ids = f.get("id")
        ids = ids if isinstance(ids, list) else [ids]
        ids = tuple(_int(x, f"{where}.id", 1, 0x7FF) for x in ids)
        to = f.get("to", "firmware")
        if to not in NODES:
            raise ConfigError(f"{where}.to: {to!r} is not firmware or plant")
        has_p, has_at = "probability" in f, "at_s" in f
        if has_p == has_at:
            raise ConfigError(f"{where}: give either probability or at_s (a schedule)")
        p = f.get("probability", 0.0)
        if has_p and (isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0):
            raise ConfigError(f"{where}.probability: expected a number in 0..1, got {p!r}")
        at = f.get("at_s", [])
        at = at if isinstance(at, list) else [at]
        at_ns = tuple(sorted(_ns(x, f"{where}.at_s") for x in at))
        delay = 0
        if kind == "delay":
            if "by_s" not in f:
                raise ConfigError(f"{where}.by_s: missing (how much later the frame is read)")
            delay = _ns(f["by_s"], f"{where}.by_s")
            if delay == 0:
                raise ConfigError(f"{where}.by_s: must be above 0")
        return FaultSpec(kind, ids, float(p), delay, at_ns, 0, to)
    if "at_s" not in f:
        raise ConfigError(f"{where}.at_s: missing (when the {kind} happens)")
    at = (_ns(f["at_s"], f"{where}.at_s"),)
    if kind == "sync_loss" or kind == "stall":
        if "for_s" not in f:
            raise ConfigError(f"{where}.for_s: missing (how long the {kind} lasts)")
        length = _ns(f["for_s"], f"{where}.for_s")
        if length == 0:
            raise ConfigError(f"{where}.for_s: must be above 0")
    else:
        length = 0
    node = f.get("node", "firmware")
    if node not in NODES:
        raise ConfigError(f"{where}.node: {node!r} is not firmware or plant")
    return FaultSpec(kind, (), 0.0, 0, at, length, node)


NONE = FaultsSection(1, Watchdogs(), ())

EVENT_KIND_PREFIX = "injected_"  # /run/event kind of an injected fault: injected_drop, injected_kill, ...


def fault_event(t_ns: int, node: str, kind: str, cob_id: int = 0, fault: int = 0, draw: int = 0,
                **extra: Any) -> dict[str, Any]:  # fmt: skip
    """One injected fault as a /run/event payload (with its `t_ns`, the run's time).
    node: the node it acts on (frame faults: the receiving node); fault: its index in faults.inject; draw:
    the index of the seeded draw (or schedule instant) that fired it."""
    what = f"frame 0x{cob_id:03X}" if kind in FRAME_KINDS else f"the {node}" if kind in NODE_KINDS else "SYNC"
    text = f"{node}: injected {kind.replace('_', ' ')} of {what} at t = {t_ns * 1e-9:.6f} s (faults.inject[{fault}], draw {draw})"
    if extra.get("for_ns"):
        text += f" for {extra['for_ns'] * 1e-9:g} s"
    return {"t_ns": int(t_ns), "level": "fault", "source": node, "kind": EVENT_KIND_PREFIX + kind,
            "cob_id": int(cob_id), "fault": int(fault), "draw": int(draw), "text": text, **extra}  # fmt: skip


def node_fault_events(section: FaultsSection, node: str) -> list[tuple[int, str, int, int]]:
    """The node faults and SYNC losses that act on `node` (SYNC loss: the firmware), as (at_ns, kind, fault
    index, for_ns), in time order: each is one event, at the first instant the node is at or past at_ns."""
    out = []
    for i, f in enumerate(section.inject):
        if f.kind in NODE_KINDS and f.node == node or (f.kind == "sync_loss" and node == "firmware"):
            out.append((f.at_ns[0], f.kind, i, f.for_ns))
    return sorted(out)


class NodeFaultEvents:
    """The node's scheduled node faults, each reported once: `due(t_ns)` returns the events of those whose
    instant the node reached at t_ns (stamped with t_ns, when the node acted on it)."""

    def __init__(self, section: FaultsSection, node: str) -> None:
        self.node = node
        self.pending = node_fault_events(section, node)

    def due(self, t_ns: int) -> list[dict[str, Any]]:
        out = []
        while self.pending and self.pending[0][0] <= t_ns:
            _at, kind, i, length = self.pending.pop(0)
            out.append(fault_event(t_ns, self.node, kind, 0, i, 0, **({"for_ns": length} if length else {})))
        return out


class FrameFaults:
    """The frame faults of one receiving node: deterministic for a given seed and frame sequence.

    One random generator per fault spec (seeded from the section's seed and the spec's index), drawn
    once per received frame of a matching id, so adding a fault for one id never changes the draws of
    another. `counts[(kind, id)]` counts the injected faults; `events` holds the `fault_event`s not yet
    taken (`take_events`).
    """

    def __init__(self, section: FaultsSection, node: str) -> None:
        self.node = node
        self.specs = [(i, f) for i, f in enumerate(section.inject) if f.kind in FRAME_KINDS and f.node == node]
        self.rngs = {i: random.Random(f"{section.seed}/{i}") for i, _ in self.specs}
        self.next_at = {i: 0 for i, _ in self.specs}  # schedule position
        self.draws = {i: 0 for i, _ in self.specs}  # draws made so far by each fault's generator
        self.by_id: dict[int, list[tuple[int, FaultSpec]]] = {}
        for i, f in self.specs:
            for cid in f.ids:
                self.by_id.setdefault(cid, []).append((i, f))
        self.counts: dict[tuple[str, int], int] = {}
        self.events: list[dict[str, Any]] = []
        self.held: list[tuple[int, int, can.Message]] = []  # (due ns, order, frame) of delayed frames
        self._order = 0
        self.late = 0  # how many frames at the head of the last on_receive answer were delayed ones

    def __bool__(self) -> bool:
        return bool(self.specs)

    def on_receive(self, t_ns: int, msg: can.Message) -> Sequence[can.Message]:
        """The frames this node reads for one received frame: [] (dropped), [msg], [msg, msg] or [corrupted]."""
        late = self._release(t_ns)
        self.late = len(late)
        rules = self.by_id.get(msg.arbitration_id)
        if not rules or msg.is_extended_id or msg.is_error_frame:
            return late + [msg] if late else (msg,)
        out = [msg]
        for i, f in rules:
            if f.at_ns:
                pos = draw = self.next_at[i]
                hit = pos < len(f.at_ns) and t_ns >= f.at_ns[pos]
                if hit:
                    while pos < len(f.at_ns) and t_ns >= f.at_ns[pos]:
                        pos += 1  # instants already passed fire once, at this frame
                    self.next_at[i] = pos
            else:
                draw = self.draws[i]
                self.draws[i] = draw + 1
                hit = self.rngs[i].random() < f.probability
            if not hit or not out:
                continue
            key = (f.kind, msg.arbitration_id)
            self.counts[key] = self.counts.get(key, 0) + 1
            self.events.append(fault_event(t_ns, self.node, f.kind, msg.arbitration_id, i, draw,
                                           **({"by_ns": f.delay_ns} if f.kind == "delay" else {})))  # fmt: skip
            if f.kind == "drop":
                out = []
            elif f.kind == "delay":
                self.held += [(t_ns + f.delay_ns, self._order + i, m) for i, m in enumerate(out)]
                self._order += len(out)
                self.held.sort(key=lambda h: (h[0], h[1]))
                out = []
            elif f.kind == "duplicate":
                out = out + [out[-1]]
            else:  # corrupt: flip one data bit (the CRC of a real bus would catch it; we model a bad sender)
                m = out[-1]
                data = bytearray(m.data)
                if data:
                    bit = self.rngs[i].randrange(len(data) * 8)
                    data[bit // 8] ^= 1 << (bit % 8)
                out = out[:-1] + [can.Message(arbitration_id=m.arbitration_id, data=bytes(data), dlc=len(data),
                                              is_extended_id=False, is_fd=m.is_fd, timestamp=m.timestamp)]
        return late + out

    def _release(self, t_ns: int) -> list[can.Message]:
        held = self.held
        if not held or held[0][0] > t_ns:
            return []
        n = 0
        while n < len(held) and held[n][0] <= t_ns:
            n += 1
        out = [m for _due, _o, m in held[:n]]
        del held[:n]
        return out

    def take_events(self) -> list[dict[str, Any]]:
        """The fault events since the last call (the node streams them to the trace)."""
        out, self.events = self.events, []
        return out

    def anomaly_counts(self) -> dict[str, int]:
        """{"injected_drop_0x181": n, ...} for the node's anomaly report."""
        return {f"injected_{k}_0x{cid:03X}": n for (k, cid), n in sorted(self.counts.items())}
