"""`hil run`: a supervisor of the processes of one bus run.

Start-up and teardown order, written once (an ExitStack; teardown runs in reverse on every path):

    design (once, here)  ->  local bus hub (own private channel unless --channel)  ->  recorder
    ->  frame counter  ->  plant  ->  firmware        ... run ...        firmware, plant stopped first,
    results collected while the recorder still listens, the trace finished, then the recorder, the hub.

Every child gets the resolved config and the design as files (`config.resolved.yaml`, `design.json` in
the output directory), so nothing is recomputed and every process runs exactly the same config. Start-up
uses explicit handshakes (a ready byte on a pipe, then the drives' heartbeats), never sleeps.

Supervision: the launcher polls its children every SUPERVISE_S. Any child that dies (a node with a
non-zero status, the hub, the recorder, a node killed by a signal) stops the others within a second,
except a firmware killed by a signal in a real-time run with emulated drives (any layout hil.drive.can_emulate takes): then the plant, the hub and the recorder run on
for the drives' watchdog time (`quick_stop_wait_s`), so the drives do their fault reaction (quick stop,
EMCY, FAULT) on the bus and in the trace, as real drives do when their master dies;
the run then fails with one line naming the process and its cause, after writing what the surviving
logs allow and finalizing the trace with an event. SIGINT, SIGTERM and SIGHUP all stop the run the
same way (exit status 130 / 143 / 129) with the summary of what ran. The children die with the
launcher even if it is killed with SIGKILL (`lifeline`).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from .. import compose, results
from ..config import RunConfig, dump
from ..errors import HilError
from ..schemes import Design
from . import common, lifeline, report

SUPERVISE_S = 0.05  # child poll interval
STOP_GRACE_S = 0.8  # SIGTERM -> SIGKILL for a node that must stop because another process died
LOCKSTEP_DRAIN_S = 5.0  # lockstep: the plant's wait for the NMT stop of a firmware that failed
END_GRACE_S = 60.0  # the plant's wait after a normal firmware end (it integrates to the duration, saves)
REALTIME_SLACK_S = 60.0  # real time: budget = duration + this, then the run is declared hung
FIFO_HUB_BELOW = 10  # SCHED_FIFO priority offsets below the nodes' (hub above the recorder, both below the loops)
FIFO_RECORDER_BELOW = 20
LISTEN_BEFORE_S = 0.3  # shared channels: how long to listen for another run's frames before starting
QUICK_STOP_MARGIN_S = 0.25  # a dead firmware: the plant runs this much past the drives' first watchdog ...
QUICK_STOP_CAP_S = 5.0  # ... (twice its time plus this margin), at most this long


class Interrupted(HilError):
    """The run was stopped by a signal; exit status 128 + signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum
        self.exit_status = 128 + signum


class ChildFailed(HilError):
    pass


def resolve_transport(transport: str, cfg: RunConfig) -> tuple[str, str, str]:
    """(transport, channel, why): `config` means bus.transport of the config."""
    from ..transports import TransportError
    from ..transports.select import resolve
    from ..transports.socketcan import vcan_missing_message, vcan_status

    t = cfg.bus.transport if transport == "config" else transport
    try:
        c = resolve(t, cfg.bus.channel)
    except TransportError as e:
        raise HilError(str(e)) from None
    if c.transport == "socketcan":
        ok, why = vcan_status(c.channel)
        if not ok:  # say so before anything starts
            raise HilError(vcan_missing_message(c.channel, why))
    if cfg.bus.options:  # now that the transport is known: the options it will not use, one line
        from ..config import check_bus_options

        check_bus_options(c.transport, cfg.bus.options, f"{cfg.path}: bus.options")
    return c.transport, c.channel, c.reason


