"""The launcher's end-of-run /plant/instants and sensor-to-actuation figures from numpy columns
(`report.plant_instant_columns`, `report.timing`) against the per-tick dict rules they replace
(`plant_instant_messages` from `timing_rows`, `latency_by_tick`): the same messages in the same side-channel
datagrams, the same percentiles, on random logs with overruns, missed feedback, silenced SYNCs, applications
before any SYNC and several applications per SYNC."""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from hil import config
from hil.recording.bus_run import _send_as_columns
from hil.recording.side import SideChannel, column_rows, decode_datagram
from hil.results import FirmwareLog, PlantLog
from hil.runtime import report

ROOT = Path(__file__).resolve().parents[2]


def _i(a) -> np.ndarray:
    return np.asarray(a, dtype=np.int64)


def _logs(seed: int, *, repeat_tick: bool = False, short_applied: int = 0) -> tuple[PlantLog, FirmwareLog]:
    rng = np.random.default_rng(seed)
    T = 1_000_000
    ticks = np.flatnonzero(rng.random(1500) > 0.05)  # overruns: ticks left out
    if repeat_tick:
        ticks = np.sort(np.concatenate([ticks, ticks[[10, 400]]]))
    n = ticks.size
    tx = 5_000_000 + ticks * T + rng.integers(0, 50_000, n)
    tx = tx[: n - int(rng.integers(0, 3))]  # a silenced SYNC or two at the end
    rx = np.sort(tx + rng.integers(20_000, 80_000, tx.size))
    computed = ticks[rng.random(n) > 0.1]  # missed feedback
    applied = computed[: computed.size - short_applied]
    ap = np.sort(rng.integers(int(rx[0]) - 3 * T, int(rx[-1]) + T, applied.size))  # some before any SYNC, some doubled
    z = np.zeros((0, 2))
    P = PlantLog(_i([]), z, z, z, sync_rx_mono=_i(rx), apply_mono=_i(ap), sample_t_ns=_i(ticks * T + 7),
                 sample_seq=_i(np.arange(n) * 3), applied_t_ns=_i(applied * T + 11), applied_seq=_i(np.arange(applied.size) * 3 + 1))  # fmt: skip
    F = FirmwareLog(_i(computed), _i(computed * T), _i(np.zeros((computed.size, 2))), _i(np.zeros((computed.size, 2))),
                    _i(np.zeros((computed.size, 2))), {}, ticks_planned=1500, tick_k=_i(ticks), sync_tx_mono=_i(tx),
                    lateness_ns=_i(rng.integers(0, 9000, n)), computed_k=_i(computed),
                    compute_lower_ns=_i(rng.integers(5000, 20000, computed.size)))  # fmt: skip
    return P, F


def _datagrams(tmp_path: Path, name: str, send) -> list[bytes]:
    """The raw datagrams a blocking SideChannel sends for `send(side)` (its closing report included)."""
    path = str(tmp_path / f"{name}.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    got: list[bytes] = []

    def read() -> None:
        while (d := sock.recv(1 << 22)) != b"S":
            got.append(d)

    th = threading.Thread(target=read, daemon=True)
    th.start()
    with SideChannel(path, "launcher", blocking=True) as side:
        send(side)
    socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM).sendto(b"S", path)
    th.join(timeout=30)
    sock.close()
    return got


@pytest.mark.parametrize("seed,repeat_tick,short_applied", [(1, False, 0), (2, False, 1), (3, False, 0), (4, True, 0)])
def test_instant_columns_are_the_instant_messages_in_the_same_datagrams(tmp_path, seed, repeat_tick, short_applied):
    cfg = config.load(ROOT / "examples" / "ch5_fig5_4.yaml")
    P, F = _logs(seed, repeat_tick=repeat_tick, short_applied=short_applied)
    messages = report.plant_instant_messages(cfg, P, F)
    keys = {tuple(p) for _, _, p in messages}
    assert len(messages) > 1000 and len(keys) >= 3  # rows with and without applied / latency

    records = list(report.plant_instant_columns(cfg, P, F))
    decoded = [(topic, t, row) for topic, times, names, cols in records
               for t, row in zip(times, column_rows(times, names, cols))]  # fmt: skip
    assert decoded == messages

    a = _datagrams(tmp_path, "rows", lambda side: _send_as_columns(side, messages, 0))
    b = _datagrams(tmp_path, "cols", lambda side: [side.send_columns(*r) for r in report.plant_instant_columns(cfg, P, F)])
    assert a == b and sum(len(decode_datagram(d)[1]) for d in a if d[:1] == b"B") == len(records)

    lat = report.percentiles_us(list(report.latency_by_tick(P, F).values()))
    assert report.timing(cfg, P, F)["sensor_to_actuation"] == lat and lat["count"] > 500
