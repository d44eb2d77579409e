"""Nodes start fast: each ``nsblab node KIND`` imports only what its node needs (issue #19).

A restarted controller must answer its next pose set within a second, and importing SciPy,
matplotlib or the monitor's terminal UI costs a node tenths of a second each. Each kind's imports
(the command-line entry, the node runtime, its node module) run in a fresh interpreter, and the
modules it must not pull in are looked up in its ``sys.modules``. The time itself is measured
by ``bench/system.py --startup``.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys

NOT_FOR_ANY_NODE = ("matplotlib", "textual", "rich", "mcap")
# Leanest first, each kind's unwanted modules a superset of the next one's: imported in this
# order in one interpreter, whatever a kind finds loaded it brought in itself.
NODES = {
    "driver": ("nsblab.driver.node", (*NOT_FOR_ANY_NODE, "scipy", "cv2")),
    # The paper's team is small: its tasks solve their own Gram matrices, the sparse LU and
    # the k-d tree are for large teams and import SciPy when first used.
    "controller": ("nsblab.controller.node", (*NOT_FOR_ANY_NODE, "scipy", "cv2")),
    "vision": ("nsblab.vision.node", (*NOT_FOR_ANY_NODE, "scipy.sparse")),
    "emulator": ("nsblab.sim_backend.node", NOT_FOR_ANY_NODE),
}
IMPORTS = """
import importlib, json, sys
import nsblab.cli
nsblab.cli.build_parser("node")
import nsblab.system.runtime, nsblab.system.nodes
found = {}
for kind, (module, unwanted) in json.loads(sys.argv[1]).items():
    importlib.import_module(module)
    found[kind] = [m for m in unwanted if m in sys.modules]
print(json.dumps(found))
"""


def test_each_node_imports_only_what_it_needs() -> None:
    assert all(
        all(any(m == n or m.startswith(f"{n}.") for n in a[1]) for m in b[1])
        for a, b in itertools.pairwise(NODES.values())
    )
    out = subprocess.run(
        [sys.executable, "-c", IMPORTS, json.dumps(NODES)],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    found = json.loads(out)
    assert found == {kind: [] for kind in NODES}, f"imported at start by nsblab node KIND: {found}"