class FrameCounter(threading.Thread):
    """A listener node in the launcher process: frames per (id, extended) (not in any loop)."""

    def __init__(self, bus) -> None:
        super().__init__(daemon=True, name="frame-counter")
        self.bus = bus
        self.counts: Counter[tuple[int, bool]] = Counter()
        self.stop_flag = False

    #: after a frame, let this long of traffic gather in its receive queue (deep: the bus's default) before
    #: reading it all: a few wake-ups of this process per millisecond of traffic instead of one per frame
    #: (or per lockstep burst), which on 2 CPUs took CPU from the nodes (as the recorder's BURST_WINDOW_S)
    WINDOW_S = 0.005

    def run(self) -> None:
        counts, recv = self.counts, self.bus.recv
        try:
            while not self.stop_flag:
                msg = recv(0.2)
                if msg is None:
                    continue
                time.sleep(self.WINDOW_S)
                while msg is not None:
                    counts[(msg.arbitration_id, bool(msg.is_extended_id))] += 1
                    msg = recv(0.0)
        except Exception:  # noqa: BLE001 - the bus went away (hub died): the supervisor reports that
            return

    def drain(self) -> FrameCounter:
        """Stop reading in the thread and count what is still queued (the run's last frames)."""
        self.stop_flag = True
        self.join(timeout=2)
        with contextlib.suppress(Exception):
            while (msg := self.bus.recv(0.0)) is not None:
                self.counts[(msg.arbitration_id, bool(msg.is_extended_id))] += 1
        return self

    def per_id(self) -> dict[str, int]:
        return {(f"0x{cid:08X}x" if ext else f"0x{cid:03X}"): v for (cid, ext), v in sorted(self.counts.items())}

    def __enter__(self) -> FrameCounter:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_flag = True
        self.join(timeout=2)
        with contextlib.suppress(Exception):
            self.bus.shutdown()


class Child:
    """One node process: spawned with a ready pipe and a lifeline, its stderr forwarded line by line
    (the last line is kept: it is the cause when the node fails)."""

    def __init__(self, role: str, cmd: list[str], env: dict[str, str]) -> None:
        self.role = role
        self.cmd = cmd
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.last_line = ""
        self._reader: threading.Thread | None = None

    def start(self, timeout_s: float) -> Child:
        r, w = os.pipe()
        try:
            self.proc = subprocess.Popen([*self.cmd, "--ready-fd", str(w)], pass_fds=(w,), stdin=subprocess.DEVNULL,
                                         stderr=subprocess.PIPE, start_new_session=True, env=self.env)  # fmt: skip
        finally:
            os.close(w)
        self._reader = threading.Thread(target=self._forward, daemon=True, name=f"{self.role}-stderr")
        self._reader.start()
        try:
            ok = _read_ready(r, timeout_s, self.proc)
        finally:
            os.close(r)
        if not ok:
            self.stop(STOP_GRACE_S)
            raise ChildFailed(f"the {self.role} process did not start: {self.cause()}")
        return self

    def _forward(self) -> None:
        for raw in self.proc.stderr:
            line = raw.decode(errors="replace").rstrip()
            if line:
                self.last_line = line
                print(line, file=sys.stderr, flush=True)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def cause(self) -> str:
        rc = self.returncode
        if rc is None:
            return "still running"
        if self._reader is not None:
            self._reader.join(timeout=1)
        if rc < 0:
            return f"killed by {signal.Signals(-rc).name}"
        tail = self.last_line
        for prefix in (f"hil {self.role}: error: ", "hil: error: "):
            if tail.startswith(prefix):
                tail = tail[len(prefix):]
        return f"exit status {rc}" + (f": {tail}" if tail else "")

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    def stop(self, grace_s: float) -> None:
        """SIGTERM (the node saves its log), SIGKILL after grace_s."""
        if self.proc is None:
            return
        self.signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc) -> None:
        self.stop(STOP_GRACE_S)
        if self._reader is not None:
            self._reader.join(timeout=1)


def _read_ready(fd: int, timeout_s: float, proc: subprocess.Popen) -> bool:
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            return os.read(fd, 1) == b"R"
        if proc.poll() is not None:
            return False
    return False


class _Signals:
    """SIGTERM / SIGHUP raise Interrupted like SIGINT does KeyboardInterrupt; one signal is enough."""

    def __enter__(self) -> _Signals:
        self.old = {}
        self.fired: int | None = None
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                self.old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame) -> None:  # noqa: ARG002
        if self.fired is None:
            self.fired = signum
            raise Interrupted(signum)

    def __exit__(self, *exc) -> None:
        for sig, h in self.old.items():
            signal.signal(sig, h)


def private_channel() -> str:
    """A fresh channel name for one run's own hub (runs never meet by accident)."""
    from ..transports import unique_channel

    return unique_channel("run")


