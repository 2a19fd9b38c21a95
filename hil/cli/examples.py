"""hil examples: list the shipped example configs (usable by name in every command)."""

from __future__ import annotations

from .. import config as cfgmod


def add_parser(sub) -> None:
    p = sub.add_parser("examples", help="list shipped example configs", description=__doc__)
    p.set_defaults(func=run)


def run(args) -> int:
    from importlib import resources

    import yaml

    for name in cfgmod.shipped_examples():
        doc = yaml.safe_load((resources.files("hil") / "examples" / name).read_text())
        print(f"{name[:-5]:28s} {(doc.get('description') or '').strip().splitlines()[0] if doc.get('description') else ''}")
    return 0
