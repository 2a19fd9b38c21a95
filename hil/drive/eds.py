"""The object dictionary of a CiA 402 multi-axis drive, generated per number of axes from the shipped EDS.

The packed and fd layouts carry every joint in one frame per direction: on a real bus that is one
CANopen node (node id 1) driving N axes. CiA 402 gives axis a (0-based) the profile objects at
0x6000 + 0x800 * a (0x6040 / 0x6840 / 0x7040 ... controlword, 0x6041 / 0x6841 ... statusword, and so
on for 0x603F, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6072, 0x6076, 0x6077, 0x608F, 0x6502), so at
most 8 axes (0x6000-0x9FFF). The manufacturer object 0x2071 (the INT32 target torque) follows the same
offset (0x2071, 0x2871, ...); 0x2001 (fault reaction torque) and 0x2002 (SYNC watchdog periods) are
node-wide.

    text = multi_axis_eds(layout)               # EDS text (a template: $NODEID stays in it)
    write_eds(layout, "drive.eds")              # for a master of your own (e.g. canopen.BaseNode402)
    od = canopen.objectdictionary.import_od(io.StringIO(text) named *.eds, node)   # what Drive does

The template is `hil_drive.eds` (one axis). The generated dictionary has 4 RPDOs and 4 TPDOs whose
default COB-IDs and mappings are the layout's frames (the packed layout maps objects bit-wise: the
mapping entry's length is the field width, Granularity=1; the fd layout's PDOs are CAN FD frames of up
to 64 bytes, padded to the next valid FD length). Axis 1 keeps the template's object names (so
python-canopen's BaseNode402 drives axis 1); axis k >= 2 adds " axis k".
"""

from __future__ import annotations

import configparser
import io
from pathlib import Path

from ..errors import ConfigError
from ..protocol import Layout
from ..protocol.codec import COB_RPDO_BASE, COB_TPDO_BASE, POS, VEL

TEMPLATE = Path(__file__).with_name("hil_drive.eds")
AXIS_OFFSET = 0x800
MAX_AXES = 8
N_PDOS = 4  # RPDO1..4, TPDO1..4 (the CiA 301 default COB-IDs of one node)
PDO_INVALID = 0x8000_0000


def axis_index(index: int, axis: int) -> int:
    """The object index of `index` (an axis-1 profile object, or 0x2071) for 0-based `axis`."""
    return index + AXIS_OFFSET * axis


def is_axis_object(index: int) -> bool:
    """Profile objects of one axis (0x6000-0x67FF) and the per-axis INT32 target torque 0x2071."""
    return 0x6000 <= index <= 0x67FF or index == 0x2071


def mapped_object(quantity: str, bits: int, torque_bits: int) -> int:
    """The axis-1 object a layout field stands for: 0x6064 / 0x606C, 0x6071 or (wider torque) 0x2071."""
    if quantity == POS:
        return 0x6064
    if quantity == VEL:
        return 0x606C
    return 0x2071 if torque_bits > 16 else 0x6071


def check_layout(layout: Layout, node: int = 1) -> None:
    """ConfigError (one line) unless one multi-axis drive at `node` can carry the layout's PDOs."""
    where = f"drive {node}"
    if layout.name == "cia402":
        raise ConfigError(f"{where}: the cia402 layout has one drive per joint, not a multi-axis drive")
    if layout.n_joints > MAX_AXES:
        raise ConfigError(f"{where}: a CiA 402 multi-axis drive has at most {MAX_AXES} axes (0x6000 + 0x800 * axis), "
                          f"the {layout.name} layout has {layout.n_joints} joints")
    if layout.nodes != (node,):
        raise ConfigError(f"{where}: the {layout.name} layout spreads its PDOs over nodes {list(layout.nodes)}; "
                          f"one multi-axis drive has at most {N_PDOS} TPDOs and {N_PDOS} RPDOs")
    if layout.pos_bits > 32 or layout.vel_bits > 32 or layout.torque_bits > 32:
        raise ConfigError(f"{where}: the multi-axis drive maps 0x6064 / 0x606C (INT32) and 0x6071 (INT16) or 0x2071 "
                          f"(INT32): fields of at most 32 bits, not {layout!r}")


def default_mappings(layout: Layout, node: int = 1) -> dict[tuple[bool, int], tuple[int, list[int]]]:
    """(rx, pdo number) -> (COB-ID, mapping entries) of the layout's PDOs: index << 16 | sub << 8 | bits."""
    out: dict[tuple[bool, int], tuple[int, list[int]]] = {}
    for frames, rx, bases in ((layout.feedback_frames, False, COB_TPDO_BASE),
                              (layout.command_frames, True, COB_RPDO_BASE)):
        for spec in frames:
            number = bases.index(spec.cob_id - spec.node) + 1
            entries = []
            for f in spec.fields:
                obj = axis_index(mapped_object(f.quantity, f.bits, layout.torque_bits), f.joint)
                entries.append(obj << 16 | f.bits)
            out[(rx, number)] = (spec.cob_id, entries)
    return out


def _section(cp: configparser.RawConfigParser, name: str, items: dict[str, str]) -> None:
    cp.add_section(name)
    for k, v in items.items():
        cp.set(name, k, v)


def _var(name: str, dtype: str, access: str, default: str) -> dict[str, str]:
    return {"ParameterName": name, "ObjectType": "0x7", "DataType": dtype, "AccessType": access,
            "DefaultValue": default, "PDOMapping": "0"}