def _check_channel_free(transport: str, channel: str, cfg: RunConfig, fd: bool, run_id: str) -> None:
    """A shared channel with another run's nodes on it (the local hub lists them), or carrying SYNC or
    heartbeat frames: refuse with one line naming it."""
    from ..protocol.codec import COB_SYNC

    if transport == "local":
        from ..transports import hub_running
        from ..transports.localbus import channel_nodes

        if hub_running(channel):
            others = [n for n in channel_nodes(channel) if n.run_id and n.run_id != run_id]
            if others:
                who = ", ".join(f"{n.name} (pid {n.pid})" for n in others)
                raise HilError(f"channel {channel!r} is in use by another run ({others[0].run_id}): {who}; use "
                               f"another --channel, or none for a private one")  # fmt: skip

    bus = common.open_bus(transport, channel, cfg, fd=fd)
    try:
        end = time.monotonic() + LISTEN_BEFORE_S
        while (left := end - time.monotonic()) > 0:
            msg = bus.recv(left)
            if msg is not None and not msg.is_extended_id and (msg.arbitration_id == COB_SYNC or
                                                                0x700 < msg.arbitration_id <= 0x77F):  # fmt: skip
                raise HilError(f"channel {channel!r} is in use by another run (frame 0x{msg.arbitration_id:03X} seen "
                               f"before this run started): use another --channel, or none for a private one")  # fmt: skip
    finally:
        bus.shutdown()


