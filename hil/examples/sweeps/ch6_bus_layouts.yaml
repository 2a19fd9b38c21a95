# Ch.6 case (ii) (hierarchical, 8 ms / 0.5 ms, eps = 0.0045) on a 1 Mbit/s CAN bus with wire timing
# (timing.wire: exact frame lengths, arbitration by ID, per-node FIFO transmit queues): the three frame
# layouts (cia402: one TPDO/RPDO per joint, 151 % load at 0.5 ms; packed: bit-packed multi-axis PDOs;
# fd: one CAN FD frame per direction, data phase 5 Mbit/s), on receipt and in CiA 402 synchronous mode.
# What is the SYNC -> actuation latency, and do ||e|| < eps and ||e'|| < 2 lam eps still hold?
#   hil sweep examples/sweeps/ch6_bus_layouts.yaml [--out DIR]
# 0.25 s runs: an overloaded layout shows within a few periods (its RPDO queue only grows), and the
# bit-exact wire model costs a few ms of Python per frame.
name: ch6_bus_layouts
description: case (ii) on cia402 / packed / fd at 1 Mbit/s with CAN wire timing
base: ch6_case_ii
seeds: 1
set:
  duration_s: 0.25
  timing.wire.queue: fifo
vary:
  bus.layout: [cia402, packed, fd]
  bus.actuation: [on_receipt, next_sync]
executor:
  outputs: summary
