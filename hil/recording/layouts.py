"""The frame layout and unit scaling of a config, and how a trace stores them (metadata ``protocol``).

A trace is self-describing: the layout and the scaling (counts per revolution, N m per torque count)
are written as metadata, so the review tools decode a trace without its config file.

The layout of a config is the runtime's (`hil.runtime.common.layout_of`: bus.layout with widths picked
from the largest counts the run can produce), so a simulated trace and a bus run's trace carry the
same frames.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from ..errors import ConfigError
from ..protocol import CodecError, Layout, Scaling, pick_widths
from ..protocol.codec import DEFAULT_BITRATE

_WIDTH_KEYS = ("pos_bits", "vel_bits", "torque_bits")


def scaling_for_config(cfg) -> Scaling:
    """Per joint: encoder increments per revolution and N m per torque count."""
    return Scaling(tuple(float(c) for c in cfg.drives.counts_per_rev),
                   tuple(r * cfg.drives.torque_unit for r in cfg.drives.rated_torque_nm))


def layout_for_config(cfg, *, reuse: bool = False) -> Layout:
    """The layout a bus run of `cfg` uses (one-line ConfigError if the counts do not fit any width)."""
    from ..protocol.from_config import layout_of  # noqa: PLC0415

    try:
        return layout_of(cfg, reuse=reuse)
    except CodecError as e:
        raise ConfigError(f"{cfg.path}: bus.layout: {e}") from None


def bitrates_for_config(cfg) -> tuple[int, int]:
    br = cfg.bus.bitrate or DEFAULT_BITRATE
    return br, cfg.bus.data_bitrate or br


def fit_layout(layout: Layout, pos: int, vel: int, torque: int) -> tuple[Layout, str | None]:
    """`layout`, or one with wider fields if the given largest |counts| do not fit; plus a note saying so."""
    need = pick_widths(pos, vel, torque, layout=layout.name)
    have = {"pos_bits": layout.pos_bits, "vel_bits": layout.vel_bits, "torque_bits": layout.torque_bits}
    if all(need[k] <= have[k] for k in _WIDTH_KEYS):
        return layout, None
    wider = {k: max(need[k], have[k]) for k in _WIDTH_KEYS}
    new = Layout.build(layout.n_joints, layout.name, **wider)
    return new, (f"the run's counts (|pos| {pos}, |vel| {vel}, |torque| {torque}) do not fit {layout!r}; "
                 f"the trace uses {new!r} (a bus run of this config could not send them)")


# --- metadata --------------------------------------------------------------------------------------------


def protocol_metadata(layout: Layout, scaling: Scaling | None, bitrate: int = DEFAULT_BITRATE,
                      data_bitrate: int | None = None) -> dict[str, str]:
    """MCAP metadata record ``protocol`` (string values): what a reader needs to decode the frames."""
    out = {"layout": json.dumps(layout.config()), "bitrate": str(bitrate),
           "data_bitrate": str(data_bitrate or bitrate)}
    if scaling is not None:
        out["counts_per_rev"] = json.dumps(list(scaling.counts_per_rev))
        out["torque_unit_nm"] = json.dumps(list(scaling.torque_unit_nm))
    return out


def layout_from_metadata(meta: Mapping[str, str]) -> Layout:
    return Layout.from_config(json.loads(meta["layout"]))


def scaling_from_metadata(meta: Mapping[str, str]) -> Scaling | None:
    if "counts_per_rev" not in meta:
        return None
    return Scaling(tuple(json.loads(meta["counts_per_rev"])), tuple(json.loads(meta["torque_unit_nm"])))