def run(cfg: RunConfig, mode: str, transport: str, out: Path, *, design: Design | None = None,
        channel_given: bool = False) -> dict[str, Any]:  # fmt: skip
    """Run plant and firmware as processes over `transport`; returns the summary (written to out)."""
    design = design or compose.design_of(cfg)  # input errors surface here, before any process starts
    transport, channel, why = resolve_transport(transport, cfg)
    private = transport == "local" and not channel_given
    if private:
        channel, why = private_channel(), "a private channel of this run (--channel to join a shared one)"
    layout = common.layout_of(cfg)
    load = bus_load(cfg, layout, mode)
    print(f"hil: transport {transport} channel {channel} ({why}); layout {layout.name}; {load['headline']}",
          file=sys.stderr, flush=True)  # fmt: skip
    if not load["fits"]:
        print(f"hil: warning: {load['advice']}", file=sys.stderr, flush=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
        for stale in (common.PLANT_LOG, common.FIRMWARE_LOG):
            (out / stale).unlink(missing_ok=True)
        cfg_file, design_file = out / "config.resolved.yaml", out / "design.json"
        cfg_file.write_text(dump(cfg))
        compose.save_design(design, design_file)
    except OSError as e:
        raise HilError(f"cannot write to the output directory {out}: {e.strerror}") from None
    if transport == "virtual":
        return _run_in_process(cfg, design, mode, channel, out, layout, load)
    return Supervisor(cfg, design, mode, transport, channel, private, out, layout, load).run(cfg_file, design_file)


class Supervisor:
    def __init__(self, cfg, design, mode, transport, channel, private, out, layout, load) -> None:
        self.cfg, self.design, self.mode = cfg, design, mode
        self.transport, self.channel, self.private = transport, channel, private
        self.out, self.layout, self.load = out, layout, load
        self.hub = None
        self.rec = None
        self.counter: FrameCounter | None = None
        self.nodes: list[Child] = []
        self.t_start: float | None = None
        self.run_id = f"{os.getpid()}-{secrets.token_hex(4)}"

    def run(self, cfg_file: Path, design_file: Path) -> dict[str, Any]:
        cfg = self.cfg
        fifo = cfg.run.fifo_priority
        cpus = list(cfg.run.cpus) if cfg.run.cpus else _default_cpus()
        failure: str | None = None
        interrupted: Interrupted | None = None
        with contextlib.ExitStack() as stack, _Signals():
            try:
                try:
                    os.environ[lifeline.ENV] = str(os.getpid())  # hub and recorder die with us too
                    os.environ[common.RUN_ID_ENV] = self.run_id  # every node says which run it belongs to
                    stack.callback(os.environ.pop, lifeline.ENV, None)
                    stack.callback(os.environ.pop, common.RUN_ID_ENV, None)
                    if self.transport == "local":
                        self.hub = stack.enter_context(self._start_hub(fifo))
                        _away_from(getattr(self.hub, "pid", None), cpus, "bus hub")
                    if not self.private:
                        _check_channel_free(self.transport, self.channel, cfg, self.layout.name == "fd", self.run_id)
                    if cfg.run.trace:
                        self.rec = self._start_recorder(fifo)
                        stack.callback(self._stop_recorder)
                        _away_from(self.rec.proc.proc.pid if self.rec.proc is not None else None, cpus, "recorder")
                    listen = common.open_bus(self.transport, self.channel, cfg, fd=self.layout.name == "fd",
                                             name="hil run (frame counter)")  # fmt: skip
                    self.counter = stack.enter_context(FrameCounter(listen))
                    nodes = contextlib.ExitStack()
                    stack.enter_context(nodes)
                    for role, cpu in (("plant", cpus[0]), ("firmware", cpus[1])):
                        child = Child(role, self._node_cmd(role, cfg_file, design_file, cpu, fifo),
                                        _node_env(self.rec.side_path if self.rec is not None else None))  # fmt: skip
                        self.nodes.append(child)
                        nodes.enter_context(child)
                        child.start(cfg.run.handshake_timeout_s)
                    self.t_start = time.monotonic()
                    failure = self._supervise()
                except Interrupted as e:
                    interrupted = e
                except KeyboardInterrupt:
                    interrupted = Interrupted(signal.SIGINT)
                # the nodes first (they save their logs on SIGTERM); the recorder and the hub stay up for
                # the run's channels
                for child in self.nodes:
                    child.signal(signal.SIGTERM)
                for child in self.nodes:
                    child.stop(STOP_GRACE_S if failure else END_GRACE_S)
                if failure is None and interrupted is None:
                    failure = self._first_failure()
                return self._finish(failure, interrupted)
            except Interrupted as e:  # a second signal during the teardown: stop now
                raise e from None

    # --- start-up

    def _start_hub(self, fifo):
        from ..transports import hub_running
        from ..transports.localbus import HubProcess

        if not self.private and hub_running(self.channel):
            return contextlib.nullcontext()  # joining a hub somebody started (`hil bus`): not ours to stop
        wire = None  # the wire-accurate local bus: real time only (virtual time has timing.wire)
        if self.cfg.bus.wire_accurate and self.mode == "realtime":
            wire = {"bitrate": self.cfg.bus.bitrate, "data_bitrate": self.cfg.bus.data_bitrate}
        hub = HubProcess(self.channel, wire_accurate=wire)
        hub.start()
        if self.mode == "realtime" and fifo and hub.pid:
            # the wire-accurate hub is the bus: it must run when a frame ends on the wire, even while both
            # nodes poll (2 CPUs), so it runs above them (it sleeps between ends of frame, spins for microseconds)
            _fifo(hub.pid, fifo + 1 if wire else max(1, fifo - FIFO_HUB_BELOW), "bus hub")
        return hub

    def _start_recorder(self, fifo):
        from ..recording import BusRunRecording

        # the recorder is a node of its own (its MCAP chunk flushes never touch a control loop); started
        # before the nodes so the trace holds every frame, heartbeats included
        rec = BusRunRecording.start(self.out, self.cfg, transport=self.transport, channel=self.channel, mode=self.mode)
        if self.mode == "realtime" and fifo:
            _fifo(rec.proc.proc.pid, max(1, fifo - FIFO_RECORDER_BELOW), "recorder")
        return rec

    def _stop_recorder(self) -> None:
        if self.rec is not None:
            self.rec.stop()
            self.rec = None

    def _node_cmd(self, role: str, cfg_file: Path, design_file: Path, cpu, fifo) -> list[str]:
        cmd = [sys.executable, "-m", "hil", role, str(cfg_file), "--transport", self.transport, "--channel", self.channel,
               "--mode", self.mode, "--out", str(self.out)]  # fmt: skip
        if role == "firmware":
            cmd += ["--design", str(design_file)]
        if cpu is not None:
            cmd += ["--cpu", str(cpu)]
        if fifo is not None and self.mode == "realtime":
            cmd += ["--fifo", str(fifo)]
        return cmd

    # --- supervision

    def _processes(self) -> list[tuple[str, Any]]:
        procs: list[tuple[str, Any]] = [(c.role, c) for c in self.nodes]
        if getattr(self.hub, "proc", None) is not None:
            procs.append(("local bus hub", self.hub.proc))
        if self.rec is not None and self.rec.proc is not None:
            procs.append(("recorder", self.rec.proc.proc))
        return procs

    def _first_failure(self) -> str | None:
        """One line naming a process that died and why, or None."""
        for name, p in self._processes():
            rc = p.returncode if isinstance(p, Child) else p.poll()
            if rc is None or (rc == 0 and isinstance(p, Child)):
                continue  # a node that ended normally (a plant stopped early shows as missing feedback)
            if isinstance(p, Child):
                return f"the {name} process failed ({p.cause()})"
            how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit status {rc}"
            return f"the {name} process died ({how})"
        return None

    def _supervise(self) -> str | None:
        """Wait for the firmware to end; the first failure of any process, or None."""
        plant, fw = self.nodes
        budget = None if self.mode == "lockstep" else self.cfg.duration_ns * 1e-9 + REALTIME_SLACK_S
        while True:
            failure = self._first_failure()
            if failure:
                if self.mode == "realtime" and (fw.returncode or 0) < 0 and plant.alive():  # lockstep: no bus time
                    return self._let_drives_react(failure)
                if self.mode == "lockstep" and (fw.returncode or 0) > 0:
                    self._let_plant_drain()
                return failure
            if fw.returncode == 0:
                break
            if budget is not None and time.monotonic() - self.t_start > budget:
                return f"the firmware did not finish within {budget:g} s"
            time.sleep(SUPERVISE_S)
        # the firmware ended normally and sent NMT stop: the plant integrates to the duration and saves
        deadline = time.monotonic() + END_GRACE_S
        while plant.alive():
            if time.monotonic() > deadline:
                return f"the plant did not stop within {END_GRACE_S:g} s after the firmware finished"
            failure = self._first_failure()
            if failure:
                return failure
            time.sleep(SUPERVISE_S)
        return None

    def _let_plant_drain(self) -> None:
        """Lockstep, the firmware failed and stopped (its last frames: the bus time it still owed, then NMT
        stop): the plant reads its queue to that NMT stop and ends by itself, so what it records (the
        drives' reaction included) does not depend on how fast the teardown is; SIGTERM only after
        LOCKSTEP_DRAIN_S (a firmware that died without its NMT stop)."""
        plant = self.nodes[0]
        deadline = time.monotonic() + LOCKSTEP_DRAIN_S
        while plant.alive() and time.monotonic() < deadline:
            if any(p.poll() is not None for name, p in self._processes() if not isinstance(p, Child)):
                return  # the hub or the recorder died: nothing more will come
            time.sleep(SUPERVISE_S)

    def _let_drives_react(self, failure: str) -> str:
        """The firmware was killed (by a signal: no NMT stop, no last word): keep the plant, hub and recorder
        up for the drives' watchdog time, so their fault reaction happens (quick stop, EMCY, FAULT) and is
        recorded; then the failure line, saying which drives answered with an EMCY."""
        wait = quick_stop_wait_s(self.cfg)
        if wait <= 0:
            return failure
        from ..protocol.codec import COB_EMCY_BASE

        print(f"hil: {failure}: the plant runs on for {wait:g} s (the drives' watchdogs: "
              f"quick stop, EMCY, FAULT)", file=sys.stderr, flush=True)  # fmt: skip
        plant = self.nodes[0]
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and plant.alive():
            if any(p.poll() is not None for name, p in self._processes() if not isinstance(p, Child)):
                break  # the hub or the recorder died: reported by _finish / the next check
            time.sleep(SUPERVISE_S)
        counts = self.counter.counts if self.counter is not None else {}
        emcy = [n for n in self.layout.nodes if counts.get((COB_EMCY_BASE + n, False), 0)]
        silent = [n for n in self.layout.nodes if n not in emcy]
        said = (f"drives {', '.join(map(str, emcy))} sent EMCY" if emcy else "no drive sent an EMCY") + (
            f", drives {', '.join(map(str, silent))} did not" if emcy and silent else "")
        return f"{failure}; the plant ran on {wait:g} s for the drives' fault reaction: {said}"

    # --- the end

    def _listener_drops(self) -> dict[str, int]:
        """Frames the run's own listeners (recorder, frame counter) lost from their receive queues."""
        if self.transport != "local":
            return {}
        from ..transports.localbus import channel_nodes

        try:
            return {n.name: n.dropped for n in channel_nodes(self.channel) if n.dropped and n.run_id == self.run_id}
        except Exception:  # noqa: BLE001 - the hub is gone (that failure is reported on its own)
            return {}

    def _node_logs(self) -> tuple[Any, Any, list[str], list[str]]:
        """The plant's and the firmware's logs: from their footers, or, for a node that died before writing
        its footer (SIGKILL, the `kill` injection in real time), recovered from its spool (whole rows up to
        the death; the footer's counts unknown). Returns (P, F, the recovered logs' names, a line per log
        that could not be recovered)."""
        from ..recording.live import FIRMWARE_SPOOL, PLANT_SPOOL

        out = self.out
        logs: dict[str, Any] = {}
        recovered: list[str] = []
        lost: list[str] = []
        for name, footer, spool, kind in (("plant", common.PLANT_LOG, PLANT_SPOOL, results.PlantLog),
                                          ("firmware", common.FIRMWARE_LOG, FIRMWARE_SPOOL, results.FirmwareLog)):  # fmt: skip
            if (out / footer).exists():
                logs[name] = results.load(out / footer, kind)
                continue
            try:
                logs[name] = results.recover_spooled(out / spool, kind, self.mode)
            except HilError as e:
                lost.append(f"the {name} log could not be recovered ({out / footer} missing; {e})")
                continue
            if kind is results.FirmwareLog:
                logs[name].ticks_planned = self.cfg.ticks  # the plan, known from the config (not a count)
            recovered.append(name)
        return logs.get("plant"), logs.get("firmware"), recovered, lost

    def _finish(self, failure: str | None, interrupted: Interrupted | None) -> dict[str, Any]:
        out, cfg = self.out, self.cfg
        if failure is None and self.rec is not None and self.rec.proc is not None and self.rec.proc.proc.poll() is not None:
            failure = f"the recorder process died ({_how(self.rec.proc.proc.returncode)})"
        P, F, recovered, lost = self._node_logs()
        have_logs = not lost
        summary = None
        if failure and lost:
            failure += "; " + "; ".join(lost)
        if have_logs:
            extra: dict[str, Any] = {}
            if failure:
                extra["failure"] = failure
            if recovered:  # a node died before its footer: its log from its spool (results.recover_spooled)
                extra["recovered_logs"] = sorted(recovered)
                # the footer's fields it lacks (ticks_planned is the config's: _node_logs)
                extra["recovered_unknown"] = {name: [f for f in results.footer_fields(type(log)) if f != "ticks_planned"]
                                              for name, log in (("plant", P), ("firmware", F)) if name in recovered}  # fmt: skip
            if interrupted is not None:
                extra.update(interrupted_by=signal.Signals(interrupted.signum).name, exit_status=interrupted.exit_status)
            load = self.load
            stats = self.hub.wire_stats() if hasattr(self.hub, "wire_stats") else None
            if stats is not None:  # the wire-accurate bus: its load and queueing delays (hub statistics)
                load = {**load, "wire_accurate": stats}
            summary, ts = collect(cfg, self.design, out, self.mode, self.transport, self.channel, load,
                                  self.counter.drain().per_id() if self.counter else {}, P, F,
                                  stopped=interrupted is not None or failure is not None, run_extra=extra,
                                  listener_drops=self._listener_drops())  # fmt: skip
        if self.rec is not None:
            events = results.anomaly_events(P, F) if summary is not None else []
            if failure:
                events.append({"level": "error", "source": "launcher", "text": failure})
            if interrupted:
                events.append({"level": "warning", "source": "launcher", "text": str(interrupted)})
            if self.rec.proc is not None and self.rec.proc.proc.poll() is None:
                try:
                    if summary is not None:  # truth, internals and timing came live from the nodes
                        from ..recording import schemas as sc

                        # ... except the modelled instants of a lockstep run with timing models (known at the end)
                        # and, in real time, the plant's instants per tick (/plant/instants: what `hil twin` replays;
                        # only the launcher has both logs to match the plant's samples to the firmware's ticks)
                        also = {sc.timing_topic("firmware")} if self.mode == "lockstep" and F.timing_model else set()
                        instants = report.plant_instant_columns(cfg, P, F) if self.mode == "realtime" else ()
                        self.rec.finish(ts, summary, events=events, live=True, also=also, columns=instants)
                    else:
                        self.rec.finish_events(events)
                except (OSError, HilError) as e:
                    failure = failure or f"the recorder could not finish the trace ({e})"
            self._stop_recorder()
        if failure:
            kept = " (results of what ran are in " + str(out) + ")" if summary is not None else ""
            raise ChildFailed(failure + kept)
        if interrupted is not None and summary is None:
            raise Interrupted(interrupted.signum)
        return summary


def quick_stop_wait_s(cfg: RunConfig) -> float:
    """How long the plant runs on after the firmware was killed (a run with emulated drives; 0 otherwise): twice the
    first of the drives' watchdogs to fire (SYNC watchdog, heartbeat consumer, RPDO timeout of
    `faults.watchdogs`) plus QUICK_STOP_MARGIN_S, at most QUICK_STOP_CAP_S; 0 with every watchdog off."""
    if not common.has_drives(cfg):
        return 0.0
    wd = cfg.faults.watchdogs
    times = [wd.sync_watchdog_periods * cfg.lower_period_ns * 1e-9, wd.heartbeat_timeout_ms * 1e-3, wd.rpdo_timeout_ms * 1e-3]
    first = min((t for t in times if t > 0), default=None)
    if first is None:
        return 0.0
    return round(min(QUICK_STOP_CAP_S, 2 * first + QUICK_STOP_MARGIN_S), 3)


def _how(rc: int | None) -> str:
    if rc is None:
        return "still running"
    return f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit status {rc}"


def _node_env(side_path: str | None = None) -> dict[str, str]:
    """side_path: the recorder's side-channel socket, where the nodes stream their channels live."""
    from ..recording.live import SIDE_ENV

    # one BLAS thread: the nodes do tiny linear algebra, and extra spinning threads only steal the CPU
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.pop(SIDE_ENV, None)
    if side_path is not None:
        env[SIDE_ENV] = side_path
    return env


def _run_in_process(cfg, design, mode: str, channel: str, out: Path, layout, load) -> dict[str, Any]:
    """python-can `virtual` reaches only buses of the same process: the plant, the firmware and the
    recorder run as threads here (same node code, same frames; one GIL, so real time is only indicative)."""
    import shutil

    import can

    from ..recording.from_run import send_run_channels
    from ..recording.recorder import Recorder
    from ..recording.schemas import EVENT
    from ..recording.side import SideChannel
    from .firmware_node import FirmwareNode
    from .plant_node import PlantNode

    def bus():
        return can.Bus(interface="virtual", channel=channel, **cfg.bus.options)

    buses = [bus() for _ in range(4)]
    counter = FrameCounter(buses[3])
    counter.start()
    work = Path(tempfile.mkdtemp(prefix="hil-vrun-"))
    rec = rec_thread = None
    if cfg.run.trace:
        rec = Recorder(out / "trace.mcap", bus=buses[2], side_path=str(work / "side.sock"), cfg=cfg,
                       clock="virtual" if mode == "lockstep" else "time_origin", mode=mode)  # fmt: skip
        rec.start()
        rec_thread = threading.Thread(target=rec.run, name="recorder", daemon=True)
        rec_thread.start()
    plant = PlantNode(cfg, buses[0], mode, out)
    fw = FirmwareNode(cfg, buses[1], mode, out, design)
    plant_thread = threading.Thread(target=plant.run, name="plant", daemon=True)
    plant_thread.start()
    interrupted = False
    try:
        fw.run()
    except KeyboardInterrupt:
        interrupted = True
        plant.interrupted = True
    finally:
        # the plant stops on the NMT stop, after the frames before it: stopping it from here
        # could drop the last command (a race the bit-identity test caught)
        plant_thread.join(timeout=END_GRACE_S)
        if plant_thread.is_alive():
            plant.stopped = True
            plant_thread.join(timeout=10)
    try:
        P, F = plant.log(), fw.log()
        extra = {"interrupted_by": "SIGINT", "exit_status": 130} if interrupted else {}
        summary, ts = collect(cfg, design, out, mode, "virtual", channel, load, counter.drain().per_id(), P, F, interrupted, extra)
        if rec is not None:
            with SideChannel(str(work / "side.sock"), "launcher", blocking=True) as side:
                send_run_channels(side, cfg, ts, summary, timing=report.timing_rows(cfg, P, F) if mode == "realtime" else None)
                kept = plant.stream.kept_events + fw.stream.kept_events  # injected faults (no live side channel here)
                for e in sorted(results.anomaly_events(P, F) + kept, key=lambda e: e["t_ns"]):
                    e = dict(e)
                    side.send(EVENT, max(0, e.pop("t_ns")), e)
    finally:
        if rec is not None:
            rec.request_stop()
            rec_thread.join(timeout=60)
        for b in buses:
            b.shutdown()
        shutil.rmtree(work, ignore_errors=True)
    return summary


def _fifo(pid: int, prio: int, what: str) -> None:
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(prio))
    except (PermissionError, OSError) as e:
        print(f"hil: warning: {what} stays at normal priority ({e.strerror})", file=sys.stderr)