def multi_axis_eds(layout: Layout, node: int = 1) -> str:
    """The EDS text of the multi-axis drive for `layout` (see the module docstring)."""
    check_layout(layout, node)
    n = layout.n_joints
    src = configparser.RawConfigParser()
    src.optionxform = str  # type: ignore[assignment]
    src.read(TEMPLATE)
    cp = configparser.RawConfigParser()
    cp.optionxform = str  # type: ignore[assignment]
    fd = layout.name == "fd"
    mappings = default_mappings(layout, node)
    n_entries = max(8, 2 * n)
    for sec in src.sections():
        try:
            index = int(sec[:4], 16)
        except ValueError:
            index = None
        if index is not None and 0x1400 <= index <= 0x1BFF:
            continue  # the PDOs are generated below
        if index is not None and is_axis_object(index):
            continue  # the axes are generated below
        _section(cp, sec, dict(src.items(sec)))
    info = "DeviceInfo"
    cp.set("FileInfo", "FileName", f"hil_drive_{layout.name}_{n}axes.eds")
    cp.set("FileInfo", "Description", f"hil-emulator emulated CiA 402 multi-axis torque drive, {n} axes "
                                      f"({layout.name} layout)")
    cp.set(info, "ProductName", f"hil emulated {n}-axis drive")
    cp.set(info, "Granularity", "1")  # bit-wise mapping (the packed layout's field widths)
    cp.set(info, "NrOfRXPDO", str(N_PDOS))
    cp.set(info, "NrOfTXPDO", str(N_PDOS))
    if fd:
        cp.set(info, "CANopenFD", "1")  # PDOs are CAN FD frames (up to 64 bytes); SDO stays classic
    for rx, comm, mapping, bases in ((True, 0x1400, 0x1600, COB_RPDO_BASE), (False, 0x1800, 0x1A00, COB_TPDO_BASE)):
        what = "RPDO" if rx else "TPDO"
        for i in range(N_PDOS):
            cob, entries = mappings.get((rx, i + 1), (PDO_INVALID | (bases[i] + node), []))
            sec = f"{comm + i:04X}"
            subs = [("0", _var("Highest sub-index supported", "0x0005", "ro", "0x05")),
                    ("1", _var(f"COB-ID used by {what}", "0x0007", "rw", f"0x{cob:08X}")),
                    ("2", _var("Transmission type", "0x0005", "rw", "255" if rx else "1"))]
            if not rx:
                subs.append(("3", _var("Inhibit time", "0x0006", "rw", "0")))
            subs.append(("5", _var("Event timer", "0x0006", "rw", "0")))
            _section(cp, sec, {"ParameterName": f"{what}{i + 1} communication parameter", "ObjectType": "0x9",
                               "SubNumber": str(len(subs))})
            for s, items in subs:
                _section(cp, f"{sec}sub{s}", items)
            sec = f"{mapping + i:04X}"
            _section(cp, sec, {"ParameterName": f"{what}{i + 1} mapping parameter", "ObjectType": "0x9",
                               "SubNumber": str(n_entries + 1)})
            _section(cp, f"{sec}sub0", _var("Number of mapped application objects in PDO", "0x0005", "rw",
                                            str(len(entries))))
            for s in range(1, n_entries + 1):
                e = entries[s - 1] if s <= len(entries) else 0
                _section(cp, f"{sec}sub{s:X}", _var(f"Application object {s}", "0x0007", "rw", f"0x{e:08X}"))
    for a in range(n):
        for sec in src.sections():
            try:
                index = int(sec[:4], 16)
            except ValueError:
                continue
            if not is_axis_object(index):
                continue
            items = dict(src.items(sec))
            if a and "ParameterName" in items and not sec[4:]:
                items["ParameterName"] += f" axis {a + 1}"
            _section(cp, f"{axis_index(index, a):04X}{sec[4:]}", items)
    # the object lists (informative for tools; canopen reads the sections)
    indices = sorted({int(s[:4], 16) for s in cp.sections() if s[:4].isalnum() and len(s) >= 4
                      and all(c in "0123456789ABCDEFabcdef" for c in s[:4])})
    groups = {"MandatoryObjects": [i for i in indices if i in (0x1000, 0x1001, 0x1018)],
              "OptionalObjects": [i for i in indices if i not in (0x1000, 0x1001, 0x1018) and not 0x2000 <= i <= 0x5FFF],
              "ManufacturerObjects": [i for i in indices if 0x2000 <= i <= 0x5FFF]}
    for name, objs in groups.items():
        if cp.has_section(name):
            cp.remove_section(name)
        cp.add_section(name)
        cp.set(name, "SupportedObjects", str(len(objs)))
        for k, i in enumerate(objs, 1):
            cp.set(name, str(k), f"0x{i:04X}")
    buf = io.StringIO()
    buf.write(f"; Object dictionary of the hil-emulator multi-axis drive (node {node}, {n} axes, {layout.name} "
              f"layout),\n; generated by hil.drive.eds.multi_axis_eds from hil_drive.eds: axis a (0-based) at "
              f"0x6000 + 0x800 * a.\n\n")
    cp.write(buf)
    return buf.getvalue()


def write_eds(layout: Layout, path: str | Path, node: int = 1) -> Path:
    """Write the multi-axis EDS of `layout` to `path` (for a master of your own)."""
    p = Path(path)
    p.write_text(multi_axis_eds(layout, node))
    return p


def import_multi_axis_od(layout: Layout, node: int = 1):
    """The canopen ObjectDictionary of the multi-axis drive (canopen's EDS import, as for one axis)."""
    from canopen.objectdictionary import import_od

    buf = io.StringIO(multi_axis_eds(layout, node))
    buf.name = f"hil_drive_{layout.name}.eds"
    return import_od(buf, node)
