"""Generate the object tables of docs/PROTOCOL.md from the dictionaries, and its examples
from the files the test suite runs.

``python -m drivers.protocol.docgen`` rewrites the text between the ``<!-- objects:NAME -->`` and
``<!-- /objects:NAME -->`` markers, and between ``<!-- example:FILE -->`` and
``<!-- /example:FILE -->`` (``docs/examples/FILE``, shown whole); ``tests/test_protocol_doc.py``
checks it is current.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

from drivers.protocol.od import NodeRelative, ObjectDictionary, ft_dictionary, hub_dictionary, joint_dictionary

DOC = Path(__file__).resolve().parents[2] / "docs" / "PROTOCOL.md"
EXAMPLES = DOC.parent / "examples"
TABLES = {"joint": joint_dictionary, "ft_sensor": ft_dictionary, "fd_arm_hub": hub_dictionary}
EXAMPLE_FILES = ("canopen_drive.py",)
"""examples shown in docs/PROTOCOL.md (each one run by the test suite)"""


def object_table(od: ObjectDictionary) -> str:
    rows = ["| index:sub | name | type | access | default | range | PDO | unit |",
            "|---|---|---|---|---|---|---|---|"]
    for e in od:
        d = e.default
        if isinstance(d, NodeRelative):
            dflt = f"0x{d.base:X} + node id"
        elif isinstance(d, int) and d > 9:
            dflt = f"0x{d:X}" if e.dtype.name.startswith("UNSIGNED") else str(d)
        else:
            dflt = repr(d) if isinstance(d, str) else str(d)
        rng = "" if e.low is None and e.high is None else f"{e.low}..{e.high}"
        rows.append(f"| 0x{e.index:04X}:{e.subindex:02X} | {e.name} | {e.dtype.name} | "
                    f"{e.access.value} | {dflt} | {rng} | {'yes' if e.pdo_mappable else ''} | {e.unit} |")
    return "\n".join(rows)


def render(text: str) -> str:
    for name, builder in TABLES.items():
        pat = re.compile(rf"(<!-- objects:{name} -->\n).*?(<!-- /objects:{name} -->)", re.S)
        if not pat.search(text):
            raise ValueError(f"{DOC}: marker <!-- objects:{name} --> missing")
        text = pat.sub(lambda m: m.group(1) + object_table(builder()) + "\n" + m.group(2), text)
    for name in EXAMPLE_FILES:
        pat = re.compile(rf"(<!-- example:{re.escape(name)} -->\n).*?(<!-- /example:{re.escape(name)} -->)", re.S)
        if not pat.search(text):
            raise ValueError(f"{DOC}: marker <!-- example:{name} --> missing")
        code = (EXAMPLES / name).read_text()
        text = pat.sub(lambda m: m.group(1) + "```python\n" + code + "```\n" + m.group(2), text)
    return text


if __name__ == "__main__":
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else DOC
    path.write_text(render(path.read_text()))
    print(f"updated {path}")