def _away_from(pid: int | None, control_cpus, what: str) -> None:
    """Keep a helper process (hub, recorder) off the two control CPUs where the machine has others. With
    only the two (this 2-CPU VM), it stays free to run on either: it runs below the nodes' FIFO priority,
    so it takes whichever CPU's node is between its frames, and pinning it to one would queue it behind
    that node's polling window."""
    if pid is None:
        return
    try:
        rest = set(os.sched_getaffinity(0)) - {c for c in control_cpus if c is not None}
        if rest and len(rest) < len(os.sched_getaffinity(0)):
            for tid in _threads(pid):
                os.sched_setaffinity(tid, rest)
    except OSError as e:
        print(f"hil: warning: {what} keeps its CPU placement ({e.strerror})", file=sys.stderr)


def _threads(pid: int) -> list[int]:
    """Every thread of process `pid` (sched_setaffinity(pid) moves its main thread only: a recorder's reader
    threads, started before it reported ready, would stay free to run on the control CPUs)."""
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return [pid]


def _default_cpus() -> list[int | None]:
    try:
        from .rt import pick_cpus

        cpus = pick_cpus(2)
        return [cpus[0], cpus[1]] if len(cpus) >= 2 else [None, None]
    except Exception:  # noqa: BLE001 - placement is best effort
        avail = sorted(os.sched_getaffinity(0))
        return [avail[0], avail[1]] if len(avail) >= 2 else [None, None]


