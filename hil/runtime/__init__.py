"""The two-process HIL runtime: plant and firmware nodes over a CAN transport, lockstep or real time."""