def bus_load(cfg: RunConfig, layout, mode: str) -> dict[str, Any]:
    from ..protocol import busload
    from ..protocol.from_config import max_counts

    bl = busload.bus_load(layout, cfg.lower_period_ns, cfg.bus.bitrate, cfg.bus.data_bitrate, time_frame=mode == "lockstep")
    alts = busload.compare(cfg.n, cfg.lower_period_ns, cfg.bus.bitrate, cfg.bus.data_bitrate,
                           max_counts=max_counts(cfg), time_frame=mode == "lockstep")  # fmt: skip
    # the heartbeats at the run's period (faults.watchdogs.heartbeat_ms): every drive node, and the master's
    # where the plant runs emulated drives (the headline counts the drives' at 100 ms, the default)
    producers = len(layout.nodes) + (1 if common.has_drives(cfg) else 0)
    hb, hb_unstuffed = busload.heartbeat_load(producers, cfg.faults.watchdogs.heartbeat_ms * 1_000_000, cfg.bus.bitrate)
    return {"layout": layout.name, "headline": bl.headline(), "fits": bool(bl.fits), "advice": busload.advise(bl, alts),
            "load_percent": float(bl.load) * 100.0 if hasattr(bl, "load") else None,
            "heartbeats": {"producers": producers, "period_ms": cfg.faults.watchdogs.heartbeat_ms,
                           "percent": round(hb * 100.0, 6), "percent_unstuffed": round(hb_unstuffed * 100.0, 6)}}  # fmt: skip


def collect(cfg, design, out: Path, mode, transport, channel, load, counts: dict[str, int], P, F,
            stopped: bool, run_extra: dict[str, Any] | None = None,
            listener_drops: dict[str, int] | None = None) -> tuple[dict[str, Any], dict]:  # fmt: skip
    """The summary and time series of a bus run from the nodes' logs (written to out)."""
    ts = results.timeseries(cfg, P, F)
    # a stopped run is summarized over what ran (the plant stops where it was)
    ran_ns = int(P.t_ns[-1]) if stopped and P.t_ns.size else None
    summary = results.summary_of(cfg, ts, design, F, ran_ns)
    summary["run"] = {"mode": mode, "transport": transport, "channel": channel, "interrupted": bool(stopped),
                      "ticks_planned": int(F.ticks_planned), "ticks_executed": int(F.tick_k.size), **(run_extra or {})}  # fmt: skip
    summary["timing"] = report.timing(cfg, P, F)
    ignored = {"plant": dict(P.anomalies), "firmware": dict(F.anomalies)}
    # frames a receive queue lost (local bus, per node: as SocketCAN's per-socket drops)
    dropped = {node: c.pop(common.RX_DROPPED, 0) for node, c in ignored.items()}
    dropped.update(listener_drops or {})
    summary["bus"] = {**load, "frames_per_id": counts, "ignored_frames": ignored, "dropped_frames": dropped}
    results.finalize(summary, cfg)
    results.write_outputs(out, cfg, ts, summary, "npz")
    return summary, ts
